"""Seconds a checkpoint save holds up the training loop: `python -m experiments.bench checkpoint`.

A state of `--gb` GB (a uint8 buffer of `--fill` bytes, as the replay is about all
of a run's checkpoint; the paper's S2P run: 2.0 GB, its config.json `replay_bytes`) is saved
`--saves` times with `s2p_jax.checkpoint.Checkpointer`, each save followed by a
donated jitted update of the whole state (what the next chunk does to the
buffers) and `--gap` s of waiting (the rest of the chunks between checkpoints).
Mode `wait`: each save waits for its write (synchronous saves);
`background`: what the training loop does, the write overlapping the update
and the gap. Per
save: the seconds the call blocked, and the donated update's seconds (a write
in the background competes with it for memory bandwidth and cores).
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import datetime
import json
import shutil
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import validate
from s2p_jax import checkpoint

MODES = ("wait", "background")


def time_saves(directory: str, nbytes: int, saves: int, gap: float, wait: bool,
               fill: str = "random") -> dict:
    """Per save: seconds blocked in `save`, then seconds of the donated update after it."""
    buf = (jnp.asarray(np.random.default_rng(0).integers(0, 256, nbytes, np.uint8))
           if fill == "random" else jnp.zeros((nbytes,), jnp.uint8))
    state = {"replay": buf, "step": jnp.zeros((), jnp.int32)}
    del buf
    update = jax.jit(lambda s: jax.tree.map(lambda x: x + 1, s), donate_argnums=0)
    state = jax.block_until_ready(update(state))           # compiled before the clock
    ck = checkpoint.Checkpointer(directory)
    blocked, updates = [], []
    for step in range(saves):
        t = time.perf_counter()
        ck.save(step, state, {"chunk": step}, wait=wait)
        blocked.append(time.perf_counter() - t)
        t = time.perf_counter()
        state = jax.block_until_ready(update(state))
        updates.append(time.perf_counter() - t)
        time.sleep(gap)
    t = time.perf_counter()
    ck.close()
    closed = time.perf_counter() - t
    reader = checkpoint.Checkpointer(directory, create=False)
    restored, _ = reader.restore(jax.eval_shape(lambda: state))
    reader.close()
    # the last save holds the state it was given, not the one the donated update wrote after it
    head = slice(0, min(nbytes, 1 << 20))
    if int(restored["step"]) != saves or not bool(jnp.all(restored["replay"][head] + 1 == state["replay"][head])):
        raise RuntimeError(f"checkpoint {saves - 1} holds step {int(restored['step'])}, expected {saves}, "
                           "or other bytes than were saved")
    return {"blocked_s": blocked, "update_s": updates, "close_s": closed}


def build_parser():
    p = validate.Parser(prog="python -m experiments.bench checkpoint", description=__doc__)
    p.add_argument("--gb", type=float, default=2.0, help="state size in GB (the paper's S2P run: 2.0)")
    p.add_argument("--saves", type=int, default=3, help="saves per mode")
    p.add_argument("--gap", type=float, default=10.0, help="seconds between an update and the next save")
    p.add_argument("--modes", default=",".join(MODES), help=f"comma list of {', '.join(MODES)}")
    p.add_argument("--fill", default="random", help="buffer bytes: random (incompressible, as the worst "
                   "case of frames) or zeros (orbax compresses them to nothing)")
    p.add_argument("--dir", default=None, help="where to write [default: a temporary directory, removed after]")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures to FILE [default: none]")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    modes = [validate.choice("modes", m, MODES) for m in args.modes.split(",")]
    validate.choice("fill", args.fill, ("random", "zeros"))
    if args.gb <= 0 or args.saves < 1 or args.gap < 0:
        raise validate.UsageError(f"--gb {args.gb}, --saves {args.saves}, --gap {args.gap}: "
                                  "use a positive size, at least 1 save and a gap >= 0")
    root = args.dir or tempfile.mkdtemp(prefix="s2p_ckpt_bench_")
    out = {"device": str(jax.devices()[0]), "date": datetime.date.today().isoformat(),
           "gb": args.gb, "gap_s": args.gap, "fill": args.fill, "modes": {}}
    try:
        for mode in modes:
            d = f"{root}/{mode}"
            shutil.rmtree(d, ignore_errors=True)
            row = time_saves(d, int(args.gb * 1e9), args.saves, args.gap, wait=mode == "wait", fill=args.fill)
            out["modes"][mode] = row
            print(f"{mode:10s} blocked s per save: {', '.join(f'{x:.2f}' for x in row['blocked_s'])} "
                  f"(median {statistics.median(row['blocked_s']):.2f}); donated update after it s: "
                  f"{', '.join(f'{x:.2f}' for x in row['update_s'])}; close {row['close_s']:.2f} s", flush=True)
    finally:
        if args.dir is None:
            shutil.rmtree(root, ignore_errors=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
