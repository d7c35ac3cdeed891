"""Throughput benchmarks: `python -m experiments.bench {env,render,learner} [flags]`.

Each sub-benchmark is its own module (experiments.bench_env, bench_render,
bench_learner); flags after the name go to it. Numbers go to docs/benchmarks.md
with device, date, command and config.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import importlib
import sys

BENCHES = ("env", "render", "learner", "train")


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in BENCHES:
        got = argv[0] if argv else "nothing"
        raise SystemExit(f"error: unknown benchmark {got!r}; allowed: {', '.join(BENCHES)}")
    try:
        module = importlib.import_module(f"experiments.bench_{argv[0]}")
    except ModuleNotFoundError as e:
        raise SystemExit(f"error: benchmark {argv[0]!r} is not available yet ({e.name})") from None
    module.main(argv[1:])


if __name__ == "__main__":
    main()
