"""The fastest way to run N seeds' updates, from `experiments.bench learner --json` rows.

    python tools/seed_mode.py N FILE...   ->  prints "<seed_updates> <conv_impl>"

Rows of N seeds (float32 convs only: the paper's precision) from every FILE
are compared by ms per update; with no such row (a cut benchmark, missing
files) it prints the defaults, "auto xla". Used by tools/gpu_session.sh to
hand the loop benchmark and the pair runs the mode the learner bench found
fastest on that machine.
"""
from __future__ import annotations

import json
import sys

DEFAULT = ("auto", "xla")     # experiments.run.resolve_seed_updates: map on one GPU


def fastest(rows: list[dict], num_seeds: int) -> tuple[str, str]:
    rows = [r for r in rows if r.get("num_seeds") == num_seeds and r.get("conv_dtype") == "float32"
            and r.get("finite", True)]
    if not rows:
        return DEFAULT
    best = min(rows, key=lambda r: r["ms"])
    return (best["seed_updates"] if num_seeds > 1 else "auto"), best["conv_impl"]


def main(argv: list[str]) -> str:
    if len(argv) < 1:
        raise SystemExit("usage: python tools/seed_mode.py NUM_SEEDS FILE...")
    rows = []
    for path in argv[1:]:
        try:
            with open(path) as f:
                rows += json.load(f)
        except (OSError, ValueError):
            pass            # a benchmark cut before its first row wrote nothing usable
    return " ".join(fastest(rows, int(argv[0])))


if __name__ == "__main__":
    print(main(sys.argv[1:]))
