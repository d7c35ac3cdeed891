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
import os
import sys
from typing import Any

import jax

from experiments import config, presets, training, validate
# the library's names, as experiments.run has always exposed them
from experiments.training import (CHUNK_KEYS, MAX_NONFINITE_CHUNKS, METHODS, PLANNED_METHODS,  # noqa: F401
                                  STDDEV_SCHEDULE_UNITS, Built, Method, RunConfig, build,
                                  domain_randomization, dr_strength, load_config, nonfinite_streaks,
                                  precompile, resolve_seed_updates, total_chunks, write_gif)

DR_CURRICULUM_FLAGS = ("env.dr_start_frames", "env.dr_ramp_frames")


def _shown_default(default: dict, smoke: dict):
    def shown(name: str) -> str:
        d, s = validate.spell(default[name]), validate.spell(smoke[name])
        return d if d == s else f"{d} (smoke: {s})"
    return shown


# flag -> (type, help): one per field of experiments.config.RunConfig
FLAGS: dict[str, tuple[Any, str]] = config.flags(_shown_default(config.preset_values("default"),
                                                                config.preset_values("smoke")))


def build_parser() -> argparse.ArgumentParser:
    p = validate.Parser(
        prog="python -m experiments.run",
        description="Train S2P or a baseline on an MJX peg-in-hole task. Without --preset: the\n"
                    "paper's config ('default') on GPU, the 'smoke' config on CPU. The flags are the\n"
                    "fields of experiments.config.RunConfig: --GROUP.FIELD (groups env, reward, agent,\n"
                    "train; a boolean's negation is --GROUP.no_FIELD). Each also parses under its bare\n"
                    "name (--frames, --no_force_penalty), the spelling of older commands.",
        epilog="presets: " + ", ".join(presets.PRESETS) + "\n"
               "'smoke' overrides: " + ", ".join(f"{k}={validate.spell(v)}"
                                                 for k, v in config.preset_overrides("smoke").items()))
    config.add_flags(p, _shown_default(config.preset_values("default"), config.preset_values("smoke")))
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
    explicit = config.parsed(args)
    explicit.pop("preset", None)
    explicit.pop("logdir", None)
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
        config.check_resume(cfg, explicit, args.logdir)
        training.validate_config(cfg)
        return cfg, args
    preset = args.preset
    if preset is None:
        preset = "default" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "smoke"
    cfg = training.config(preset, **explicit, **({"logdir": args.logdir} if args.logdir else {}))
    if not cfg.env.domain_randomization:
        for k in DR_CURRICULUM_FLAGS:
            if k in explicit:
                raise validate.UsageError(f"--{k}={explicit[k]!r} sets the randomisation curriculum; it needs "
                                          f"--env.domain_randomization (now false)")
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
