"""Where the device time goes: summarise a `jax.profiler` trace.

    python -m experiments.bench.profile_trace TRACE_DIR [--top 30]

Reads the newest `*.trace.json.gz` under TRACE_DIR (what
`jax.profiler.trace(TRACE_DIR)` writes) and prints, for every device
thread (GPU streams, XLA op lines), its busy time and the events that take
most of it, grouped by name. Pure Python (gzip + json), so it runs on the
device machine, which has no profiler UI.
"""
from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re


def newest_trace(trace_dir: str) -> str:
    paths = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)
    if not paths:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir!r}")
    return max(paths, key=os.path.getmtime)


def _short(name: str) -> str:
    """Group kernel instances: strip template args and trailing numeric suffixes."""
    name = re.sub(r"<.*>", "<>", name)
    return re.sub(r"[._]\d+$", "", name)[:90]


def summarise(trace_dir: str, top: int = 30, group: bool = True) -> list[str]:
    """Lines of text: per device thread, total time and the top events by time."""
    events = json.load(gzip.open(newest_trace(trace_dir)))["traceEvents"]
    proc, thread = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            proc[e["pid"]] = e["args"]["name"]
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            thread[(e["pid"], e["tid"])] = e["args"]["name"]
    per = collections.defaultdict(lambda: collections.defaultdict(lambda: [0.0, 0]))
    hlo = collections.defaultdict(lambda: collections.defaultdict(float))  # name -> hlo op -> time
    for e in events:
        if e.get("ph") != "X" or "dur" not in e:
            continue
        pname = proc.get(e["pid"], str(e["pid"]))
        if "host" in pname.lower():
            continue
        key = (pname, thread.get((e["pid"], e.get("tid")), str(e.get("tid"))))
        n = _short(e["name"]) if group else e["name"]
        per[key][n][0] += e["dur"]
        per[key][n][1] += 1
        args = e.get("args") or {}
        op = args.get("hlo_op") or args.get("long_name") or args.get("tf_op")
        if op:
            hlo[n][str(op)[:120]] += e["dur"]
    lines = []
    for (pname, tname), d in sorted(per.items(), key=lambda kv: -sum(v[0] for v in kv[1].values())):
        total = sum(v[0] for v in d.values())
        lines.append(f"== {pname} / {tname}: {total / 1e3:.2f} ms in {sum(v[1] for v in d.values())} events")
        for n, (t, c) in sorted(d.items(), key=lambda kv: -kv[1][0])[:top]:
            lines.append(f"  {t / 1e3:9.3f} ms {100 * t / max(total, 1e-9):5.1f}% x{c:<6d} {n}")
            for op, t_op in sorted(hlo[n].items(), key=lambda kv: -kv[1])[:4]:
                lines.append(f"  {'':9}    {t_op / 1e3:9.3f} ms  <- {op}")
    return lines


def main(argv=None):
    a = build_parser().parse_args(argv)
    print("\n".join(summarise(a.trace_dir, a.top, a.group)))


def build_parser():
    from experiments import validate
    p = validate.Parser(prog="python -m experiments.bench.profile_trace", description=__doc__.splitlines()[0])
    p.add_argument("trace_dir", help="a jax.profiler trace directory")
    p.add_argument("--top", type=int, default=30, help="events listed per program")
    validate.bool_flag(p, "group", default=True,
                       help="group event names (--no_group: one row per exact event name)")
    return p


if __name__ == "__main__":
    main()
