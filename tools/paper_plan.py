"""What of issue 23's paper-reward runs (or, with --bench, of issue 24's measurements) fits the device time left.

    python tools/paper_plan.py BUDGET_LEFT_S [--seeds "1 2"] [--tasks x_shape] [--methods drqv2] [--commit HASH (default HEAD)]
    python tools/paper_plan.py BUDGET_LEFT_S --bench     # no paper run: issue 24's measurements alone

A run's replay (2.0 GB) cannot leave the device machine, so a run must finish within the
lease it starts in: the plan keeps the first N runs of gpu_session.sh's grid (seed outermost,
then task, then S2P before DrQ-v2) that fit the budget, started one seed's runs at a time
(the next seed's load their programs from the compilation cache), with the cold-start A/B
of XLA flags (`FLAG_AB`) in their compile window (a lone run has the GPU to itself: a lone
S2P run's run.json is issue 24's cold-run figure; where one planned run leaves time for it, a
second command starts such a run, seed 3 with its own empty cache, once the first has ended,
and a third measures the 5-seed to 1-seed loop ratio where time is left),
and the S2P update under those flags (`flagsab`) and run_chunk's compile split (`parts`) in
the last call once they have ended;
or, with too little for one run, two lone cold starts one after another (compile threads
against serial compiles), or with less the cold-start A/B (with the checkpoint bench where it
fits), or, with too little for the A/B, the checkpoint bench alone. The costs are measured figures (docs/benchmarks.md, docs/learning.md):
- one S2P run alone, cold, on an H100: 386.1 s (623b585, 86 s of it to `compiled`; its call on a
  warm machine 401.6 s; as a fresh machine's first call, with 394.1 s of run in it, the call
  reached its 600 s limit); 458 s at 2cac196;
- runs sharing one GPU: 269-275 s of compiles (four runs beside the cold-start A/B's three, H100,
  bbd09b0), then at least 205 env frames/s in all (an H100's S2P run alone: 61,440 frames in
  300 s of chunks; six runs sharing an H200 made 234, four sharing an H100 233);
- a failed start costs about 90 s of the budget; one that succeeds took 167 s (H100, 2026-12-23)
  and 262 s (H200, 2026-12-24 00:20) of the first call's held time beyond its command, 130 s of
  the budget beyond it (H200, 2026-12-24 05:40); the calls' turnover and packing about 40 s;
- under about 300 s left a request is refused as too little (though `status` may still say
  `can_start_another: true`) and costs 90 s.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess

START_S = 265                 # a machine start that succeeds, out of the budget (167 s H100 2026-12-23, 262 s H200 2026-12-24)
FAILED_START_S = 90           # one that fails
MARGIN_S = 40                 # the calls' transfers, packing and warm-window gaps
ALONE_S = 402                 # one cold S2P run alone, H100: its call on a warm machine 401.6 s (run 386.1 s, 623b585)
COMPILE_S = 275               # the compiles of runs started together, the A/B beside them
FRAMES_PER_RUN = 61_440       # 24 chunks of 2,560 frames
SHARED_FPS = 205              # env frames/s of runs sharing one GPU, at least
COLDSTART_S = 230             # the cold-start A/B alone (each variant killed at its frame-0 eval)
LONE_AB_S = 400               # two lone cold starts one after another, each to its first chunk: threaded 136.1 s
                              # (H200, 494761d), S2P_JAX_SERIAL_COMPILE=1 (each program compiled at its first call;
                              # compared at chunk 1's wall_seconds) at most its traces and compiles end to end,
                              # 41 + 199 s there; and the wheel install
LONE_AB = ('COLDSTART_ONE_BY_ONE=1 COLDSTART_VARIANTS=".|;.||S2P_JAX_SERIAL_COMPILE=1" '
           f"timeout {LONE_AB_S} bash tools/gpu_session.sh coldstart")
CKPT_S = 100                  # gpu_session.sh ckpt (bench checkpoint at the paper run's replay size, 2 saves a mode)
SEEDS_S = 330                 # gpu_session.sh seeds: the loop at 1 and 5 seeds (its call 243.9 s with the wheel install, H100, 623b585)
CALL_S = 600                  # one device command's limit
REFUSED_UNDER_S = 300         # answered "too little ... to start another" at 254 s and 299 s (twice) left, 90 s each
AFTER = "flagsab parts"       # the last call's sections once the runs have ended (gpu_session.sh PAPER_AFTER)
BASELINE = None                # a commit whose tree the cold-start A/B also runs (carried as .t<commit>), or None
# XLA flags the A/Bs time against none: the cold start in the runs' compile window, then the S2P
# update (`flagsab`) once they end; measured once each (H200, 55ca045, docs/benchmarks.md), so repeated
# for a same-call noise figure. Not any more: --xla_gpu_autotune_level=0 (its S2P update bench gave no
# result within flagsab's 150 s), --xla_gpu_enable_llvm_module_compilation_parallelism (jaxlib 0.11.2
# aborts on it as an unknown flag)
FLAG_AB = ("--xla_gpu_experimental_enable_fusion_autotuner=false", "--xla_gpu_enable_triton_gemm=false")
COLDSTART_VARIANTS = ";".join(([f".t{BASELINE}|"] if BASELINE else []) + [".|"] + [f".|{f}" for f in FLAG_AB])
FLAGS_AB = ";".join(("",) + FLAG_AB)
METHODS = ("s2p_drqv2", "drqv2")   # gpu_session.sh paper_runs's order
COLD_TASK, COLD_SEED = "trapezoid", "3"   # issue 24's lone cold S2P run (386.1 s at 623b585, 458 s at 2cac196);
                                            # seed 3: not one of issue 23's seeds 0-2, whose table it must not join
WITH_AB = [".whl"] + ([f".t{BASELINE}"] if BASELINE else [])   # what a call with the cold-start A/B carries


def grid(seeds: list[str], tasks: list[str], methods=METHODS) -> list[tuple[str, str, str]]:
    """gpu_session.sh paper_runs's order: seed outermost, then task, then method."""
    return [(s, t, m) for s in seeds for t in tasks for m in methods]


def runs_cost_s(n: int) -> float:
    """Device seconds for the first n runs of the grid, started together, start included."""
    if n <= 0:
        return 0.0
    body = ALONE_S if n == 1 else COMPILE_S + n * FRAMES_PER_RUN / SHARED_FPS
    return START_S + body + MARGIN_S


def fits(budget_s: float, total: int) -> int:
    """The most runs of a grid of `total` that finish within `budget_s`."""
    return max([n for n in range(total + 1) if runs_cost_s(n) <= budget_s], default=0)


def plan(budget_s: float, seeds: list[str], tasks: list[str], commit: str, methods=METHODS) -> dict:
    g = grid(seeds, tasks, methods)
    n = fits(budget_s, len(g))
    if n == 0:
        if budget_s >= START_S + LONE_AB_S + MARGIN_S:   # issue 24's next A/B: do the compile threads help, alone?
            return {"runs": [], "calls": 1, "command": LONE_AB, "carry": [".whl"]}
        ok = budget_s >= START_S + COLDSTART_S + MARGIN_S
        ckpt = budget_s >= START_S + COLDSTART_S + CKPT_S + MARGIN_S
        if not ok and budget_s >= max(REFUSED_UNDER_S, START_S + CKPT_S + MARGIN_S):   # the bench alone
            return {"runs": [], "calls": 1, "command": "bash tools/gpu_session.sh ckpt", "carry": [".whl"]}
        return {"runs": [], "calls": 1 if ok else 0, "carry": WITH_AB, "command": (
            f'COLDSTART_UNTIL=eval COLDSTART_VARIANTS="{COLDSTART_VARIANTS}" timeout {COLDSTART_S} '
            "bash tools/gpu_session.sh coldstart" + ("; bash tools/gpu_session.sh ckpt" if ckpt else ""))
            if ok else None}
    lease = runs_cost_s(n) - START_S                        # seconds of commands on the machine
    calls = max(1, math.ceil(lease / CALL_S))
    per_seed = len(grid(seeds[:1], tasks, methods))          # a seed's runs: its programs, once compiled,
    wave = f" PAPER_WAVE={per_seed}" if n > per_seed else ""   # load from the cache for the next seed's
    # one run: alone on the GPU (its run.json is then issue 24's cold 60K figure), one call that
    # stops it, packs it and runs AFTER in what is left; several: the cold-start A/B in their compile window
    beside = (f' PAPER_WITH="coldstart" COLDSTART_UNTIL=eval COLDSTART_VARIANTS="{COLDSTART_VARIANTS}"'
              if n > 1 else " PAPER_STOP=1")
    left = budget_s - runs_cost_s(n)
    # one run with time to spare: then issue 24's cold-run figure on the same machine, one S2P run
    # alone with an empty cache of its own, started by a later paperbg call once the planned run has
    # ended (--only_new); the planned run's call leaves PAPER_AFTER to it
    cold = n == 1 and left >= ALONE_S + MARGIN_S
    env = (f'COMMIT={commit} PAPER_TASKS="{" ".join(tasks)}" PAPER_SEEDS="{" ".join(seeds)}"'
           + (f' PAPER_METHODS="{" ".join(methods)}"' if tuple(methods) != METHODS else "")
           + (f" PAPER_MAX={n}" if n < len(g) else "") + wave + beside
           + f' PAPER_AFTER="{"" if cold else AFTER}" FLAGS_AB="{FLAGS_AB}"')
    pack_at = int(min(CALL_S - 30, budget_s - START_S - MARGIN_S))   # the first call packs by then
    out = {"runs": g[:n], "calls": calls, "carry": WITH_AB if n > 1 else [".whl"],
           "command": f"{env} PAPER_PACK_AT={pack_at} bash tools/gpu_session.sh paperbg"}
    if cold:
        out["cold_run"] = cold_run(commit, left, "flagsab")
        if left - ALONE_S - MARGIN_S >= SEEDS_S + MARGIN_S:   # issue 24's 5-seed / 1-seed loop ratio, measured again
            out["then"] = SEEDS
    return out


SEEDS = f"SEEDS_END={SEEDS_S} bash tools/gpu_session.sh seeds"


def cold_run(commit: str, left_s: float, after: str) -> str:
    """Issue 24's lone cold S2P run (seed 3, its own empty compilation cache), packed within `left_s`."""
    return (f'COMMIT={commit} S2P_JAX_CACHE=/tmp/cold_cache PAPER_TASKS="{COLD_TASK}" PAPER_SEEDS="{COLD_SEED}" '
            f'PAPER_METHODS="s2p_drqv2" PAPER_STOP=1 PAPER_AFTER="{after}" FLAGS_AB="{FLAGS_AB}" '
            f"PAPER_PACK_AT={int(min(CALL_S - 30, left_s - MARGIN_S))} bash tools/gpu_session.sh paperbg")


def bench_plan(budget_s: float, commit: str) -> list[str]:
    """Issue 24's device measurements with no paper run, one command a call on one warm machine, in
    this order, each kept where it fits what is left: the lone cold S2P run (point 1's run.json), the
    5-seed / 1-seed loop ratio (point 2), the compile-thread A/B (two lone cold starts)."""
    left = budget_s - START_S
    steps = [("cold", ALONE_S), ("seeds", SEEDS_S), ("lone_ab", LONE_AB_S)]
    kept = []
    for name, cost in steps:
        if cost + MARGIN_S <= left:
            kept.append(name)
            left -= cost + MARGIN_S
    # the cold run's call returns once the run ends; it runs the update flag A/B after it (until
    # PAPER_PACK_AT, a cap) only where nothing follows
    return [cold_run(commit, budget_s - START_S, "flagsab" if len(kept) == 1 else "") if name == "cold"
            else SEEDS if name == "seeds" else LONE_AB for name in kept]


BENCH_MIN_S = START_S + min(SEEDS_S, LONE_AB_S, ALONE_S) + MARGIN_S   # the least that bench_plan fills


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("budget_s", type=float, help="status's budget_left_s")
    p.add_argument("--seeds", default="1 2")
    p.add_argument("--tasks", default="x_shape v_shape trapezoid")
    p.add_argument("--methods", default=" ".join(METHODS), help="a subset, in this order (gpu_session.sh PAPER_METHODS)")
    p.add_argument("--commit", help="default: this checkout's HEAD (the device copy has no .git)")
    p.add_argument("--bench", action="store_true",
                   help="no paper run: issue 24's lone cold S2P run, seed ratio and compile-thread A/B, as fit")
    a = p.parse_args(argv)
    if a.commit is None:
        here = os.path.dirname(os.path.abspath(__file__))
        git = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        a.commit = git.stdout.strip() or "unknown"
    if a.bench:
        cmds = bench_plan(a.budget_s, a.commit)
        print(f"{a.budget_s:.0f} s: {len(cmds)} call(s) of issue 24's measurements on one warm machine, "
              "each within 30 s of the previous reply; carry [\".whl\"]" if cmds else
              f"{a.budget_s:.0f} s: too little for a start and the shortest of issue 24's measurements ({BENCH_MIN_S} s)")
        for c in cmds:
            print(c)
        return {"runs": [], "commands": cmds, "carry": [".whl"]}
    methods = a.methods.split()
    if not methods or any(m not in METHODS for m in methods):
        p.error(f"--methods={a.methods!r}: each must be one of {', '.join(METHODS)}")
    out = plan(a.budget_s, a.seeds.split(), a.tasks.split(), a.commit, methods)
    if out["command"] is None:
        refused = (f"; under about {REFUSED_UNDER_S} s a request is refused as 'too little device-machine "
                   f"time' and still costs a failed start's {FAILED_START_S} s: ask no more") if a.budget_s < REFUSED_UNDER_S else ""
        print(f"{a.budget_s:.0f} s: too little for a start and the cold-start A/B "
              f"({START_S + COLDSTART_S + MARGIN_S} s){refused}")
        return out
    names = ", ".join(f"{t} {m} s{s}" for s, t, m in out["runs"])
    bench_only = out["command"] == "bash tools/gpu_session.sh ckpt"
    if names:
        what = f"{len(out['runs'])} run(s), {names}; about {out['calls']} call(s)"
    elif bench_only:
        what = f"no run or cold-start A/B fits ({START_S + COLDSTART_S + MARGIN_S} s); the checkpoint bench alone"
    elif out["command"] == LONE_AB:
        what = "no run fits; two lone cold starts one after another, compile threads against serial compiles"
    else:
        what = "no run fits; the cold-start A/B alone" + (" and the checkpoint bench" if "ckpt" in out["command"] else "")
    print(f"{a.budget_s:.0f} s: {what}")
    print(out["command"])
    print("carry " + json.dumps(out["carry"]) + ("" if bench_only or out["command"] == LONE_AB or not BASELINE else (
        f" (the A/B baseline tree: mkdir .t{BASELINE} && git archive {BASELINE} "
        f"mjx_envs s2p_jax experiments assets pyproject.toml | tar -x -C .t{BASELINE})")))
    if bench_only:
        return out
    if out.get("cold_run"):
        print("then, in the next call once that run has ended (within 30 s of the reply), issue 24's lone cold "
              "S2P run (its own empty compilation cache):\n" + out["cold_run"])
        if out.get("then"):
            print("then, in the call after it: " + out["then"])
    if out["calls"] > 1:
        print("then the same command again within 30 s of each reply; the last call adds PAPER_STOP=1 "
              "and PAPER_PACK_AT a little under the budget_left_s its reply's lease gives (once the runs "
              f"end it runs PAPER_AFTER's {AFTER} until then)")
    return out


if __name__ == "__main__":
    main()
