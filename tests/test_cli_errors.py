"""Bad input to the CLIs (run, oracle, plot, serve), each as a subprocess: exit code != 0,
one line `error: ...` on stderr naming the bad value, within 10 s (so before any compile),
and an existing run directory left byte-identical.

Each case is `python -m experiments.<cli> ...` run by tests/cli_driver.py: one
interpreter imports jax, orbax, flax and MuJoCo once (2-4 s of imports per
process here, most of a case's time), then forks a child per case, two at a
time. A few cases per CLI also run cold, as plain `python -m` processes, for the
10 s bound with every import paid.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time

import pytest
from dir_snapshot import snapshot

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LIMIT_S = 10.0
RUN_CFG = {"preset": "smoke", "task": "square", "method": "s2p_drqv2", "seed": 0, "num_seeds": 1,
           "num_envs": 2, "frames": 160, "utd": 2, "batch_size": 16, "log_every": 40,
           "warmup_frames": 40, "num_expl_steps": 20, "eval_every": 80, "checkpoint_every": 80,
           "max_episode_steps": 20, "image_size": 16, "eval_episodes": 2, "channels": [32, 32],
           "hidden_dims": [64, 64], "feature_dim": 32, "conv_impl": "im2col", "seed_updates": "vmap"}
METRICS = [{"frames": 0, "env_frames": 0, "seed": 0, "chunk": 0, "eval_success": 0.0, "eval_return": 1.5},
           {"frames": 80, "env_frames": 80, "seed": 0, "chunk": 2, "eval_success": 0.5, "eval_return": 3.0}]


def make_run(d, metrics_text=None, config_text=None):
    os.makedirs(os.path.join(d, "checkpoints", "2"), exist_ok=True)
    with open(os.path.join(d, "config.json"), "w") as fh:
        fh.write(config_text if config_text is not None else
                 json.dumps({"run": {**RUN_CFG, "logdir": str(d)}, "derived": {}}, indent=1))
    with open(os.path.join(d, "metrics.jsonl"), "w") as fh:
        fh.write(metrics_text if metrics_text is not None else "".join(json.dumps(m) + "\n" for m in METRICS))
    with open(os.path.join(d, "checkpoints", "2", "meta"), "w") as fh:
        fh.write('{"chunk": 2}')
    return str(d)


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    d = {"root": str(root), "run": make_run(root / "run"),
         "empty_metrics": make_run(root / "empty_metrics", metrics_text=""),
         "garbage": make_run(root / "garbage", metrics_text=json.dumps(METRICS[0]) + "\n#$%garbage\n"
                             + json.dumps(METRICS[1]) + "\n"),
         "garbage_last": make_run(root / "garbage_last", metrics_text=json.dumps(METRICS[0]) + "\n{\"fra\n"),
         "truncated": make_run(root / "truncated", metrics_text="".join(json.dumps(m) + "\n" for m in METRICS)
                               + json.dumps(METRICS[1])[:25]),
         "bad_config": make_run(root / "bad_config", config_text="{not json"),
         "empty_dir": str(root / "empty_dir"), "file": str(root / "a_file"), "out_dir": str(root / "out_dir")}
    os.makedirs(d["empty_dir"])
    os.makedirs(d["out_dir"])
    with open(d["file"], "w") as fh:
        fh.write("not a directory\n")
    return d


def cli(module, *args):
    return [sys.executable, "-m", f"experiments.{module}", *args]


# (id, argv given the dirs fixture and a free port in use, expected piece of the error line)
CASES = [
    # ---- experiments.run
    ("run_seed_expr", lambda d: cli("run", "--seed=2**64", f"--logdir={d['root']}/new"),
     "argument --seed: invalid int value: '2**64'"),
    ("run_seed_big", lambda d: cli("run", "--seed=18446744073709551616", f"--logdir={d['root']}/new"),
     "--seed=18446744073709551616 must be an integer in [0, 4294967295]"),
    ("run_seed_negative", lambda d: cli("run", "--seed=-1", f"--logdir={d['root']}/new"),
     "--seed=-1 must be an integer in [0, 4294967295]"),
    ("run_num_seeds_overflow", lambda d: cli("run", "--seed=4294967295", "--num_seeds=2",
                                             f"--logdir={d['root']}/new"),
     "--seed=4294967295 must be an integer in [0, 4294967294]"),
    ("run_num_envs_zero", lambda d: cli("run", "--num_envs=0", f"--logdir={d['root']}/new"),
     "--train.num_envs=0 must be an integer in [1, 65536]"),
    ("run_num_envs_float", lambda d: cli("run", "--num_envs=1e3", f"--logdir={d['root']}/new"),
     "argument --num_envs: invalid int value: '1e3'"),
    ("run_frames_int32", lambda d: cli("run", "--frames=99999999999", f"--logdir={d['root']}/new"),
     "--train.frames=99999999999 must be a positive integer (at most 2147483647)"),
    ("run_orientation_inf", lambda d: cli("run", "--reach_orientation_scale=inf", f"--logdir={d['root']}/new"),
     "--reward.reach_orientation_scale=inf must be a finite number >= 0"),
    ("run_orientation_nan", lambda d: cli("run", "--reach_orientation_scale=nan", f"--logdir={d['root']}/new"),
     "--reward.reach_orientation_scale=nan must be a finite number >= 0"),
    ("run_complete_dist_inf", lambda d: cli("run", "--complete_dist_mm=-inf", f"--logdir={d['root']}/new"),
     "--reward.complete_dist_mm=-inf must be a number in [0.1, 10.0]"),
    ("run_task", lambda d: cli("run", "--task=hexagon", f"--logdir={d['root']}/new"),
     "unknown task 'hexagon'; allowed: "),
    ("run_method", lambda d: cli("run", "--method=ppo", f"--logdir={d['root']}/new"),
     "unknown method 'ppo'; allowed: s2p_drqv2, drqv2, s2p_sac, maple, svea"),
    ("run_preset", lambda d: cli("run", "--preset=huge", f"--logdir={d['root']}/new"),
     "unknown preset 'huge'; allowed: default, smoke"),
    ("run_conv_impl", lambda d: cli("run", "--conv_impl=cudnn", f"--logdir={d['root']}/new"),
     "--agent.conv_impl='cudnn'; allowed: "),
    ("run_bool", lambda d: cli("run", "--force_penalty=maybe", f"--logdir={d['root']}/new"),
     "--force_penalty='maybe' is not a boolean; allowed: true, false (or --force_penalty / --no_force_penalty)"),
    ("run_bool_negated_value", lambda d: cli("run", "--no_force_penalty=true", f"--logdir={d['root']}/new"),
     "--no_force_penalty takes no value"),
    ("run_unknown_flag", lambda d: cli("run", "--learning_rate=3", f"--logdir={d['root']}/new"),
     "unrecognized arguments: --learning_rate=3"),
    ("run_episode_steps", lambda d: cli("run", "--max_episode_steps=21", f"--logdir={d['root']}/new"),
     "--env.max_episode_steps=21 is not a multiple of the 2 env steps"),
    ("run_dr_curriculum", lambda d: cli("run", "--dr_start_frames=5", f"--logdir={d['root']}/new"),
     "--env.dr_start_frames=5 sets the randomisation curriculum; it needs --env.domain_randomization (now false)"),
    ("run_stop_after", lambda d: cli("run", "--stop_after_chunks=0", f"--logdir={d['root']}/new"),
     "--stop_after_chunks=0 must be a positive integer"),
    ("run_max_nonfinite", lambda d: cli("run", "--max_nonfinite_chunks=-1", f"--logdir={d['root']}/new"),
     "--max_nonfinite_chunks=-1 must be a non-negative integer"),
    ("run_replay_host_memory", lambda d: cli("run", "--preset=default", "--image_size=512",
                                             "--frames=2000000", f"--logdir={d['root']}/new"),
     "replay buffer needs "),
    ("run_logdir_file", lambda d: cli("run", f"--logdir={d['file']}"),
     "is a file, not a directory"),
    ("run_logdir_under_file", lambda d: cli("run", f"--logdir={d['file']}/sub"),
     "cannot be created: "),
    ("run_logdir_unwritable", lambda d: cli("run", "--logdir=/proc/s2p_no_such/run"),
     "--logdir=/proc/s2p_no_such/run is not writable (/proc)"),
    ("run_logdir_not_empty", lambda d: cli("run", "--preset=smoke", f"--logdir={d['run']}"),
     "exists and is not empty; pass --resume"),
    ("run_resume_differs", lambda d: cli("run", "--resume", f"--logdir={d['run']}", "--num_envs=4"),
     "--train.num_envs=4 differs from the run's 2"),
    ("run_resume_bad_value", lambda d: cli("run", "--resume", f"--logdir={d['run']}", "--seed=2**64"),
     "argument --seed: invalid int value"),
    ("run_resume_no_logdir", lambda d: cli("run", "--resume"), "--resume needs --logdir=RUN_DIR"),
    ("run_resume_file", lambda d: cli("run", "--resume", f"--logdir={d['file']}"),
     "is a file, not a run directory"),
    ("run_resume_empty", lambda d: cli("run", "--resume", f"--logdir={d['empty_dir']}"),
     "missing config.json"),
    ("run_resume_bad_config", lambda d: cli("run", "--resume", f"--logdir={d['bad_config']}"),
     "config.json is unreadable"),
    # ---- experiments.oracle
    ("oracle_scheme", lambda d: cli("oracle", "--scheme=nope"), "--scheme='nope'; allowed: s2p, s2p_force"),
    ("oracle_task", lambda d: cli("oracle", "--tasks", "square", "hexagon"), "unknown task 'hexagon'; allowed: "),
    ("oracle_old_task", lambda d: cli("oracle", "--task=hexagon"), "unknown task 'hexagon'; allowed: "),
    ("oracle_episodes", lambda d: cli("oracle", "--episodes=0"), "--episodes=0 must be a positive integer"),
    ("oracle_seed", lambda d: cli("oracle", "--seed=2**64"), "argument --seed: invalid int value: '2**64'"),
    ("oracle_seed_big", lambda d: cli("oracle", "--seed=18446744073709551616"),
     "--seed=18446744073709551616 must be an integer in [0, 4294967295]"),
    ("oracle_num_envs", lambda d: cli("oracle", "--num_envs=100000"), "--num_envs=100000 must be an integer"),
    # ---- experiments.plot
    ("plot_empty", lambda d: cli("plot", d["empty_metrics"], f"--out={d['out_dir']}/a.png"),
     "metrics.jsonl has no metrics lines"),
    ("plot_garbage", lambda d: cli("plot", d["garbage"], f"--out={d['out_dir']}/a.png"),
     "metrics.jsonl line 2 is not a metrics line"),
    ("plot_garbage_last_line", lambda d: cli("plot", d["garbage_last"], f"--out={d['out_dir']}/a.png"),
     "metrics.jsonl line 2 is not a metrics line"),
    ("plot_table_garbage", lambda d: cli("plot", d["garbage"], "--table"), "line 2 is not a metrics line"),
    ("plot_bad_config", lambda d: cli("plot", d["bad_config"], f"--out={d['out_dir']}/a.png"),
     "config.json is unreadable"),
    ("plot_not_a_run", lambda d: cli("plot", d["empty_dir"], f"--out={d['out_dir']}/a.png"),
     "is not a run directory (no metrics.jsonl)"),
    ("plot_out_unwritable", lambda d: cli("plot", d["run"], "--out=/proc/s2p_curves.png"),
     "--out=/proc/s2p_curves.png is not writable"),
    ("plot_out_missing_dir", lambda d: cli("plot", d["run"], f"--out={d['root']}/no_dir/a.png"),
     "does not exist"),
    ("plot_out_directory", lambda d: cli("plot", d["run"], f"--out={d['out_dir']}"), "is a directory"),
    ("plot_out_format", lambda d: cli("plot", d["run"], f"--out={d['out_dir']}/a.nope"),
     "unknown image format 'nope'; allowed: png"),
    ("plot_metric", lambda d: cli("plot", d["run"], "--metric=loss"),
     "--metric='loss': not a key these runs log; allowed: eval_return, eval_success"),
    ("plot_at_order", lambda d: cli("plot", d["run"], "--table", "--at=30000,15000"),
     "--at=30000,15000: use increasing non-negative frame counts, comma-separated"),
    ("plot_at_text", lambda d: cli("plot", d["run"], "--table", "--at=15K"),
     "--at=15K: use increasing non-negative frame counts"),
    ("plot_at_no_table", lambda d: cli("plot", d["run"], "--at=15000"), "--at=15000 needs --table"),
    # ---- experiments.serve
    ("serve_port_range", lambda d: cli("serve", "--untrained", "--port", "99999"),
     "--port=99999 must be an integer in [0, 65535]"),
    ("serve_port_in_use", lambda d: cli("serve", "--untrained", "--port", str(d["busy_port"])),
     "cannot listen (Address already in use); choose another --port"),
    ("serve_port_text", lambda d: cli("serve", "--untrained", "--port", "http"),
     "argument --port: invalid int value: 'http'"),
    ("serve_bool", lambda d: cli("serve", "--untrained=yes"), "--untrained='yes' is not a boolean; allowed: true, false"),
    ("serve_max_batch", lambda d: cli("serve", "--untrained", "--max_batch=0"),
     "--max_batch=0 must be an integer in [1, 4096]"),
    ("serve_bench_batch", lambda d: cli("serve", "--untrained", "--max_batch=8", "--bench_batch=9"),
     "--bench_batch=9 must be an integer in [1, 8]"),
    ("serve_timeout", lambda d: cli("serve", "--untrained", "--timeout=inf"),
     "--timeout=inf must be a number in [0.01, 3600.0]"),
    ("serve_method", lambda d: cli("serve", "--untrained", "--method=ppo"), "unknown method 'ppo'; allowed: "),
    ("serve_no_run", lambda d: cli("serve"), "RUN_DIR missing (or pass --untrained)"),
    ("serve_both", lambda d: cli("serve", d["run"], "--untrained"), "give RUN_DIR or --untrained, not both"),
    ("serve_missing_run", lambda d: cli("serve", f"{d['root']}/nothing_here", "--port=0"), "no run directory "),
    ("serve_no_checkpoint", lambda d: cli("serve", d["empty_dir"], "--port=0"), "missing config.json"),
]


def _run_driver(argvs):
    cases = [[a[2].split(".", 1)[1], a[3:]] for a in argvs]      # [sys.executable, -m, experiments.X, ...]
    with tempfile.NamedTemporaryFile("r", suffix=".json") as res:
        p = subprocess.run([sys.executable, os.path.join(ROOT, "tests", "cli_driver.py"), res.name],
                           input=json.dumps(cases), capture_output=True, text=True, cwd=ROOT, timeout=600,
                           env={**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"})
        assert p.returncode == 0, p.stderr[-3000:]
        got = json.load(res)
    return [(subprocess.CompletedProcess(a, r["rc"], r["stdout"], r["stderr"]), r["seconds"])
            for a, r in zip(argvs, got)]


def _run_case(argv):
    t0 = time.monotonic()
    p = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=60,
                       env={**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"})
    return p, time.monotonic() - t0


def _noise(line: str) -> bool:
    """Library chatter that is not ours (jax / warp start-up warnings)."""
    low = line.lower()
    return not line.strip() or "warn" in low or "warp" in low


@pytest.fixture(scope="module")
def results(dirs):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    d = {**dirs, "busy_port": busy.getsockname()[1]}
    before = {k: snapshot(d[k]) for k in ("run", "garbage", "truncated", "bad_config", "empty_dir")}
    try:
        out = dict(zip([c[0] for c in CASES], _run_driver([c[1](d) for c in CASES])))
    finally:
        busy.close()
    return d, before, out


def test_at_least_30_cases_over_the_four_clis():
    assert len(CASES) >= 30
    assert {c[0].split("_")[0] for c in CASES} == {"run", "oracle", "plot", "serve"}


@pytest.mark.parametrize("case, _argv, message", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_before_any_compile(results, case, _argv, message):
    d, before, out = results
    p, seconds = out[case]
    err = [x for x in p.stderr.splitlines() if not _noise(x)]
    assert p.returncode != 0, (case, p.stdout[-500:], p.stderr[-2000:])
    assert len(err) == 1 and err[0].startswith("error: "), p.stderr[-3000:]
    assert message in err[0], err[0]
    assert "Traceback" not in p.stderr and seconds < LIMIT_S, (seconds, err[0])
    assert not p.stdout.strip(), p.stdout[-500:]


COLD = ("run_seed_expr", "run_orientation_inf", "run_logdir_file", "run_resume_differs", "oracle_scheme",
        "plot_garbage", "serve_port_range", "serve_port_in_use")


def test_cold_start_cases_are_within_the_bound(results):
    """The same cases as fresh interpreters: every import paid, still one line within 10 s."""
    d, before, out = results
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        d = {**d, "busy_port": busy.getsockname()[1]}
        for case, argv, message in CASES:
            if case in COLD:
                p, seconds = _run_case(argv(d))
                err = [x for x in p.stderr.splitlines() if not _noise(x)]
                assert p.returncode != 0 and "Traceback" not in p.stderr, p.stderr[-2000:]
                assert len(err) == 1 and message in err[0] and seconds < LIMIT_S, (case, seconds, p.stderr[-2000:])
    finally:
        busy.close()
    for k, snap in before.items():
        assert snapshot(d[k]) == snap, k


def test_no_run_directory_changed(results):
    d, before, _ = results
    for k, snap in before.items():
        assert snapshot(d[k]) == snap, k
    assert not os.path.exists(os.path.join(d["root"], "new"))           # no fresh logdir was created
    assert not os.path.exists(os.path.join(d["root"], "nothing_here"))
    assert os.listdir(d["out_dir"]) == []                               # no image written


def test_argparse_errors_are_short(results):
    _, _, out = results
    p, _ = out["run_unknown_flag"]
    assert "usage: python -m experiments.run --help" in p.stderr and len(p.stderr.splitlines()) <= 3


def test_plot_skips_a_truncated_last_line_with_a_warning(dirs):
    out = os.path.join(dirs["out_dir"], "..", "truncated.png")
    p, seconds = _run_case(cli("plot", dirs["truncated"], f"--out={out}"))
    assert p.returncode == 0, p.stderr[-2000:]
    warn = [x for x in p.stderr.splitlines() if x.startswith("warning: ")]
    assert len(warn) == 1 and "skipped the truncated last line 3" in warn[0], p.stderr
    assert os.path.getsize(out) > 0
    p, _ = _run_case(cli("plot", dirs["truncated"], "--table"))
    assert p.returncode == 0 and "| 0.1K | 0.50 | 0.50 +- 0.00 |" in p.stdout, p.stdout
    assert "skipped the truncated last line 3" in p.stderr
