"""Summarise gpu_session.sh's `mps` section: the same learner benches run at once, time-sliced
and then under CUDA MPS (DIR/slice_<i>.json, DIR/mps_<i>.json, experiments.bench learner --json).

    python tools/mps_ab.py DIR MIN_GAIN

prints each bench's ms per update in both modes and the gain, sum of time-sliced ms over sum of
MPS ms (1.25: the benches together did 25% more updates per second under MPS); exits 0 when
every bench finished in both modes and the gain is >= MIN_GAIN, else 1 (the caller stops MPS).
"""
from __future__ import annotations

import glob
import json
import os
import sys


def rows(directory: str, mode: str) -> dict[int, dict]:
    out = {}
    for path in glob.glob(os.path.join(directory, f"{mode}_*.json")):
        i = int(os.path.basename(path)[len(mode) + 1:-5])
        with open(path) as fh:
            out[i] = json.load(fh)[0]
    return out


def gain(directory: str) -> tuple[float, list[str]]:
    """(gain, report lines); gain 0 when a bench is missing from either mode."""
    sliced, mps = rows(directory, "slice"), rows(directory, "mps")
    lines = [f"{'bench':>5} {'agent':>6} {'slice ms':>9} {'mps ms':>8}"]
    for i in sorted(set(sliced) | set(mps)):
        a, b = sliced.get(i, {}), mps.get(i, {})
        lines.append(f"{i:>5} {a.get('agent', b.get('agent', '?')):>6} {a.get('ms', float('nan')):>9.2f} "
                     f"{b.get('ms', float('nan')):>8.2f}")
    if not sliced or set(sliced) != set(mps):
        return 0.0, lines + [f"incomplete: {len(sliced)} time-sliced, {len(mps)} MPS benches"]
    g = sum(r["ms"] for r in sliced.values()) / sum(r["ms"] for r in mps.values())
    return g, lines + [f"gain (sum of time-sliced ms / sum of MPS ms): {g:.3f}"]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        sys.exit("usage: python tools/mps_ab.py DIR MIN_GAIN")
    g, lines = gain(argv[0])
    print("\n".join(lines))
    keep = g >= float(argv[1])
    print(f"MPS {'kept' if keep else 'stopped'} (gain {g:.3f}, threshold {argv[1]})")
    return 0 if keep else 1


if __name__ == "__main__":
    sys.exit(main())
