"""Train one task and method, several seeds in one program: `python -m experiments.run --help`.

Everything is validated before anything compiles. Outputs in --logdir:
config.json (the resolved config), metrics.jsonl (one line per seed per
chunk), videos/*.gif (eval episodes: eval_* wrist camera, 3rd_person_* the same
episode from the fixed third-person camera), checkpoints/ (orbax), tb/
(TensorBoard, only if tensorboardX or torch's writer imports), .lock (held
while a run uses the directory). The run itself is `experiments.training.train`;
this module is its argument parsing. See docs/training.md.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import argparse
import json
import os
import sys
from typing import Any

import jax

from experiments import presets, training, validate
# the library's names, as experiments.run has always exposed them
from experiments.training import (CHUNK_KEYS, MAX_NONFINITE_CHUNKS, METHODS, PLANNED_METHODS,  # noqa: F401
                                  STDDEV_SCHEDULE_UNITS, Built, Method, RunConfig, build,
                                  domain_randomization, dr_strength, load_config, nonfinite_streaks,
                                  precompile, resolve_seed_updates, total_chunks, write_gif)

# flag -> (type, help); defaults come from the preset (printed in --help); booleans are validate.bool_flag
FLAGS: dict[str, tuple[Any, str]] = {
    "task": (str, f"peg/hole task; one of {', '.join(presets.TASKS)}"),
    "method": (str, f"one of {', '.join(METHODS)}"
               + (f" (planned: {', '.join(PLANNED_METHODS)})" if PLANNED_METHODS else "")),
    "num_envs": (int, "parallel training envs per seed"),
    "frames": (int, "training budget in env frames per seed (rounded up to whole chunks)"),
    "seed": (int, "first seed; seeds are seed, seed+1, ..."),
    "num_seeds": (int, "seeds trained in one compiled program (vmapped, sharded over devices)"),
    "utd": (int, "updates per collected transition (utd * num_envs per vector step)"),
    "batch_size": (int, "replay batch per update"),
    "force_penalty": (bool, "force-penalised reward; S2P uses (x, y, 0, r)+(z), DrQ-v2 the planned AR-1 "
                      "sequence, MAPLE (x, y, 0, r) or (z) at AR 1"),
    "terminal_on_success": (bool, "success ends the episode without bootstrap (discount 0); "
                            "off: the paper's truncation, which bootstraps"),
    "reach_orientation_scale": (float, "deviation option (docs/learning.md): k in 1/rad; the reaching "
                                "reward is multiplied by 1 - tanh(k * orientation error); 0 = the paper"),
    "complete_dist_mm": (float, "eps_f: completion when the tip is within this distance of the hole's "
                         "bottom centre, in mm; 1.0 = the paper. Deviation option (docs/learning.md): a "
                         "peg at the bottom sits up to 1.7 mm off-centre (clearance 1.25 mm), so at 2 "
                         "every peg pushed to the bottom completes"),
    "action_repeat": (int, "action repeat per primitive [default: 1 for S2P, 2 for DrQ-v2 and MAPLE, "
                      "1 for both under the force penalty]"),
    "eval_every": (int, "env frames between evaluations (also one at 0 and at the end)"),
    "eval_episodes": (int, "deterministic eval episodes per seed (parallel eval envs)"),
    "checkpoint_every": (int, "env frames between checkpoints (also at the end and on SIGINT/SIGTERM)"),
    "log_every": (int, "env frames per compiled chunk = per metrics line"),
    "warmup_frames": (int, "frames before the first update (DrQ-v2 num_seed_frames)"),
    "num_expl_steps": (int, "agent steps (decisions summed over envs; DrQ-v2's num_expl_steps) of uniform "
                       "random actions at the start"),
    "stddev_schedule_unit": (str, "what the exploration schedule linear(1.0, 0.1, 30000) counts: decisions "
                             "(agent steps, DrQ-v2's code) or frames (env frames: sigma reaches 0.1 at 30K "
                             "frames; deviation option, the reading of runs before this option)"),
    "max_episode_steps": (int, "env steps per episode"),
    "image_size": (int, "wrist-camera image side in pixels"),
    "camera_mount": (str, "wrist-camera mount (docs/env.md, 'Camera mount'): bracket_v2, or bracket_v1, "
                     "the first bracket, whose view the peg covers near the hole"),
    "feature_dim": (int, "actor/critic trunk width"),
    "conv_impl": (str, "encoder conv: xla (GPU), im2col (fast in lax.scan on CPU) or im2col_first (first layer as a patch matmul, xla after it; slower on an H100: 5.85 vs 4.00 ms per S2P update)"),
    "conv_dtype": (str, "encoder conv compute dtype: float32 (the paper) or bfloat16 (faster on GPU; "
                   "params, optimiser and heads stay float32)"),
    "augment_at_gather": (bool, "store replay frames edge-padded so the random shift is a crop in the "
                          "replay gather (the same function and draws as shifting the batch; faster)"),
    "seed_updates": (str, "how the updates of --num_seeds seeds run: vmap (one batched program; the "
                     "convs become grouped convs), map (one seed after another, dense convs; same results) "
                     "or auto: map with xla convs on one device (vmap's grouped convs were 14-18x slower on "
                     "an H100), else vmap"),
    "domain_randomization": (bool, "curriculum domain randomisation of light, appearance, camera pose and "
                             "dynamics in the training resets (mjx_envs/randomize.py, docs/env.md); the "
                             "paper's sim2real recipe is --method=svea with it (preset sim2real)"),
    "dr_start_frames": (int, "frames before the randomisation starts to grow from 0 (strength 0: the default "
                        "look and dynamics)"),
    "dr_ramp_frames": (int, "frames over which the strength ramps linearly from 0 to 1 (full ranges) after "
                       "--dr_start_frames; 0: full strength at once"),
    "eval_domain_randomization": (bool, "evaluate under full-strength randomisation instead of the default "
                                  "scene (clean eval)"),
    "videos": (int, "eval points that write a wrist-camera GIF and a third-person GIF of the same episode"),
}
DR_CURRICULUM_FLAGS = ("dr_start_frames", "dr_ramp_frames")


def build_parser() -> argparse.ArgumentParser:
    gpu, smoke = presets.resolve("default"), presets.resolve("smoke")
    p = validate.Parser(
        prog="python -m experiments.run",
        description="Train S2P or a baseline on an MJX peg-in-hole task. Without --preset: the "
                    "paper's config ('default') on GPU, the 'smoke' config on CPU.",
        epilog="presets: " + ", ".join(presets.PRESETS) + "\n"
               "'smoke' overrides: " + ", ".join(f"{k}={v}" for k, v in presets.PRESETS["smoke"].items()))
    p.add_argument("--preset", default=None,
                   help=f"named config ({', '.join(presets.PRESETS)}) [default: default on GPU, smoke on CPU]")
    for name, (typ, text) in FLAGS.items():
        d = gpu.get(name, RunConfig.__dataclass_fields__[name].default)
        ds = smoke.get(name, d)
        default = validate.spell(d) if d == ds else f"{validate.spell(d)} (smoke: {validate.spell(ds)})"
        text = text if "[default:" in text else f"{text} [default: {default}]"
        if typ is bool:
            validate.bool_flag(p, name, default=None, help=text)
        else:
            p.add_argument(f"--{name}", type=typ, default=None, help=text)
    p.add_argument("--logdir", default=None,
                   help="run directory [default: runs/<preset>_<task>_<method>_s<seed>]")
    validate.bool_flag(p, "resume",
                       help="continue the run in --logdir from its newest checkpoint that restores (its "
                            "config.json rules); one stopped before checkpoint 0 starts again, a finished one exits")
    p.add_argument("--stop_after_chunks", type=int, default=None,
                   help="checkpoint and stop after this many chunks of this invocation (tests) [default: none]")
    validate.bool_flag(p, "progress", default=True, help="tqdm progress bar (--no_progress: none)")
    p.add_argument("--max_nonfinite_chunks", type=int, default=MAX_NONFINITE_CHUNKS,
                   help="stop (checkpointed, resumable) when a seed's losses were NaN/inf in every update "
                        f"of this many consecutive chunks; 0 = never [default: {MAX_NONFINITE_CHUNKS}]")
    return p


def resolve(argv) -> tuple[RunConfig, argparse.Namespace]:
    """Parse and validate flags into a RunConfig; raises UsageError (one line) on bad input."""
    args = build_parser().parse_args(argv)
    explicit = {k: v for k, v in vars(args).items() if k in FLAGS and v is not None}
    if args.stop_after_chunks is not None:
        validate.positive_int("stop_after_chunks", args.stop_after_chunks)
    validate.nonnegative_int("max_nonfinite_chunks", args.max_nonfinite_chunks)
    if args.resume:
        if not args.logdir:
            raise validate.UsageError("--resume needs --logdir=RUN_DIR")
        if os.path.exists(args.logdir) and not os.path.isdir(args.logdir):
            raise validate.UsageError(f"--logdir={args.logdir} is a file, not a run directory")
        cfg = training.load_config(args.logdir)
        validate.writable_dir("logdir", args.logdir, must_exist=True)
        for k, v in explicit.items():
            if json.loads(json.dumps(getattr(cfg, k))) != json.loads(json.dumps(v)):
                raise validate.UsageError(f"--{k}={v!r} differs from the run's {getattr(cfg, k)!r} "
                                          f"({args.logdir}/config.json); drop it to resume")
        training.validate_config(cfg)
        return cfg, args
    preset = args.preset
    if preset is None:
        preset = "default" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "smoke"
    cfg = training.config(preset, **explicit, **({"logdir": args.logdir} if args.logdir else {}))
    if not cfg.domain_randomization:
        for k in DR_CURRICULUM_FLAGS:
            if k in explicit:
                raise validate.UsageError(f"--{k}={explicit[k]!r} sets the randomisation curriculum; it needs "
                                          f"--domain_randomization (now false)")
    if not training.is_empty_run_dir(cfg.logdir):
        raise validate.UsageError(f"--logdir={cfg.logdir} exists and is not empty; pass --resume to continue "
                                  f"it or choose another --logdir")
    validate.writable_dir("logdir", cfg.logdir)
    return cfg, args


def _progress_bar(cfg: RunConfig, disable: bool):
    """A tqdm bar over frames as a `training.train` progress callback (and a close())."""
    from tqdm import tqdm
    state: dict[str, Any] = {}

    def update(p: dict) -> None:
        if "bar" not in state:
            state["bar"] = tqdm(total=p["total_frames"], initial=p["frames"], unit="frame", disable=disable,
                                dynamic_ncols=True, desc=f"{cfg.task}/{cfg.method}")
            state["at"] = p["frames"]
            return
        bar = state["bar"]
        bar.update(p["frames"] - state["at"])
        state["at"] = p["frames"]
        ev = [x["eval_success"] for x in p["lines"] if x.get("eval_success") is not None]
        if ev:
            state["success"] = sum(ev) / len(ev)
        bar.set_postfix(fps=f"{p['fps']:.0f}", eval_success=state.get("success"))

    def close() -> None:
        if "bar" in state:
            state["bar"].close()
    update.close = close
    return update


def main(argv=None) -> str:
    """Run (or resume) training; returns the run directory."""
    cfg, args = resolve(sys.argv[1:] if argv is None else list(argv))
    bar = _progress_bar(cfg, not args.progress)
    try:
        result = training.train(cfg, bar, resume=args.resume, stop_after_chunks=args.stop_after_chunks,
                                max_nonfinite_chunks=args.max_nonfinite_chunks,
                                preset_source="explicit" if args.preset else f"auto ({jax.default_backend()})")
    finally:
        bar.close()
    if result.diverged:
        seeds = result.diverged
        raise SystemExit(f"error: the losses of seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))} were "
                         f"NaN/inf in every update of {args.max_nonfinite_chunks} consecutive chunks (metrics.jsonl: "
                         f"nonfinite_updates == updates); stopped after chunk {result.chunks_done}, checkpointed: "
                         f"--resume --logdir={result.run_dir} continues it (--max_nonfinite_chunks=0 never stops)")
    if result.signal is not None and not result.complete:
        raise SystemExit(128 + result.signal)
    return result.run_dir


if __name__ == "__main__":
    main()
