"""Throughput benchmarks: `python -m experiments.bench {env,render,learner,train,programs,checkpoint} [flags]`.

Each sub-benchmark is its own module of this package (experiments.bench.env,
.render, .learner, .train, .programs, .checkpoint); flags after the name go to it
(`python -m experiments.bench env --help`). `experiments.bench.profile_trace`
summarises a `--profile` trace. Numbers go to docs/benchmarks.md
with device, date, command and config.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import argparse
import importlib
import sys

from experiments import validate

# name -> what it measures (the first line of its module's docstring, kept here so --help imports nothing)
BENCHES = {"env": "control steps/s of the batched env (physics, no rendering)",
           "render": "frames/s of the JAX renderer",
           "learner": "ms, FLOPs and TFLOP/s per learner update",
           "train": "end-to-end training throughput and its split",
           "programs": "the training programs' ops by source file (what their compiles are made of)",
           "checkpoint": "seconds a checkpoint save holds up the training loop"}


def add_config_flags(p: validate.Parser, task: str) -> None:
    """--preset, --task, --method: the run config a benchmark builds its programs from."""
    p.add_argument("--preset", default="default", help="base config (default = the paper's)")
    p.add_argument("--task", default=task, help="peg/hole task")
    p.add_argument("--method", default="s2p_drqv2", help="method")


def build_parser() -> validate.Parser:
    p = validate.Parser(prog="python -m experiments.bench", description=__doc__.split("\n")[0],
                        epilog="benchmarks:\n" + "\n".join(f"  {k:8s} {v}" for k, v in BENCHES.items())
                               + "\n\n`python -m experiments.bench NAME --help` lists NAME's flags.")
    p.add_argument("benchmark", choices=list(BENCHES), help="which benchmark (below)")
    p.add_argument("flags", nargs=argparse.REMAINDER, help="its flags")
    return p


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in BENCHES:
        build_parser().parse_args(argv)          # --help (exit 0), or a one-line error naming the benchmarks
        raise validate.UsageError(f"unknown benchmark {argv[0]!r}; allowed: {', '.join(BENCHES)}")
    try:
        module = importlib.import_module(f"experiments.bench.{argv[0]}")
    except ModuleNotFoundError as e:
        raise SystemExit(f"error: benchmark {argv[0]!r} is not available yet ({e.name})") from None
    return module.main(argv[1:])
