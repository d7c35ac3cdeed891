"""experiments.run end to end on the MJX env (CPU, tiny): outputs, stop + resume = uninterrupted, errors.

One static config for every run here, so the chunk / eval / init programs
compile once (experiments.run.build memoises them; ~3-4 min on 2 cores cold,
the persistent compilation cache makes re-runs fast).
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from experiments import config, run, rundir, training, validate

TINY = ["--preset=smoke", "--task=square", "--frames=160", "--log_every=40", "--warmup_frames=40",
        "--num_expl_steps=20", "--eval_every=80", "--checkpoint_every=80", "--max_episode_steps=20",
        "--image_size=16", "--eval_episodes=2", "--num_envs=2", "--utd=2", "--batch_size=16",
        "--no_progress"]
VOLATILE = ("fps", "chunk_seconds", "wall_seconds")
# TINY as experiments.training.config overrides (the notebook's SEED_SWEEP_OVERRIDES)
TINY_OVERRIDES = dict(frames=160, log_every=40, warmup_frames=40, num_expl_steps=20, eval_every=80,
                      checkpoint_every=80, max_episode_steps=20, image_size=16, eval_episodes=2, num_envs=2,
                      utd=2, batch_size=16)
NOTEBOOK_SEEDS = 3     # NUM_SEEDS in experiments/notebooks/seed_sweep.ipynb


def _lines(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as fh:
        return [json.loads(x) for x in fh]


def _stable(lines):
    return [{k: v for k, v in x.items() if k not in VOLATILE} for x in lines]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    full = run.main(TINY + [f"--logdir={root}/full"])
    part = run.main(TINY + [f"--logdir={root}/part", "--stop_after_chunks=2"])
    stopped = _lines(part)
    shutil.copytree(part, f"{root}/stopped_copy")
    run.main(["--resume", f"--logdir={part}", "--no_progress"])
    return {"root": root, "full": full, "part": part, "stopped": stopped}


def test_outputs(runs):
    d = runs["full"]
    cfg = json.load(open(os.path.join(d, "config.json")))
    assert cfg["run"]["task"] == "square" and cfg["derived"]["total_chunks"] == 4
    lines = _lines(d)
    assert [x["frames"] for x in lines] == [0, 40, 80, 120, 160]
    for key in ("frames", "seed", "train_return", "eval_success", "eval_return", "fps"):
        assert all(key in x for x in lines)
    assert lines[-1]["eval_success"] is not None and lines[-1]["updates"] > 0
    # learner metrics exist only where the chunk updated (no 0.0 placeholders before warm-up)
    assert all((x["critic_loss"] is None) == (x["updates"] == 0) for x in lines[1:])
    assert isinstance(lines[-1]["critic_loss"], float)
    # eval diagnostics of the final states: the stage reached, distance and angle to the hole
    last = lines[-1]
    assert 0 <= last["eval_stage"] <= last["eval_max_stage"] <= 3
    # the fractions of episodes by final stage add up to 1 and give the mean stage
    ends = [last[f"eval_end_{n}"] for n in ("reaching", "alignment", "insertion", "completion")]
    assert abs(sum(ends) - 1) < 1e-6 and abs(sum(i * f for i, f in enumerate(ends)) - last["eval_stage"]) < 1e-5
    assert 0 < last["eval_tip_to_hole_mm"] < 200 and 0 <= last["eval_orientation_err_deg"] < 60
    # the tip's distance to the hole axis and to the bottom centre (25 mm below the top centre)
    lateral, top, bottom = last["eval_lateral_mm"], last["eval_tip_to_hole_mm"], last["eval_tip_to_bottom_mm"]
    assert 0 <= lateral <= min(top, bottom) + 1e-3 and abs(top - bottom) <= 25.0 + 1e-3
    steps = sorted(int(s) for s in os.listdir(os.path.join(d, "checkpoints")) if s.isdigit())
    assert steps[-1] == 4
    assert any(f.endswith(".gif") for f in os.listdir(os.path.join(d, "videos")))


def test_resume_continues_exactly(runs):
    assert len(runs["stopped"]) == 3                       # chunk 0 eval line + 2 chunks
    assert _stable(_lines(runs["part"])) == _stable(_lines(runs["full"]))
    cfg, _ = run.resolve(TINY + [f"--logdir={runs['root']}/unused"])
    b = run.build(cfg)
    if b.compiled:   # precompiled once (init, evaluate, run_chunk in parallel), reused by every run here
        assert set(b.compiled) == {"init", "evaluate", "run_chunk"} and b.run_chunk._cache_size() == 0
    else:            # S2P_JAX_SERIAL_COMPILE=1: the lazily jitted chunk compiled once
        assert b.run_chunk._cache_size() == 1


def test_a_run_with_an_older_flat_config_json_resumes_exactly(runs, tmp_path):
    """config.json is the nested tree now; a run saved with the flat "run" of older code (and
    without the fields added since: lr, clearance_mm) resumes to the same metrics."""
    d = tmp_path / "flat"
    shutil.copytree(f"{runs['root']}/stopped_copy", d)
    data = json.loads((d / "config.json").read_text())
    assert not config.is_flat(data["run"]) and data["run"]["train"]["frames"] == 160
    flat = {k: v for k, v in config.flat_view(data["run"]).items() if k not in ("lr", "clearance_mm")}
    (d / "config.json").write_text(json.dumps({**data, "run": flat}))
    assert training.load_config(str(d)) == training.load_config(f"{runs['root']}/stopped_copy").replace(logdir=str(d))
    run.main(["--resume", f"--logdir={d}", "--no_progress"])
    assert _stable(_lines(d)) == _stable(_lines(runs["full"]))


def test_resume_errors_leave_the_run_alone(runs):
    root = runs["root"]
    bad = f"{root}/corrupt"
    shutil.copytree(f"{root}/stopped_copy", bad)
    ck = os.path.join(bad, "checkpoints")
    for step in os.listdir(ck):
        for dirpath, _, files in os.walk(os.path.join(ck, step, "state")):
            for f in files:
                with open(os.path.join(dirpath, f), "wb") as fh:
                    fh.write(b"garbage")
    before = open(os.path.join(bad, "metrics.jsonl")).read()
    with pytest.raises(validate.UsageError, match="unreadable"):
        run.main(["--resume", f"--logdir={bad}", "--no_progress"])
    assert open(os.path.join(bad, "metrics.jsonl")).read() == before
    shutil.rmtree(ck)
    with pytest.raises(validate.UsageError, match="checkpoint"):
        run.main(["--resume", f"--logdir={bad}", "--no_progress"])
    with pytest.raises(validate.UsageError, match="missing config.json"):
        run.main(["--resume", f"--logdir={root}/nothing_here"])
    with pytest.raises(validate.UsageError, match="exists and is not empty"):
        run.main(TINY + [f"--logdir={runs['full']}"])
    with pytest.raises(validate.UsageError, match="differs"):
        run.main(["--resume", f"--logdir={runs['part']}", "--num_envs=4"])


@pytest.mark.parametrize("flag, message", [
    ("--task=hexagon", "unknown task 'hexagon'; allowed: square"),
    ("--method=ppo", "unknown method 'ppo'; allowed: s2p_drqv2, drqv2, s2p_sac, maple, svea"),
    ("--preset=huge", "unknown preset 'huge'; allowed: default, smoke"),
    ("--num_envs=0", "--train.num_envs=0 must be an integer"),
    ("--max_episode_steps=21", "not a multiple of the 2 env steps"),
    ("--image_size=4", "--env.image_size=4 must be an integer in [8, 512]"),
    ("--seed_updates=pmap", "--train.seed_updates='pmap'; allowed: vmap, map, auto"),
    ("--complete_dist_mm=0", "--reward.complete_dist_mm=0.0 must be a number in [0.1, 10.0]"),
])
def test_bad_flags_one_line(flag, message, tmp_path):
    with pytest.raises(validate.UsageError) as e:
        run.resolve(TINY + [flag, f"--logdir={tmp_path}/x"])
    assert message in str(e.value) and "\n" not in str(e.value)


def test_complete_dist_flag_reaches_the_env_reward(tmp_path):
    """--complete_dist_mm is eps_f in mm (the paper: 1.0); the env's success test uses it."""
    cfg, _ = run.resolve(TINY + ["--complete_dist_mm=2", f"--logdir={tmp_path}/eps"])
    reward = run.build(cfg).env.env.config.reward
    assert cfg.complete_dist_mm == 2.0 and reward.complete_dist == pytest.approx(0.002)
    cfg, _ = run.resolve(TINY + [f"--logdir={tmp_path}/paper"])
    assert run.build(cfg).env.env.config.reward.complete_dist == pytest.approx(0.001)


def test_every_method_is_implemented(tmp_path):
    """SPEC.md s6's methods have all landed: none errors "not implemented yet"; each names an
    agent module with the AgentModule functions, and every agent module has a method."""
    import importlib
    import pkgutil
    import s2p_jax.agents
    from s2p_jax.agents.base import AgentModule
    assert not run.PLANNED_METHODS
    for m in run.METHODS:
        cfg, _ = run.resolve(TINY + [f"--method={m}", f"--logdir={tmp_path}/{m}"])
        assert cfg.method == m
        assert isinstance(training.agent_module(cfg), AgentModule), m
    agents = {info.name for info in pkgutil.iter_modules(s2p_jax.agents.__path__)
              if hasattr(importlib.import_module(f"s2p_jax.agents.{info.name}"), "make_spec")}
    assert agents == {m.agent.__name__.rsplit(".", 1)[1] for m in run.METHODS.values()}


def test_bad_flag_cli_has_no_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "experiments.run", "--task=hexagon", f"--logdir={tmp_path}/x"],
                       capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    assert p.returncode != 0
    err = [x for x in p.stderr.splitlines() if "warp" not in x]
    assert err == ["error: unknown task 'hexagon'; allowed: " + ", ".join(run.presets.TASKS)], p.stderr


def test_seed_sweep_notebook_executes(tmp_path):
    """The notebook end to end at its own seed count, with the smoke preset shrunk to this file's
    TINY sizes; it trains through experiments.training and draws the success curve over seeds."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    nb = nbformat.read(os.path.join(root, "experiments/notebooks/seed_sweep.ipynb"), as_version=4)
    env = {"SEED_SWEEP_OVERRIDES": json.dumps(TINY_OVERRIDES), "SEED_SWEEP_LOGDIR": str(tmp_path)}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        nbclient.NotebookClient(nb, timeout=1200, kernel_name="python3",
                                resources={"metadata": {"path": root}}).execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k)
            else:
                os.environ[k] = v
    assert os.path.isfile(tmp_path / "curves.png")
    lines = _lines(tmp_path / "square" / "s2p_drqv2")
    seeds = sorted({x["seed"] for x in lines})
    assert len(seeds) == NOTEBOOK_SEEDS and len(seeds) > 1        # the notebook's own default, several seeds
    assert all(x["eval_success"] is not None for x in lines if x["frames"] == 160)
    shown = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
             if "image/png" in o.get("data", {})]
    assert shown, "the notebook displays no plot"


@pytest.mark.slow
def test_sigterm_checkpoints_then_resume_matches(runs, tmp_path):
    """A real signal: SIGTERM after the first chunk line, exit 143 with a checkpoint, resume = uninterrupted."""
    import signal
    import time
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    d = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-m", "experiments.run"] + TINY + [f"--logdir={d}"],
                         cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = d / "metrics.jsonl"
    deadline = time.time() + 900
    while time.time() < deadline and p.poll() is None:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
            break
        time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=900)
    if p.returncode == 0:
        pytest.skip("the run finished before the signal arrived")
    assert p.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "resume with --resume" in err
    run.main(["--resume", f"--logdir={d}", "--no_progress"])
    assert _stable(_lines(d)) == _stable(_lines(runs["full"]))


def test_a_stop_signal_during_the_last_chunk_completes_the_run(runs, tmp_path, monkeypatch, capsys):
    """A SIGTERM that lands in the last chunk leaves nothing to resume: exit 0, the full metrics
    (a device call's deadline used to mark such a finished run as cut, rc 143)."""
    import signal
    d = tmp_path / "last"
    run.main(TINY + [f"--logdir={d}", "--stop_after_chunks=3"])          # 3 of 4 chunks
    capsys.readouterr()
    fn = training.Built.fn

    def signalled(self, name):               # a real SIGTERM while the chunk runs
        f = fn(self, name)
        if name != "run_chunk":
            return f
        return lambda state: (os.kill(os.getpid(), signal.SIGTERM), f(state))[1]
    monkeypatch.setattr(training.Built, "fn", signalled)
    assert run.main(["--resume", f"--logdir={d}", "--no_progress"]) == str(d)
    assert "the run is complete (4 chunks)" in capsys.readouterr().err
    assert _stable(_lines(d)) == _stable(_lines(runs["full"]))


def test_resume_of_a_run_saved_before_augment_at_gather_keeps_unpadded_frames(tmp_path):
    """A config.json without the field (older runs) resumes with the replay layout it was saved with."""
    cfg, _ = run.resolve(TINY + [f"--logdir={tmp_path}/new"])
    assert cfg.augment_at_gather                      # the default now: frames stored padded
    saved = {k: v for k, v in config.flat_view(config.to_json(cfg)).items() if k != "augment_at_gather"}
    old = tmp_path / "old"
    old.mkdir()
    (old / "config.json").write_text(json.dumps({"run": saved}))
    resumed, _ = run.resolve(["--resume", f"--logdir={old}", "--no_progress"])
    assert resumed.augment_at_gather is False and resumed.task == cfg.task


def test_seed_updates_auto_picks_map_for_cudnn_convs_on_one_device(tmp_path):
    """The presets' seed_updates="auto": lax.map for xla convs on one device (vmap's grouped
    convs measured ~14x slower per seed on an H100), vmap for im2col; an explicit choice stays."""
    assert run.resolve_seed_updates({"seed_updates": "auto", "conv_impl": "xla"})["seed_updates"] == "map"
    assert run.resolve_seed_updates({"seed_updates": "auto", "conv_impl": "im2col"})["seed_updates"] == "vmap"
    assert run.resolve_seed_updates({"seed_updates": "auto", "conv_impl": "im2col_first"})["seed_updates"] == "map"
    assert run.resolve_seed_updates({"seed_updates": "vmap", "conv_impl": "xla"})["seed_updates"] == "vmap"
    cfg, _ = run.resolve(["--preset=default", "--num_seeds=3", f"--logdir={tmp_path}/a"])
    assert cfg.seed_updates == "map"
    cfg, _ = run.resolve(TINY + ["--num_seeds=3", f"--logdir={tmp_path}/b"])
    assert cfg.seed_updates == "vmap"


def test_nonfinite_losses_stop_the_run_resumably(runs, tmp_path, monkeypatch):
    """Losses that stay NaN for --max_nonfinite_chunks chunks stop the run with one line,
    after a checkpoint; metrics.jsonl counts them (nonfinite_updates) and the blow-ups
    (train_blowups), so a NaN loss's null is not "no update yet"."""
    import numpy as np
    lines = _lines(runs["full"])
    assert all(x["nonfinite_updates"] == 0 and x["train_blowups"] >= 0 for x in lines[1:])
    real_fn = run.Built.fn

    def nan_chunks(self, name):              # the compiled chunk, with its losses made NaN
        fn = real_fn(self, name)
        if name != "run_chunk":
            return fn

        def chunk(state):
            state, m = fn(state)
            m = {k: np.asarray(v) for k, v in m.items()}
            m["critic_loss"] = m["critic_loss"] * np.nan
            m["nonfinite_updates"] = m["updates"].copy()
            return state, m
        return chunk
    monkeypatch.setattr(run.Built, "fn", nan_chunks)
    d = tmp_path / "nan"
    with pytest.raises(SystemExit) as e:
        run.main(TINY + [f"--logdir={d}", "--max_nonfinite_chunks=2"])
    msg = str(e.value.code)
    assert msg.startswith("error: the losses of seed 0 were NaN/inf in every update of 2 consecutive chunks")
    first = min(x["chunk"] for x in lines if x["chunk"] > 0 and x["updates"] > 0)   # after the warm-up
    stop_at = first + 1
    assert stop_at < 4 and f"stopped after chunk {stop_at}" in msg and "\n" not in msg, msg
    got = _lines(d)
    assert [x["chunk"] for x in got] == list(range(stop_at + 1))
    for x in got[1:]:
        assert x["critic_loss"] is None and x["nonfinite_updates"] == x["updates"], x
    assert got[stop_at]["updates"] > 0
    steps = sorted(int(s) for s in os.listdir(d / "checkpoints") if s.isdigit())
    assert steps[-1] == stop_at                                              # resumable where it stopped
    monkeypatch.setattr(run.Built, "fn", real_fn)
    run.main(["--resume", f"--logdir={d}", "--no_progress"])                  # finite again: completes
    assert [x["chunk"] for x in _lines(d)] == [0, 1, 2, 3, 4]


def test_two_seeds_train_on_the_real_env_through_evals_and_checkpoints(tmp_path):
    """--num_seeds=2 on the MJX env: per-seed lines, evaluations with videos, checkpoints (this hung
    at the first evaluation before training.precompile serialised the compiles on small hosts)."""
    d = run.main(TINY + ["--num_seeds=2", f"--logdir={tmp_path}/two"])
    lines = _lines(d)
    assert [(x["frames"], x["seed"]) for x in lines] == [(f, s) for f in (0, 40, 80, 120, 160) for s in (0, 1)]
    evals = [x for x in lines if x["eval_success"] is not None]
    assert {x["frames"] for x in evals} == {0, 80, 160} and {x["seed"] for x in evals} == {0, 1}
    assert all(isinstance(x["critic_loss"], float) for x in lines if x["frames"] == 160)
    assert [s for s in sorted(os.listdir(os.path.join(d, "checkpoints"))) if s.isdigit()] == ["2", "4"]
    videos = sorted(os.listdir(os.path.join(d, "videos")))
    assert "eval_00000000_seed0.gif" in videos and "3rd_person_00000000_seed0.gif" in videos


def test_third_person_clip_is_the_same_episode_as_the_wrist_gif(runs):
    """Each eval video point writes the wrist GIF and a scene-camera GIF of the same episode:
    one scene frame per decision (plus the start) against one wrist frame per primitive."""
    from PIL import Image
    vid = os.path.join(runs["full"], "videos")
    for name in sorted(f for f in os.listdir(vid) if f.startswith("eval_")):
        wrist, scene = Image.open(os.path.join(vid, name)), Image.open(os.path.join(vid, "3rd_person" + name[4:]))
        decisions = json.load(open(os.path.join(runs["full"], "config.json")))["derived"]["decisions_per_episode"]
        # (pillow merges identical consecutive frames into one longer frame)
        assert 2 <= scene.n_frames <= 1 + decisions and 2 <= wrist.n_frames <= 1 + 2 * decisions  # S2P: 2 per decision
        assert scene.size == (128, 128)
        frames = []
        for i in range(scene.n_frames):
            scene.seek(i)
            frames.append(np.asarray(scene.convert("RGB")))
        assert np.ptp(np.stack(frames).astype(int), axis=0).max() > 0      # the arm moves in view


def _run_cli(args, **kw):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return subprocess.Popen([sys.executable, "-m", "experiments.run", *args], cwd=root,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_a_kill_before_checkpoint_0_leaves_a_resumable_run(runs, tmp_path):
    """SIGKILL once config.json exists (before checkpoint 0: compile, init, first eval), then
    --resume starts it from chunk 0 and finishes it like an uninterrupted run."""
    import signal
    import time
    d = tmp_path / "killed_early"
    p = _run_cli(TINY + [f"--logdir={d}"])
    deadline = time.time() + 300
    while time.time() < deadline and p.poll() is None and not (d / "config.json").exists():
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.communicate(timeout=60)
    ck = d / "checkpoints"
    assert (d / "config.json").exists() and not (ck.exists() and [s for s in os.listdir(ck) if s.isdigit()])
    with pytest.raises(validate.UsageError, match="exists and is not empty; pass --resume"):
        run.resolve(TINY + [f"--logdir={d}"])
    run.main(["--resume", f"--logdir={d}", "--no_progress"])
    assert _stable(_lines(d)) == _stable(_lines(runs["full"]))


def test_ctrl_c_during_the_compile_stops_with_a_resumable_run(runs, tmp_path):
    """SIGINT while compiling: the handler is installed before the compile, the run stops at the
    next boundary with rc 130 and a hint, and --resume completes it."""
    import signal
    import time
    d = tmp_path / "interrupted"
    p = _run_cli(TINY + [f"--logdir={d}"])
    deadline = time.time() + 300
    while time.time() < deadline and p.poll() is None and not (d / "config.json").exists():
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 128 + signal.SIGINT, err[-2000:]
    assert "resume with --resume" in err and "Traceback" not in err
    run.main(["--resume", f"--logdir={d}", "--no_progress"])
    assert _stable(_lines(d)) == _stable(_lines(runs["full"]))


def test_resume_falls_back_to_the_newest_checkpoint_that_restores(runs, tmp_path, capsys):
    """The stopped run keeps checkpoints 0 and 2; with 2 corrupt, resume warns, continues from 0
    (truncating metrics.jsonl to its lines) and ends identical to the uninterrupted run."""
    d = tmp_path / "corrupt_latest"
    shutil.copytree(f"{runs['root']}/stopped_copy", d)
    assert sorted(s for s in os.listdir(d / "checkpoints") if s.isdigit()) == ["0", "2"]
    for dirpath, _, files in os.walk(d / "checkpoints" / "2" / "state"):
        for f in files:
            with open(os.path.join(dirpath, f), "wb") as fh:
                fh.write(b"garbage")
    capsys.readouterr()
    run.main(["--resume", f"--logdir={d}", "--no_progress"])
    err = capsys.readouterr().err
    assert "checkpoint 2" in err and "resuming from checkpoint 0" in err
    assert _stable(_lines(d)) == _stable(_lines(runs["full"]))
    assert os.listdir(d / "unreadable_checkpoints")                   # kept aside, not deleted


def test_resume_after_a_kill_during_a_background_save(runs, tmp_path):
    """A kill while orbax writes checkpoint 2 in the background leaves only its temporary directory
    (`2.orbax-checkpoint-tmp`, half written): resume ignores it, continues from 0, writes 2 again
    where that directory stands, and ends identical to the uninterrupted run."""
    d = tmp_path / "killed_mid_save"
    shutil.copytree(f"{runs['root']}/stopped_copy", d)
    ck = d / "checkpoints"
    os.rename(ck / "2", ck / "2.orbax-checkpoint-tmp")
    for dirpath, _, files in os.walk(ck / "2.orbax-checkpoint-tmp"):
        for f in files[: len(files) // 2]:
            os.remove(os.path.join(dirpath, f))
    run.main(["--resume", f"--logdir={d}", "--no_progress"])
    assert _stable(_lines(d)) == _stable(_lines(runs["full"]))
    assert rundir.checkpoint_steps(str(ck)) == rundir.checkpoint_steps(os.path.join(runs["full"], "checkpoints"))
    assert not (ck / "2.orbax-checkpoint-tmp").exists()               # the new save 2 went through it


def test_a_second_resume_of_a_run_in_use_is_refused(runs, tmp_path):
    """While a run holds the directory's lock, another --resume exits at once with one line."""
    import time
    d = tmp_path / "busy"
    shutil.copytree(f"{runs['root']}/stopped_copy", d)
    with training.RunDirLock(str(d)):
        before = {os.path.join(dp, f): os.path.getmtime(os.path.join(dp, f)) for dp, _, fs in os.walk(d) for f in fs}
        t0 = time.time()
        p = _run_cli(["--resume", f"--logdir={d}", "--no_progress"])
        _, err = p.communicate(timeout=120)
        took = time.time() - t0
    err = [x for x in err.splitlines() if "warp" not in x]
    assert p.returncode != 0 and len(err) == 1 and "is in use by another run" in err[0], err
    assert took < 60
    after = {os.path.join(dp, f): os.path.getmtime(os.path.join(dp, f)) for dp, _, fs in os.walk(d) for f in fs}
    assert after == before


def test_resume_of_a_finished_run_says_so_without_compiling(runs, monkeypatch, capsys):
    def no_build(cfg):
        raise AssertionError("a finished run was built")
    monkeypatch.setattr(training, "build", no_build)
    before = _lines(runs["full"])
    assert run.main(["--resume", f"--logdir={runs['full']}", "--no_progress"]) == runs["full"]
    assert "is complete (4 of 4 chunks); nothing to do" in capsys.readouterr().err
    assert _lines(runs["full"]) == before
