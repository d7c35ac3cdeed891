"""The measuring tools: the FLOP counter sees the convolutions, the trace summary groups device time."""
from __future__ import annotations

import dataclasses
import gzip
import os
import json

import jax
import numpy as np
import pytest

from experiments.bench import learner as bench_learner, profile_trace
from s2p_jax import replay as R
from s2p_jax.agents import drqv2_core


def _conv_macs(res: int, channels, cin: int = 9) -> int:
    macs, h = 0, res
    for c in channels:
        h = (h - 1) // 2 + 1
        macs += h * h * c * 9 * cin
        cin = c
    return macs


def test_flop_count_includes_the_encoder_convolutions():
    """S2P encodes 2 streams of obs (forward + backward) and next obs (forward): the count must
    exceed the conv work alone, and be about twice DrQ-v2's (one stream)."""
    cfg = dataclasses.replace(drqv2_core.DrQV2Config(), batch_size=8, channels=(8, 16),
                              hidden_dims=(32,), feature_dim=16)
    flops = {}
    for agent in ("s2p", "drqv2", "s2p_sac"):
        spec = bench_learner.agent_spec(agent, 24, cfg)
        mod = bench_learner.AGENTS[agent]
        state = jax.eval_shape(lambda k: mod.init(k, spec), jax.random.key(0))
        rb = jax.eval_shape(lambda: R.init(spec.replay_config(2, 16)))
        flops[agent] = bench_learner.count_flops(spec, state, rb, mod)
    conv = 2 * _conv_macs(24, (8, 16)) * 8                      # FLOPs of one forward of the batch
    assert flops["drqv2"] > 3 * conv                            # obs fwd+bwd (~3x) + next fwd (1x)
    assert 1.7 < flops["s2p"] / flops["drqv2"] < 2.3
    assert 1.0 < flops["s2p_sac"] / flops["s2p"] < 1.3          # same convs; wider actor heads, log-probs


def test_trace_summary_groups_device_events_by_kernel_and_hlo_op(tmp_path):
    events = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "pid": 2, "tid": 7, "name": "thread_name", "args": {"name": "Stream #14(Compute)"}},
        {"ph": "X", "pid": 1, "tid": 1, "ts": 0, "dur": 999.0, "name": "host work"},
        {"ph": "X", "pid": 2, "tid": 7, "ts": 0, "dur": 300.0, "name": "loop_add_fusion.3",
         "args": {"hlo_op": "command_buffer_26"}},
        {"ph": "X", "pid": 2, "tid": 7, "ts": 1, "dur": 100.0, "name": "loop_add_fusion.7",
         "args": {"hlo_op": "command_buffer_94"}},
        {"ph": "X", "pid": 2, "tid": 7, "ts": 2, "dur": 600.0, "name": "sm90_xmma_fprop<float>",
         "args": {"hlo_op": "cudnn-conv-bias-activation.24"}},
    ]
    d = tmp_path / "plugins" / "profile" / "run"
    d.mkdir(parents=True)
    with gzip.open(d / "host.trace.json.gz", "wt") as fh:
        json.dump({"traceEvents": events}, fh)
    lines = profile_trace.summarise(str(tmp_path), top=5)
    assert lines[0].startswith("== /device:GPU:0 / Stream #14(Compute): 1.00 ms in 3 events")
    assert "host work" not in "\n".join(lines)
    rows = [ln for ln in lines if "%" in ln]
    assert "sm90_xmma_fprop<>" in rows[0] and "60.0%" in rows[0]
    assert "loop_add_fusion" in rows[1] and "x2" in rows[1] and "40.0%" in rows[1]
    i = lines.index(rows[1])
    assert "command_buffer_26" in lines[i + 1] and np.isclose(float(lines[i + 1].split()[0]), 0.3)


def test_gpu_runs_names_deviations_and_kills_runs_that_ignore_sigterm():
    """The device helper must return before the call limit even if a run ignores SIGTERM."""
    import subprocess
    import sys
    import time

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import gpu_runs

    assert gpu_runs.run_name(["--task=x_shape", "--method=drqv2"], "D") == "D_x_shape_drqv2_s0x1"
    assert gpu_runs.run_name(["--reach_orientation_scale=2", "--num_seeds=3"], "D") == \
        "D_trapezoid_s2p_drqv2_orient2_s0x3"
    assert gpu_runs.run_name(["--complete_dist_mm=1.5", "--reach_orientation_scale=2"], "D") == \
        "D_trapezoid_s2p_drqv2_orient2_eps1.5_s0x1"
    assert gpu_runs.run_name(["--complete_dist_mm=1"], "D") == "D_trapezoid_s2p_drqv2_s0x1"
    assert gpu_runs.run_name(["--complete_dist_mm=2.0"], "D") == "D_trapezoid_s2p_drqv2_eps2_s0x1"
    assert gpu_runs.run_name(["--reward.complete_dist_mm=2.0", "--reward.reach_orientation_scale=2"], "D") == \
        "D_trapezoid_s2p_drqv2_orient2_eps2_s0x1"                                # the dotted flags
    t0 = time.time()
    polite = subprocess.Popen(["sleep", "30"])                                  # dies on SIGTERM
    stubborn = subprocess.Popen(["bash", "-c", "trap '' TERM; sleep 30"])      # needs SIGKILL
    quick = subprocess.Popen(["true"])
    walls = gpu_runs.wait_all([("p", polite, t0), ("s", stubborn, t0), ("q", quick, t0)],
                              timeout=1.0, grace=1.0, poll=0.1)
    assert time.time() - t0 < 10 and set(walls) == {"p", "s", "q"}
    assert walls["q"] < 1.0 and polite.returncode == -15 and stubborn.returncode == -9


def test_gpu_runs_code_digest_matches_its_commit_and_catches_a_wrong_one(tmp_path, capsys):
    """The device tree has no .git: run.json's code_digest is checked here against the
    commit the caller passed; a wrong hash or an uncommitted edit is a mismatch."""
    import subprocess
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import gpu_runs

    repo = tmp_path / "repo"
    (repo / "s2p_jax").mkdir(parents=True)
    (repo / "s2p_jax" / "a.py").write_text("x = 1\n")
    (repo / "README.md").write_text("not code\n")

    def git(*args):
        return subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *args],
                              check=True, capture_output=True, text=True).stdout.strip()
    git("init", "-q")
    git("add", "-A")
    git("commit", "-q", "-m", "one")
    first = git("rev-parse", "--short", "HEAD")
    (repo / "s2p_jax" / "a.py").write_text("x = 2\n")
    edited = gpu_runs.code_digest(str(repo))
    git("commit", "-qam", "two")
    second = git("rev-parse", "--short", "HEAD")
    (repo / "README.md").write_text("docs do not count\n")
    assert gpu_runs.code_digest(str(repo)) == edited == gpu_runs.commit_digest(str(repo), second)
    assert gpu_runs.commit_digest(str(repo), first) != edited
    runs = []
    for name, commit in (("right", second), ("wrong", first), ("absent", "deadbee")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "run.json").write_text(json.dumps({"commit": commit, "code_digest": edited}))
        runs.append(str(tmp_path / name))
    assert gpu_runs.verify(runs[:1], str(repo))
    assert not gpu_runs.verify(runs[1:2], str(repo)) and not gpu_runs.verify(runs[2:], str(repo))
    out = capsys.readouterr().out
    assert f"right: ok: commit {second}" in out and "wrong: MISMATCH" in out and "not in" in out


def test_gpu_runs_keeps_the_record_of_every_call_of_a_resumed_run(tmp_path):
    """run.json of a run cut and resumed twice lists the three calls and their total wall clock."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import gpu_runs

    path = str(tmp_path / "run.json")
    for wall, resumed in [(300.0, False), (250.5, True), (40.0, True)]:
        info = gpu_runs.with_earlier_segments(path, {"wall_seconds": wall, "resumed": resumed})
        with open(path, "w") as fh:
            json.dump(info, fh)
    assert [x["wall_seconds"] for x in info["segments"]] == [300.0, 250.5, 40.0]
    assert info["wall_seconds_total"] == 590.5 and info["wall_seconds"] == 40.0
    fresh = gpu_runs.with_earlier_segments(path, {"wall_seconds": 1.0, "resumed": False})
    assert len(fresh["segments"]) == 1        # a new run does not inherit an old record


def test_seed_mode_picks_the_fastest_float32_row_for_the_seed_count(tmp_path):
    """tools/seed_mode.py hands gpu_session.sh the learner mode measured fastest (defaults when none)."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import seed_mode

    row = lambda n, mode, impl, ms, dt="float32": dict(num_seeds=n, seed_updates=mode, conv_impl=impl,
                                                       conv_dtype=dt, ms=ms, finite=True)
    a, b = tmp_path / "xla.json", tmp_path / "im2col.json"
    a.write_text(json.dumps([row(1, "-", "xla", 4.0), row(3, "vmap", "xla", 11.0), row(3, "map", "xla", 12.0),
                             row(5, "vmap", "xla", 19.0), row(5, "map", "xla", 20.0),
                             row(5, "vmap", "xla", 1.0, dt="bfloat16")]))
    b.write_text(json.dumps([row(1, "-", "im2col", 6.0), row(3, "vmap", "im2col", 13.0),
                             row(5, "vmap", "im2col", 15.0)]))
    assert seed_mode.main(["3", str(a), str(b)]) == "vmap xla"
    assert seed_mode.main(["5", str(a), str(b)]) == "vmap im2col"     # the bf16 row does not count
    assert seed_mode.main(["1", str(a), str(b)]) == "auto xla"
    assert seed_mode.main(["5", str(tmp_path / "missing.json")]) == "auto xla"


def test_bench_train_loop_only_reports_throughput_and_a_60k_projection(capsys):
    """The seed-scaling benchmark (issue 5) runs on CPU at smoke size and prints its projection."""
    from experiments.bench import train as bench_train
    out = bench_train.main(["--preset=smoke", "--task=square", "--num_envs=2", "--chunk_iters=2",
                            "--repeats=1", "--loop_only"])
    printed = capsys.readouterr().out
    assert out["loop_s"] > 0 and out["fps"] > 0 and out["first_chunk_s"] > out["loop_s"]
    assert "60K frames per seed, projected:" in printed and "| part" not in printed


def test_learner_bench_vmaps_seeds_with_their_own_state(capsys, tmp_path):
    """`--num_seeds 1,2 --seed_updates vmap,map`: one row per seed count and mode, written to --json."""
    out = tmp_path / "rows.json"
    rows = bench_learner.main(["--agents", "drqv2", "--quick", "--batch", "4", "--res", "16",
                               "--num_seeds", "1,2", "--seed_updates", "vmap,map", "--no_flops",
                               "--json", str(out)])
    assert [(r["num_seeds"], r["seed_updates"]) for r in rows] == [(1, "-"), (2, "vmap"), (2, "map")]
    assert all(r["finite"] and r["ms"] > 0 for r in rows)
    assert "seeds" in capsys.readouterr().out
    assert json.loads(out.read_text()) == json.loads(json.dumps(rows))
    with pytest.raises(SystemExit) as e:                 # validate.UsageError: one line, in the exit
        bench_learner.main(["--agents", "drqv2", "--quick", "--seed_updates", "pmap"])
    assert "'pmap'" in str(e.value.code) and "\n" not in str(e.value.code)
    with pytest.raises(SystemExit) as e:
        bench_learner.main(["--agents", "ppo", "--quick"])
    assert "'ppo'" in str(e.value.code)


def test_learner_bench_times_s2p_sac():
    rows = bench_learner.main(["--agents", "s2p_sac", "--quick", "--batch", "4", "--res", "16", "--no_flops"])
    assert [r["agent"] for r in rows] == ["s2p_sac"] and rows[0]["finite"] and rows[0]["ms"] > 0


def test_learner_bench_times_maple():
    rows = bench_learner.main(["--agents", "maple", "--quick", "--batch", "4", "--res", "16", "--no_flops"])
    assert [r["agent"] for r in rows] == ["maple"] and rows[0]["finite"] and rows[0]["ms"] > 0


def test_gpu_runs_snapshot_packs_runs_still_going_and_finished_ones(tmp_path):
    """A detached launch (gpu_session.sh paperbg) is packed by later calls: a run still
    going is marked running with its wall clock so far, a finished one keeps its rc."""
    import sys
    import tarfile
    import time

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import gpu_runs

    root = tmp_path / "runs"
    runs = []
    for name in ("going", "done"):
        (root / name).mkdir(parents=True)
        (root / name / "metrics.jsonl").write_text(json.dumps({"frames": 2560, "eval_success": 0.5}) + "\n")
        (root / f"{name}.log").write_text("line\n")
        runs.append({"name": name, "logdir": str(root / name), "args": [f"--task={name}"],
                     "log": str(root / f"{name}.log"), "t0": time.time() - 100, "pid": 1, "resumed": False})
    (root / "launch.json").write_text(json.dumps({"commit": "abc", "device": "GPU", "date": "D",
                                                  "code_digest": "d", "compile_cache_files_at_start": 0,
                                                  "runs": runs}))
    gpu_runs.write_rc(str(root), "done", 0, 42.0)
    out = tmp_path / "out"
    out.mkdir()
    gpu_runs.main(["--snapshot", str(root), str(out), "snap"])
    going = json.loads((root / "going" / "run.json").read_text())
    done = json.loads((root / "done" / "run.json").read_text())
    assert going["running"] and going["returncode"] is None and 99 <= going["wall_seconds"] < 200
    assert not done["running"] and done["returncode"] == 0 and done["wall_seconds"] == 42.0
    assert going["commit"] == "abc" and going["concurrent_runs"] == 2
    with tarfile.open(out / "snap.tar.gz") as tar:
        names = set(tar.getnames())
    assert {"going/metrics.jsonl", "going/run.json", "done/run.json", "done/log_tail.txt"} <= names


def test_gpu_runs_only_new_starts_the_runs_not_started_before(tmp_path, monkeypatch, capsys):
    """`--only_new` (a later paperbg call on a held machine): runs whose directory exists are left
    alone; with none new, nothing is started or written (the earlier launch's record stays)."""
    import datetime
    import subprocess
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import gpu_runs

    started = []
    real_popen = subprocess.Popen
    def popen(cmd, **kw):   # the runs become `true`; other commands (the device query) run as they are
        if "experiments.run" in cmd:
            started.append(cmd)
            cmd = ["true"]
        return real_popen(cmd, **kw)
    monkeypatch.setattr(gpu_runs.subprocess, "Popen", popen)
    root, out = tmp_path / "runs", tmp_path / "out"
    out.mkdir()
    date = datetime.date.today().isoformat()
    (root / f"{date}_trapezoid_s2p_drqv2_s1x1").mkdir(parents=True)
    (root / "launch.json").write_text("earlier")
    specs = ["--task=trapezoid --method=s2p_drqv2 --seed=1", "--task=trapezoid --method=drqv2 --seed=2"]
    args = ["--out", str(out), "--root", str(root), "--only_new", "--timeout", "20", "--grace", "1"]
    gpu_runs.main(args + ["--tag", "none", "--", specs[0]])
    assert started == [] and (root / "launch.json").read_text() == "earlier" and not (out / "none.tar.gz").exists()
    assert "no new run to start" in capsys.readouterr().out
    gpu_runs.main(args + ["--tag", "more", "--"] + specs)
    assert len(started) == 1 and "--method=drqv2" in started[0] and "--resume" not in started[0]
    launch = json.loads((root / "launch.json").read_text())
    assert [r["name"] for r in launch["runs"]] == [f"{date}_trapezoid_drqv2_s2x1"] and (out / "more.tar.gz").exists()


def test_gpu_runs_next_wave_waits_for_the_compiles_of_the_one_before(tmp_path):
    """`--wave`: a wave starts once each run before it has logged 'compiled in' or ended."""
    import subprocess
    import sys
    import time

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import gpu_runs

    logs = {n: open(tmp_path / f"{n}.log", "w") for n in ("slow", "crash")}
    slow = subprocess.Popen(["bash", "-c", "sleep 1.5; echo 'compiled in 1 s'; sleep 30"], stdout=logs["slow"])
    crash = subprocess.Popen(["bash", "-c", "exit 3"], stdout=logs["crash"])
    t0, ended = time.time(), []
    walls = gpu_runs.wait_compiled([("slow", slow, t0, logs["slow"]), ("crash", crash, t0, logs["crash"])],
                                   deadline=t0 + 20, poll=0.1, on_exit=lambda name, proc, wall: ended.append(name))
    waited = time.time() - t0
    assert 1.4 < waited < 10 and ended == ["crash"] and slow.poll() is None
    assert list(walls) == ["crash"] and walls["crash"] < 1.0                    # its wall when it ended
    assert gpu_runs.wait_all([("crash", crash, t0)], timeout=5, grace=1, walls=walls) == walls
    t1 = time.time()
    gpu_runs.wait_compiled([("never", subprocess.Popen(["sleep", "30"]), t1, logs["crash"])],
                           deadline=t1 + 0.5, poll=0.1)
    assert time.time() - t1 < 5                                                  # the deadline holds
    slow.kill()


def test_mps_ab_keeps_mps_only_when_every_bench_gained(tmp_path, capsys):
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import mps_ab

    for mode, ms in (("slice", (8.0, 4.0)), ("mps", (6.0, 3.6))):
        for i, m in enumerate(ms, 1):
            (tmp_path / f"{mode}_{i}.json").write_text(json.dumps([{"agent": "s2p", "ms": m}]))
    assert mps_ab.main([str(tmp_path), "1.1"]) == 0                            # 12 / 9.6 = 1.25
    assert "gain (sum of time-sliced ms / sum of MPS ms): 1.250" in capsys.readouterr().out
    assert mps_ab.main([str(tmp_path), "1.3"]) == 1
    (tmp_path / "mps_2.json").unlink()                                          # a bench that failed
    assert mps_ab.main([str(tmp_path), "1.0"]) == 1


def test_paper_plan_keeps_the_runs_that_fit_the_budget(capsys):
    """tools/paper_plan.py: whole runs only (the replay cannot leave the device), seed outermost as
    gpu_session.sh's grid, the cold-start A/B alone when no run fits, nothing below a start's cost."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import paper_plan

    with open(os.path.join(os.path.dirname(__file__), "..", "tools", "gpu_session.sh")) as f:
        script = f.read()
    loops = [script.find(s) for s in ("for sd in ${PAPER_SEEDS", "for t in ${PAPER_TASKS",
                                      "for m in ${PAPER_METHODS:-s2p_drqv2 drqv2}")]
    assert -1 < loops[0] < loops[1] < loops[2]          # the grid order the plan counts on
    assert paper_plan.grid(["1", "2"], ["x_shape"])[:3] == [
        ("1", "x_shape", "s2p_drqv2"), ("1", "x_shape", "drqv2"), ("2", "x_shape", "s2p_drqv2")]
    counts = {b: len(paper_plan.plan(b, ["1", "2"], ["x_shape"], "abc")["runs"]) for b in (1800, 1500, 1200, 764, 554)}
    assert counts == {1800: 4, 1500: 3, 1200: 2, 764: 1, 554: 0}
    full = paper_plan.plan(1800, ["1", "2"], ["x_shape"], "abc")
    assert "PAPER_MAX" not in full["command"] and "COMMIT=abc" in full["command"] and full["calls"] >= 2
    assert "PAPER_WAVE=2 " in full["command"] and 'PAPER_AFTER="flagsab parts"' in full["command"]   # seed 2 loads seed 1's programs
    one = paper_plan.plan(764, ["1", "2"], ["x_shape"], "abc")
    assert "PAPER_MAX=1" in one["command"] and one["calls"] == 1 and "PAPER_WAVE" not in one["command"]
    assert "PAPER_PACK_AT=459" in one["command"]                                # 764 s less a start and the margin
    assert "PAPER_STOP=1" in one["command"] and "coldstart" not in one["command"]   # alone: issue 24's cold run
    assert "bash tools/gpu_session.sh coldstart" in paper_plan.plan(554, ["1"], ["x_shape"], "abc")["command"]
    assert "COLDSTART_ONE_BY_ONE" not in paper_plan.plan(554, ["1"], ["x_shape"], "abc")["command"]   # the flag A/B
    lone = paper_plan.plan(706, ["1"], ["x_shape"], "abc")      # no run (707 s), but two lone cold starts (705 s)
    assert lone["runs"] == [] and "COLDSTART_ONE_BY_ONE=1" in lone["command"] and lone["carry"] == [".whl"]
    assert '.||S2P_JAX_SERIAL_COMPILE=1"' in lone["command"]
    assert "COLDSTART_UNTIL" not in lone["command"]   # to chunk 1: a serial run compiles run_chunk after its eval
    capsys.readouterr()
    assert paper_plan.main(["420", "--tasks", "x_shape"])["command"] == "bash tools/gpu_session.sh ckpt"
    out = capsys.readouterr().out                              # a start may still be granted: the bench alone
    assert "checkpoint bench alone" in out and '".t26440e8"' not in out
    assert paper_plan.main(["299", "--tasks", "x_shape"])["command"] is None   # below it a request is refused, at a cost
    assert "ask no more" in capsys.readouterr().out
    assert paper_plan.main(["400", "--tasks", "x_shape"])["command"] is None   # not even a start and the bench
    capsys.readouterr()
    drq = paper_plan.plan(1800, ["2"], ["trapezoid"], "abc", ("drqv2",))   # one method: the grid and the script's set agree
    assert [m for _, _, m in drq["runs"]] == ["drqv2"] and 'PAPER_METHODS="drqv2"' in drq["command"]
    cold = drq["cold_run"]                  # time left after one run: issue 24's lone cold S2P run next
    assert 'PAPER_AFTER=""' in drq["command"] and 'PAPER_AFTER="flagsab"' in cold
    assert drq["then"].endswith("bash tools/gpu_session.sh seeds")        # and the seed ratio after it
    assert "then" not in paper_plan.plan(1300, ["2"], ["trapezoid"], "abc", ("drqv2",))   # no time for that
    assert "S2P_JAX_CACHE=/tmp/cold_cache" in cold and 'PAPER_METHODS="s2p_drqv2"' in cold and "PAPER_STOP=1" in cold
    assert "cold_run" not in one and 'PAPER_AFTER="flagsab parts"' in one["command"]   # 764 s: no time for it
    with pytest.raises(SystemExit):
        paper_plan.main(["1800", "--methods", "sac"])
    capsys.readouterr()
    for b in (1800, 1500, 1200, 764):   # each plan's runs fit the budget they were planned for
        n = len(paper_plan.plan(b, ["1", "2"], ["x_shape", "v_shape"], "abc")["runs"])
        assert paper_plan.runs_cost_s(n) <= b < paper_plan.runs_cost_s(n + 1)


def test_paper_plan_bench_queues_issue_24s_measurements_by_priority(capsys):
    """`paper_plan.py --bench`: with no paper run to make, the lone cold S2P run, then the seed
    ratio, then the compile-thread A/B, each kept only where it fits what is left of the budget."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import paper_plan

    full = paper_plan.bench_plan(1800, "abc")
    assert len(full) == 3 and full[1:] == [paper_plan.SEEDS, paper_plan.LONE_AB]
    assert "S2P_JAX_CACHE=/tmp/cold_cache" in full[0] and 'PAPER_SEEDS="3"' in full[0] and "COMMIT=abc" in full[0]
    assert 'PAPER_AFTER=""' in full[0] and "PAPER_PACK_AT=570" in full[0]   # the next call follows it
    assert paper_plan.bench_plan(1300, "abc")[1:] == [paper_plan.SEEDS]
    alone = paper_plan.bench_plan(800, "abc")
    assert len(alone) == 1 and 'PAPER_AFTER="flagsab"' in alone[0] and "PAPER_PACK_AT=495" in alone[0]
    assert paper_plan.bench_plan(700, "abc") == [paper_plan.SEEDS]          # no cold run: the ratio
    assert paper_plan.bench_plan(paper_plan.BENCH_MIN_S - 1, "abc") == []
    costs = {paper_plan.SEEDS: paper_plan.SEEDS_S, paper_plan.LONE_AB: paper_plan.LONE_AB_S}
    for b in range(600, 2000, 25):   # every queue fits the budget it was planned for
        cmds = paper_plan.bench_plan(b, "abc")
        spent = sum(costs.get(c, paper_plan.ALONE_S) + paper_plan.MARGIN_S for c in cmds)
        assert not cmds or paper_plan.START_S + spent <= b
    capsys.readouterr()
    assert paper_plan.main(["1800", "--bench", "--commit", "abc"])["commands"] == full
    out = capsys.readouterr().out
    assert "3 call(s)" in out and out.strip().splitlines()[1:] == full
    assert paper_plan.main(["500", "--bench"])["commands"] == []
    assert "too little" in capsys.readouterr().out


def test_program_ops_are_counted_by_source_file():
    """`experiments.bench programs`: every StableHLO op counted once, under the file whose
    line emitted it (MJX's stages as `mjx:<file>`)."""
    import jax.numpy as jnp
    from mujoco import mjx

    from experiments.bench import programs
    from mjx_envs import env as env_lib

    def here(x):
        return jnp.sin(x) * 2.0 + jnp.cos(x)
    text = jax.jit(here).lower(jnp.ones(3)).as_text(debug_info=True)
    total, counts = programs.ops_by_source(text)
    assert total == sum(1 for line in text.splitlines() if "stablehlo." in line.split(" loc(")[0]) >= 4
    assert counts["tests/test_bench_tools.py"] >= 4 and sum(counts.values()) == total

    m = env_lib.PegInHole(env_lib.EnvConfig(task="square", observation="state")).mjx_model
    text = jax.jit(lambda d: mjx.kinematics(m, d)).lower(mjx.make_data(m)).as_text(debug_info=True)
    total, counts = programs.ops_by_source(text)
    assert counts["mjx:math.py"] + counts["mjx:smooth.py"] + counts["mjx:scan.py"] > total / 2


def test_run_chunk_holds_the_env_step_and_reset_once_each():
    """`bench programs --parts`: run_chunk's parts lowered alone at its shapes. XLA compiles each
    call site, so run_chunk's MJX ops must be exactly the env step's plus the env reset's (a
    second copy of either is its compile again); the policy and updates hold none."""
    from experiments import training
    from experiments.bench import programs
    cfg = training.config("smoke", task="square", num_envs=2, logdir="/tmp/unused")
    b = training.build(cfg)
    parts = programs.part_lowerings(b, cfg)
    assert set(parts) == {"env_step", "env_reset", "policy", "updates"}

    def mjx_ops(lower):
        counts = programs.ops_by_source(lower().as_text(debug_info=True))[1]
        return sum(n for src, n in counts.items() if src.startswith("mjx:"))
    chunk = mjx_ops(training.lowerings(b, cfg)["run_chunk"])
    assert chunk > 0 and chunk == mjx_ops(parts["env_step"]) + mjx_ops(parts["env_reset"])
    assert mjx_ops(parts["policy"]) == mjx_ops(parts["updates"]) == 0


def test_eval_frames_picks_each_episode_at_the_same_phase(tmp_path):
    """tools/eval_frames.py: one row per eval GIF, one column per fraction of that episode (a
    3-frame and a 5-frame episode both show their first, middle and last frames)."""
    import sys
    from experiments.rundir import write_gif
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
    import eval_frames
    gifs = []
    for n in (3, 5):
        frames = np.zeros((n, 8, 8, 3), np.uint8)
        frames[:, :, :, 0] = (np.arange(n) * 50)[:, None, None]          # frame i is red 50 i
        gifs.append(str(tmp_path / f"e{n}.gif"))
        write_gif(gifs[-1], frames)
    img = eval_frames.main(gifs + ["--at", "0,0.5,1", "--scale", "1", "--out", str(tmp_path / "g.png")])
    assert img.shape == (2 * 8 + 4, 3 * 8 + 2 * 4, 3)
    reds = [[int(img[r * 12 + 4, c * 12 + 4, 0]) for c in range(3)] for r in range(2)]
    assert reds == [[0, 50, 100], [0, 100, 200]]
    with pytest.raises(SystemExit):
        eval_frames.main(gifs + ["--at", "0,1.5", "--out", str(tmp_path / "x.png")])


def test_checkpoint_bench_times_both_modes_and_checks_the_last_save(tmp_path, monkeypatch):
    """`experiments.bench checkpoint`: per mode, one blocked time and one donated update per
    save, and the last save restores the state it was given (not the one donated after it)."""
    from experiments import validate
    from experiments.bench import checkpoint as bench_checkpoint
    out = bench_checkpoint.main(["--gb", "0.001", "--saves", "2", "--gap", "0",
                                 "--dir", str(tmp_path), "--json", str(tmp_path / "ck.json")])
    assert set(out["modes"]) == {"wait", "background"}
    for row in out["modes"].values():
        assert len(row["blocked_s"]) == len(row["update_s"]) == 2 and row["close_s"] >= 0
    assert json.load(open(tmp_path / "ck.json"))["gb"] == 0.001
    with pytest.raises(validate.UsageError, match="allowed: wait, background"):
        bench_checkpoint.main(["--modes", "wait,later"])
    # a save that wrote other bytes than it was given is caught
    from s2p_jax import checkpoint
    save = checkpoint.Checkpointer.save
    monkeypatch.setattr(checkpoint.Checkpointer, "save", lambda self, step, state, meta, wait=False: save(
        self, step, {**state, "replay": state["replay"] ^ 1}, meta, wait))
    with pytest.raises(RuntimeError, match="other bytes"):
        bench_checkpoint.time_saves(str(tmp_path / "bad"), 1000, 1, 0.0, wait=True)


def _stub_session(tmp_path):
    """gpu_session.sh copied beside stub `python` (prints XLA_FLAGS, or "unset") and `nvidia-smi`,
    its wheel install skipped; returns (script, environment without XLA_FLAGS, stubs first on PATH)."""
    stubs, site = tmp_path / "bin", tmp_path / "site"
    stubs.mkdir()
    (stubs / "python").write_text('#!/bin/bash\n[ -n "${XLA_FLAGS+x}" ] && echo "[$XLA_FLAGS]" || echo unset\n')
    (stubs / "nvidia-smi").write_text("#!/bin/bash\necho stub\n")
    for f in stubs.iterdir():
        f.chmod(0o755)
    repo = os.path.join(os.path.dirname(__file__), "..")
    script = open(os.path.join(repo, "tools", "gpu_session.sh")).read()
    script = script.replace("/tmp/site", str(site)).replace("$(ls .whl | md5sum | cut -c1-8)", "stub")
    (tmp_path / "gpu_session.sh").write_text(script)
    site.mkdir()
    (site / ".wheels-stub").write_text("")                       # skip the wheel install
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PATH"] = f"{stubs}:{env['PATH']}"
    return tmp_path / "gpu_session.sh", env


def _run_section(script, env, section):
    import subprocess
    repo = os.path.join(os.path.dirname(__file__), "..")
    return subprocess.run(["bash", str(script), section], cwd=repo, env=env, check=True, capture_output=True,
                          text=True, timeout=60).stdout


def test_coldstart_variants_pass_xla_flags_without_a_blank(tmp_path):
    """gpu_session.sh coldstart: a variant with no flags and no XLA_FLAGS in the environment runs with
    XLA_FLAGS unset (XLA aborts on " ", reading it as a flag file); flags join with one space."""
    script, base = _stub_session(tmp_path)
    for given, want in ((None, ["unset", "[--xla_gpu_autotune_level=0]"]),
                        ("--xla_dump_to=/d", ["[--xla_dump_to=/d]", "[--xla_dump_to=/d --xla_gpu_autotune_level=0]"])):
        out = tmp_path / f"out{bool(given)}"
        env = dict(base, OUT=str(out), COLDSTART_VARIANTS=".|;.|--xla_gpu_autotune_level=0")
        if given:
            env["XLA_FLAGS"] = given
        _run_section(script, env, "coldstart")
        got = [(out / f"coldstart{tag}.txt").read_text().strip() for tag in ("", "_autotunelevel0")]
        assert got == want


@pytest.mark.parametrize("flags_ab, want", [
    (None, ["unset", "[--xla_gpu_autotune_level=0]"]),          # the default: none, then the cold-start flag
    (";--a;--b --c", ["unset", "[--a]", "[--b --c]"])])
def test_flagsab_runs_the_learner_bench_under_each_item(tmp_path, flags_ab, want):
    script, env = _stub_session(tmp_path)
    env["OUT"] = str(tmp_path / "out")
    if flags_ab is not None:
        env["FLAGS_AB"] = flags_ab
    _run_section(script, env, "flagsab")
    got = sorted((tmp_path / "out").glob("flagsab_*.txt"))
    assert [f.read_text().strip() for f in got] == want


def test_coldstart_one_by_one_runs_each_variant_alone_with_its_env(tmp_path):
    """COLDSTART_ONE_BY_ONE=1: the next variant starts only once the one before has ended; a
    variant's third field (NAME=VALUE pairs) is exported for it alone and names its log."""
    script, env = _stub_session(tmp_path)
    (tmp_path / "bin" / "python").write_text(
        '#!/bin/bash\necho "start $(date +%s.%N) ${S2P_JAX_SERIAL_COMPILE:-none}"; sleep 0.5; echo "end $(date +%s.%N)"; exit 3\n')
    out = tmp_path / "out"
    printed = _run_section(script, dict(env, OUT=str(out), COLDSTART_ONE_BY_ONE="1",
                                        COLDSTART_VARIANTS=".|;.||S2P_JAX_SERIAL_COMPILE=1"), "coldstart")
    logs = [(out / f"coldstart{tag}.txt").read_text().split() for tag in ("", "_SERIALCOMPILE1")]
    assert [log[2] for log in logs] == ["none", "1"]
    assert float(logs[1][1]) >= float(logs[0][4])          # started after the first one's end
    assert "== coldstart: rc 3" in printed and "== coldstart_SERIALCOMPILE1: rc 3" in printed   # each run's own rc
