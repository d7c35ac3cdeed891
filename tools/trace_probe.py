"""Seconds to trace and lower each program of a run config (CPU start-up is mostly this).

    python tools/trace_probe.py [experiments.run flags]   (default: the README's CPU command)

Evidence for docs/benchmarks.md ("The README's CPU command, cold"): jax.eval_shape of the
vmapped env reset / step / auto-reset, then `.lower()` of init, evaluate and run_chunk.
"""
from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import mjx_envs  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from experiments import run, training  # noqa: E402
from s2p_jax import train  # noqa: E402


def timed(name, fn, *args):
    t0 = time.time()
    out = fn(*args)
    print(f"{name}: {time.time() - t0:.1f} s", flush=True)
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    flags = argv or ["--task=trapezoid", "--num_envs=64"]
    cfg, _ = run.resolve([*flags, f"--logdir=/tmp/trace_probe_{os.getpid()}"])
    b = training.build(cfg)
    fns, n = b.env_fns, cfg.num_envs
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    st = timed(f"env reset x{n}", jax.eval_shape, jax.vmap(lambda k: fns.reset(k)), keys)
    act = jnp.zeros((n, max(fns.action_dims)))
    if fns.step_any is not None:
        timed(f"env step x{n}", jax.eval_shape, jax.vmap(fns.step_any, in_axes=(0, None, 0)), st, jnp.int32(0), act)
    seed_keys = train.seed_keys(cfg.seed, cfg.num_seeds)
    state = timed("init eval_shape", jax.eval_shape, b.init, seed_keys)
    timed("init lower", b.init.lower, seed_keys)
    eval_keys = jax.eval_shape(lambda: train.eval_keys(cfg.seed, cfg.num_seeds, 0))
    timed("evaluate lower", b.evaluate.lower, state.seeds.agent, eval_keys)
    timed("run_chunk lower", b.run_chunk.lower, state)


if __name__ == "__main__":
    main()
