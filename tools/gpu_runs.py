"""Run several `experiments.run` trainings on the device machine and pack their results.

    python tools/gpu_runs.py --out $OUT --tag trapezoid --commit HASH -- \
        "--task=trapezoid --method=s2p_drqv2 --num_seeds=3" \
        "--task=trapezoid --method=drqv2 --num_seeds=3"

Each quoted argument is one run (flags for experiments.run). Runs start at
once as separate processes (their compiles overlap on the CPU cores; their
GPU work shares the one GPU, so each run's wall-clock includes waiting for
the others: `run.json` records how many ran together). Per run, the small
files (config.json, metrics.jsonl, the last eval GIF, the log tail and
run.json with the exact command, commit, device, date and wall-clock) go
into OUT/TAG.tar.gz, which unpacks as results/<date>_<task>_<method>_...

The device copy has no .git, so `--commit` is whatever the caller passed.
run.json also records `code_digest`, a hash of the code the run imported
(the .py files of the package folders and pyproject.toml), and

    python tools/gpu_runs.py --verify results/<run> ...

checks it here against the recorded commit: a wrong hash or a tree with
uncommitted changes shows as a mismatch.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
import shlex
import subprocess
import sys
import tarfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from experiments import compile_cache, validate  # noqa: E402  (no jax import)


def _device() -> str:
    try:
        return subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                              capture_output=True, text=True, timeout=30).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


CODE_DIRS = ("mjx_envs", "s2p_jax", "experiments", "tools")


def _is_code(path: str) -> bool:
    return path == "pyproject.toml" or (path.endswith(".py") and path.split("/", 1)[0] in CODE_DIRS)


def _digest(files: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for path in sorted(files):
        h.update(path.encode() + b"\0" + hashlib.sha256(files[path]).digest())
    return h.hexdigest()[:16]


def code_digest(root: str) -> str:
    """Hash of the Python code and pyproject.toml under `root` (what a run imports)."""
    files = {}
    for top in CODE_DIRS:
        for d, dirs, names in os.walk(os.path.join(root, top)):
            dirs[:] = [x for x in dirs if x != "__pycache__"]
            for n in names:
                rel = os.path.relpath(os.path.join(d, n), root).replace(os.sep, "/")
                if _is_code(rel):
                    with open(os.path.join(d, n), "rb") as fh:
                        files[rel] = fh.read()
    if os.path.exists(os.path.join(root, "pyproject.toml")):
        with open(os.path.join(root, "pyproject.toml"), "rb") as fh:
            files["pyproject.toml"] = fh.read()
    return _digest(files)


def commit_digest(repo: str, commit: str) -> str:
    """code_digest of the tree of `commit` in the git repository `repo`."""
    names = subprocess.run(["git", "-C", repo, "ls-tree", "-r", "--name-only", commit], check=True,
                           capture_output=True, text=True).stdout.split()
    return _digest({n: subprocess.run(["git", "-C", repo, "show", f"{commit}:{n}"], check=True,
                                      capture_output=True).stdout for n in names if _is_code(n)})


def verify(run_dirs: list[str], repo: str) -> bool:
    """Print, per results folder, whether its code_digest matches its recorded commit."""
    ok = True
    for d in run_dirs:
        with open(os.path.join(d, "run.json")) as fh:
            info = json.load(fh)
        if "code_digest" not in info:
            print(f"{d}: no code_digest (recorded before it existed); commit {info.get('commit')}")
            continue
        try:
            want = commit_digest(repo, info["commit"])
        except subprocess.CalledProcessError:
            print(f"{d}: MISMATCH: commit {info['commit']!r} is not in {repo}")
            ok = False
            continue
        match = want == info["code_digest"]
        ok &= match
        print(f"{d}: {'ok' if match else 'MISMATCH'}: commit {info['commit']} "
              f"(digest {want}), run {info['code_digest']}")
    return ok


def _flag(args: list[str], name: str, default: str) -> str:
    """The last value of `--name=V` or its dotted form (`--reward.name=V`, experiments.config)."""
    value = default
    for a in args:
        flag, eq, v = a.partition("=")
        if eq and flag.startswith("--") and flag[2:].rpartition(".")[2] == name:
            value = v
    return value


def run_name(args: list[str], date: str) -> str:
    """<date>_<task>_<method>[_orient<k>][_eps<mm>]_s<seed>x<num_seeds> (the results/ folder name).

    The optional parts name the reward deviations of docs/learning.md.
    """
    orient = _flag(args, "reach_orientation_scale", "0")
    eps = _flag(args, "complete_dist_mm", "1.0")
    return "_".join([date, _flag(args, "task", "trapezoid"), _flag(args, "method", "s2p_drqv2"),
                     *([f"orient{orient}"] if float(orient) else []),
                     *([f"eps{float(eps):g}"] if float(eps) != 1.0 else []),
                     f"s{_flag(args, 'seed', '0')}x{_flag(args, 'num_seeds', '1')}"])


def chunks_until(logdir: str, frames: int, frames_per_chunk: int = 2560) -> int:
    """Chunks a run in `logdir` still needs to reach `frames` (its config.json's chunk size,
    else the default 2560; the chunks done are the last metrics line's)."""
    done = 0
    try:
        with open(os.path.join(logdir, "config.json")) as fh:
            frames_per_chunk = json.load(fh)["derived"]["frames_per_chunk"]
        with open(os.path.join(logdir, "metrics.jsonl")) as fh:
            lines = [json.loads(x) for x in fh if x.strip()]
        done = max((x.get("chunk", 0) for x in lines), default=0)
    except (OSError, ValueError, KeyError):
        pass
    return max(0, -(-frames // frames_per_chunk) - done)


def wait_all(procs, timeout: float, grace: float, poll: float = 1.0, on_exit=None,
             walls: dict[str, float] | None = None) -> dict[str, float]:
    """Wait for (name, Popen, t0) runs; SIGTERM at `timeout`, SIGKILL `grace` s later.

    run.py checkpoints after the chunk it is in when SIGTERM comes; a chunk
    (or a compile) longer than the grace is killed so the caller can still pack
    what was written before the device call's own limit. Returns wall seconds
    (`walls`: those of runs already seen to end, e.g. by `wait_compiled`).
    """
    deadline, kill_at = time.time() + timeout, float("inf")
    walls = dict(walls or {})
    while len(walls) < len(procs):
        for name, proc, t0 in procs:
            if name not in walls and proc.poll() is not None:
                walls[name] = time.time() - t0
                if on_exit is not None:
                    on_exit(name, proc, walls[name])
        if time.time() > deadline:
            for _, proc, _ in procs:
                if proc.poll() is None:
                    proc.terminate()
            kill_at, deadline = time.time() + grace, float("inf")
        if time.time() > kill_at:
            for _, proc, _ in procs:
                if proc.poll() is None:
                    proc.kill()
            kill_at = float("inf")
        time.sleep(poll)
    return walls


def with_earlier_segments(path: str, info: dict) -> dict:
    """A resumed run keeps the run.json of its earlier calls: `segments` lists every
    call's record in order, `wall_seconds_total` sums them."""
    earlier = []
    if info.get("resumed") and os.path.exists(path):
        with open(path) as fh:
            old = json.load(fh)
        earlier = old.get("segments", [{k: v for k, v in old.items() if k != "segments"}])
    segments = [*earlier, dict(info)]
    return {**info, "segments": segments,
            "wall_seconds_total": round(sum(x["wall_seconds"] for x in segments), 1)}


def pack(tar_path: str, launch: dict, status: dict[str, tuple[int | None, float]]) -> None:
    """Write each run's run.json and put its small files into `tar_path`.

    `launch` is what main recorded when it started the runs (launch.json);
    `status` maps a run's name to (return code, or None while it runs; wall s).
    """
    with tarfile.open(tar_path, "w:gz") as tar:
        for r in launch["runs"]:
            name, logdir = r["name"], r["logdir"]
            returncode, wall = status[name]
            info = {"command": "python -m experiments.run " + " ".join(r["args"]),
                    "commit": launch["commit"], "code_digest": launch["code_digest"],
                    "device": launch["device"], "date": launch["date"],
                    "wall_seconds": round(wall, 1), "returncode": returncode,
                    "running": returncode is None,
                    "concurrent_runs": len(launch["runs"]), "resumed": r["resumed"],
                    # compile time is only "compile included" with a cold cache
                    "compile_cache_files_at_start": launch["compile_cache_files_at_start"]}
            info = with_earlier_segments(os.path.join(logdir, "run.json"), info)
            with open(os.path.join(logdir, "run.json") if os.path.isdir(logdir) else os.devnull, "w") as fh:
                json.dump(info, fh, indent=1)
            with open(r["log"]) as fh:
                tail = fh.readlines()[-60:]
            print(f"== {name}: rc {returncode}, {wall:.0f} s; {info['command']}")
            print("".join(tail[-8:]), end="")
            if not os.path.isdir(logdir):
                continue
            with open(os.path.join(logdir, "log_tail.txt"), "w") as fh:
                fh.writelines(tail)
            for f in ("config.json", "metrics.jsonl", "run.json", "log_tail.txt"):
                if os.path.exists(os.path.join(logdir, f)):
                    tar.add(os.path.join(logdir, f), arcname=f"{name}/{f}")
            vids = sorted(os.listdir(os.path.join(logdir, "videos"))) if os.path.isdir(
                os.path.join(logdir, "videos")) else []
            if vids:
                tar.add(os.path.join(logdir, "videos", vids[-1]), arcname=f"{name}/{vids[-1]}")
            _print_curve(os.path.join(logdir, "metrics.jsonl"))


def snapshot(root: str, out: str, tag: str) -> None:
    """Pack the runs that a (detached) main started under `root`, finished or not.

    A run still going gets `running: true` and its wall clock so far; its
    metrics.jsonl holds every chunk and eval it has finished.
    """
    with open(os.path.join(root, "launch.json")) as fh:
        launch = json.load(fh)
    status = {}
    for r in launch["runs"]:
        rc_path = os.path.join(root, r["name"] + ".rc")
        if os.path.exists(rc_path):
            with open(rc_path) as fh:
                rc, wall = json.load(fh)
        else:
            rc, wall = None, time.time() - r["t0"]
        status[r["name"]] = (rc, wall)
    pack(os.path.join(out, f"{tag}.tar.gz"), launch, status)


def main(argv=None):
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--verify":
        repo = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
        sys.exit(0 if verify(argv[1:], repo) else 1)
    if argv and argv[0] == "--snapshot":
        if len(argv) != 4:
            sys.exit("usage: gpu_runs.py --snapshot ROOT OUT TAG")
        snapshot(*argv[1:])
        return
    p = validate.Parser(prog="python tools/gpu_runs.py", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="directory of the packed results (required)")
    p.add_argument("--tag", required=True, help="name of the pack (required)")
    p.add_argument("--commit", default="unknown", help="commit recorded in launch.json")
    p.add_argument("--root", default="/tmp/runs", help="directory of the run directories")
    p.add_argument("--timeout", type=float, default=480.0, help="seconds before runs are sent SIGTERM")
    p.add_argument("--grace", type=float, default=40.0,
                   help="seconds a run gets after SIGTERM (to finish its chunk and checkpoint) "
                        "before SIGKILL; keep timeout + grace + ~20 s of packing under the call limit")
    validate.bool_flag(p, "resume",
                       help="continue runs whose run directory exists (a call cut off earlier)")
    p.add_argument("--until_frames", type=int, default=None,
                   help="breadth first: stop each run (checkpointed, resumable) at the first chunk that "
                        "reaches this many frames; runs already there are not started [default: the runs' budget]")
    validate.bool_flag(p, "only_new",
                       help="start only the runs whose run directory does not exist yet (a later call that adds "
                            "runs to a held machine's set); with none new, write nothing")
    p.add_argument("--wave", type=int, default=0,
                   help="start the runs in waves of this many: a wave starts once every run of the one "
                        "before has logged 'compiled in' (or ended), so that runs differing only in data, "
                        "e.g. the seed, can load the programs from the compilation cache instead of compiling "
                        "them again on the same cores [default: 0, all at once]")
    p.add_argument("runs", nargs="+", help="experiments.run flags of each run, one string per run")
    a = p.parse_args(argv)
    if a.wave < 0:
        p.error(f"--wave={a.wave}: must be >= 0 (0 starts every run at once)")
    date = datetime.date.today().isoformat()
    if a.only_new:
        new = [spec for spec in a.runs if not os.path.isdir(os.path.join(a.root, run_name(shlex.split(spec), date)))]
        for spec in a.runs:
            if spec not in new:
                print(f"== {run_name(shlex.split(spec), date)}: started before, not started again")
        if not new:
            print("== no new run to start")
            return
        a.runs = new
    cache = compile_cache.cache_dir()
    launch = {"commit": a.commit, "device": _device(), "date": date,
              "code_digest": code_digest(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")),
              "compile_cache_files_at_start": sum(len(f) for _, _, f in os.walk(cache))
              if os.path.isdir(cache) else 0, "runs": []}
    procs, walls = [], {}
    record_rc = lambda name, proc, wall: write_rc(a.root, name, proc.returncode, wall)  # noqa: E731
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", PYTHONUNBUFFERED="1")
    os.makedirs(a.root, exist_ok=True)
    t_start = time.time()
    for i, spec in enumerate(a.runs):
        if a.wave and i and i % a.wave == 0:
            _write_launch(a.root, launch)
            walls.update(wait_compiled(procs[-a.wave:], deadline=t_start + a.timeout, on_exit=record_rc))
        args = shlex.split(spec)
        name = run_name(args, date)
        if any(name == r["name"] for r in launch["runs"]):   # same task/method/seeds twice: number them
            name += f"_{len(procs)}"
        logdir = os.path.join(a.root, name)
        cmd = [sys.executable, "-m", "experiments.run", *args, f"--logdir={logdir}", "--no_progress"]
        if a.resume and os.path.isdir(logdir):
            cmd.append("--resume")
        if a.until_frames is not None:
            left = chunks_until(logdir, a.until_frames)
            if left == 0:
                print(f"== {name}: at {a.until_frames} frames already, not started")
                continue
            cmd.append(f"--stop_after_chunks={left}")
        log_path = os.path.join(a.root, name + ".log")
        log = open(log_path, "w")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        procs.append((name, proc, time.time(), log))
        launch["runs"].append({"name": name, "logdir": logdir, "args": args, "log": log_path,
                               "t0": procs[-1][2], "pid": proc.pid, "resumed": "--resume" in cmd})
    _write_launch(a.root, launch)
    walls = wait_all([(name, proc, t0) for name, proc, t0, _ in procs],
                     max(0.0, a.timeout - (time.time() - t_start)), a.grace, on_exit=record_rc, walls=walls)
    for *_, log in procs:
        log.close()
    pack(os.path.join(a.out, f"{a.tag}.tar.gz"), launch,
         {name: (proc.returncode, walls[name]) for name, proc, _, _ in procs})


def _write_launch(root: str, launch: dict) -> None:
    """launch.json: what `--snapshot` packs (rewritten as each wave starts)."""
    with open(os.path.join(root, "launch.json"), "w") as fh:
        json.dump(launch, fh, indent=1)


def wait_compiled(procs, deadline: float, poll: float = 2.0, on_exit=None) -> dict[str, float]:
    """Wait until every (name, Popen, t0, log) run has logged 'compiled in' or ended, or
    until `deadline`. Returns the wall seconds of those that ended (`on_exit` is told of each)."""
    waiting, ended = list(procs), {}
    while waiting and time.time() < deadline:
        for item in list(waiting):
            name, proc, t0, log = item
            if proc.poll() is not None:
                ended[name] = time.time() - t0
                if on_exit is not None:
                    on_exit(name, proc, ended[name])
                waiting.remove(item)
                continue
            with open(log.name, errors="replace") as fh:
                if "compiled in" in fh.read():
                    waiting.remove(item)
        if waiting:
            time.sleep(poll)
    return ended


def write_rc(root: str, name: str, returncode: int, wall: float) -> None:
    with open(os.path.join(root, name + ".rc"), "w") as fh:
        json.dump([returncode, wall], fh)


def _print_curve(path: str) -> None:
    if not os.path.exists(path):
        return
    by_frames: dict[int, list[float]] = {}
    last = None
    for line in open(path):
        m = json.loads(line)
        if m.get("eval_success") is not None:
            by_frames.setdefault(m["frames"], []).append(m["eval_success"])
            last = m
    pts = [f"{f / 1000:.1f}K:{sum(v) / len(v):.2f}" for f, v in sorted(by_frames.items())]
    print("   eval success (mean over seeds): " + " ".join(pts))
    if last:
        keys = ("frames", "wall_seconds", "eval_return", "eval_max_stage", "eval_end_insertion", "eval_tip_to_hole_mm",
                "eval_lateral_mm", "eval_tip_to_bottom_mm", "eval_orientation_err_deg", "eval_action_abs_3", "eval_action_sat_3")
        print("   last eval: " + ", ".join(f"{k}={last[k]:.4g}" for k in keys if last.get(k) is not None))


if __name__ == "__main__":
    main()
