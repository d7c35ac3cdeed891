"""Every CLI's --help exits 0 and shows every option's default; the one boolean style.

In-process: each CLI's `main(["--help"])` (argparse exits before anything runs),
stdout captured; `experiments.run --help` also in a fresh process, where MuJoCo first
loads. The CLIs: experiments.{run, oracle, plot, serve}, experiments.bench (and each
benchmark, profile_trace), experiments.probes.{physics_sweep, insertion_probe,
render_check} and the tools/*.py with flags.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import re
import subprocess
import sys

import pytest

from experiments import validate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODULES = ["run", "oracle", "plot", "serve", "probes.physics_sweep", "probes.insertion_probe",
           "probes.render_check", "bench.profile_trace", "bench.env", "bench.render", "bench.learner",
           "bench.train", "bench.programs", "bench.checkpoint"]
TOOLS = ["camera_frames", "camera_rim", "gpu_runs", "yaw_probe"]
BENCHES = ["env", "render", "learner", "train", "programs", "checkpoint"]


def _tool(name):
    spec = importlib.util.spec_from_file_location(f"tools_{name}", os.path.join(ROOT, "tools", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _help(main, argv, capsys, monkeypatch) -> str:
    monkeypatch.setenv("COLUMNS", "100")
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv)
    out = capsys.readouterr()
    assert e.value.code in (0, None), (argv, e.value.code, out.err[-2000:])
    assert out.out.startswith("usage: "), out.out[:500]
    return out.out


def option_blocks(text: str) -> dict[str, str]:
    """The help of each option: first option string -> its whole entry (invocation + help)."""
    blocks, current = {}, None
    section = text.split("\noptions:\n", 1)[1]
    for line in section.split("\n\n")[0].splitlines():
        if re.match(r"^  -", line):
            current = line.split()[0].rstrip(",")
            blocks[current] = line
        elif current:
            blocks[current] += "\n" + line
    return blocks


def check_defaults(text: str) -> list[str]:
    """Options whose entry does not say its default ("[default: ...]"; required ones say so)."""
    return [opt for opt, block in option_blocks(text).items()
            if opt != "-h" and "[default:" not in " ".join(block.split()) and "(required)" not in block]


def _cases():
    for m in MODULES:
        yield pytest.param(lambda m=m: importlib.import_module(f"experiments.{m}").main, ["--help"], id=m)
    for b in BENCHES:
        yield pytest.param(lambda: importlib.import_module("experiments.bench").main, [b, "--help"],
                           id=f"bench_{b}_via_bench")
    for t in TOOLS:
        yield pytest.param(lambda t=t: _tool(t).main, ["--help"], id=f"tools_{t}")


@pytest.mark.parametrize("get_main, argv", list(_cases()))
def test_help_exits_0_and_shows_every_default(get_main, argv, capsys, monkeypatch):
    text = _help(get_main(), argv, capsys, monkeypatch)
    options = option_blocks(text)
    assert len(options) >= 2, text
    assert check_defaults(text) == [], text


def test_a_fresh_process_prints_the_help_alone():
    """stdout is the CLI's own: loading mujoco.mjx prints no Warp notice (`mjx_envs.mjx_import`)."""
    out = subprocess.run([sys.executable, "-m", "experiments.run", "--help"], cwd=ROOT,
                         capture_output=True, text=True, check=True)
    assert out.stdout.startswith("usage: "), out.stdout[:300]


def test_bench_help_lists_the_benchmarks(capsys, monkeypatch):
    from experiments import bench
    text = _help(bench.main, ["--help"], capsys, monkeypatch)
    for b in BENCHES:
        assert re.search(rf"^  {b} +\S", text, re.M), text
    with pytest.raises(SystemExit) as e:
        bench.main(["nope"])
    assert "invalid choice: 'nope'" in str(e.value.code) and "\n" not in str(e.value.code)


def test_the_default_check_can_fail():
    """The checker flags an option without a shown default (so the test above can fail)."""
    p = validate.Parser(prog="t")
    p.add_argument("--shown", type=int, default=3, help="a number")
    p.add_argument("--hidden_default", type=int, default=None, help="says nothing of its default")
    p.add_argument("--no_help", default="x")
    validate.bool_flag(p, "flag", help="a boolean")
    assert check_defaults(p.format_help()) == ["--hidden_default", "--no_help"]
    assert "--flag, --no_flag" in p.format_help() and "[default: false]" in p.format_help()


def test_multi_task_clis_take_tasks_and_single_task_ones_task(capsys, monkeypatch):
    """--tasks where several tasks are allowed, --task where exactly one (docs/training.md)."""
    from experiments import oracle, run, serve
    from experiments.bench import env as bench_env
    from experiments.probes import physics_sweep
    for main in (oracle.main, physics_sweep.main):
        text = _help(main, ["--help"], capsys, monkeypatch)
        assert "--tasks TASK [TASK ...]" in text and "--task " not in text, text
    for main in (run.main, serve.main, bench_env.main):
        text = _help(main, ["--help"], capsys, monkeypatch)
        assert "--task TASK" in text and "--tasks" not in text
    p = oracle.build_parser()
    assert p.parse_args(["--tasks", "square", "all"]).tasks == ["square", "all"]
    assert p.parse_args(["--task=square,x_shape"]).tasks == ["square", "x_shape"]      # older commands
    with pytest.raises(validate.UsageError, match="unknown task 'hexagon'"):
        p.parse_args(["--tasks", "square", "hexagon"])


def _bool_parser():
    p = validate.Parser(prog="t")
    validate.bool_flag(p, "flag", help="a boolean")
    validate.bool_flag(p, "tri", default=None, help="unset means the preset's [default: the preset's]")
    validate.bool_flag(p, "sweep", default=None, sweep=True, help="[default: the config's]")
    p.add_argument("paths", nargs="*")
    return p


@pytest.mark.parametrize("argv, flag, tri", [
    ([], False, None), (["--flag"], True, None), (["--no_flag"], False, None),
    (["--flag=true"], True, None), (["--flag=false"], False, None), (["--flag=True"], True, None),
    (["--flag", "--no_flag"], False, None), (["--tri"], False, True), (["--no_tri"], False, False),
    (["--tri=false", "--flag=true"], True, False),
])
def test_bool_flag_spellings(argv, flag, tri):
    a = _bool_parser().parse_args(argv)
    assert (a.flag, a.tri) == (flag, tri)


def test_bool_flag_takes_no_positional_and_sweeps():
    p = _bool_parser()
    assert p.parse_args(["--flag", "a", "b"]).paths == ["a", "b"]          # a switch: 'a' is not its value
    assert p.parse_args([]).sweep is None
    assert p.parse_args(["--sweep=false,true"]).sweep == [False, True]
    assert p.parse_args(["--no_sweep", "--sweep"]).sweep == [False, True]
    assert p.parse_args(["--sweep"]).sweep == [True]
    assert p.parse_args(["--", "--flag=maybe"]).paths == ["--flag=maybe"]


@pytest.mark.parametrize("argv, message", [
    (["--flag=maybe"], "--flag='maybe' is not a boolean; allowed: true, false (or --flag / --no_flag)"),
    (["--flag=on"], "--flag='on' is not a boolean; allowed: true, false"),
    (["--flag="], "--flag='' is not a boolean; allowed: true, false"),
    (["--no_flag=true"], "--no_flag takes no value"),
    (["--sweep=true,maybe"], "--sweep='true,maybe' is not a boolean; allowed: true, false, comma-separated"),
])
def test_bool_flag_rejects_other_values_in_one_line(argv, message):
    with pytest.raises(validate.UsageError) as e:
        _bool_parser().parse_args(argv)
    text = str(e.value.code)
    assert text.startswith("error: ") and message in text and "\n" not in text, text


def test_run_and_bench_take_the_same_boolean_spellings():
    """experiments.run keeps --x=true|false (README, results/*/run.json) beside --x / --no_x;
    bench train and bench learner take the same spellings (formerly on/off, default/on/off)."""
    from experiments import run
    from experiments.bench import learner as bench_learner, train as bench_train
    p = run.build_parser()
    for argv, want in ((["--force_penalty"], True), (["--force_penalty=true"], True),
                       (["--no_force_penalty"], False), (["--force_penalty=false"], False), ([], None),
                       (["--reward.force_penalty"], True), (["--reward.no_force_penalty"], False),
                       (["--reward.force_penalty=false"], False)):
        assert getattr(p.parse_args(argv), "reward.force_penalty") is want, argv
    assert p.parse_args(["--no_progress"]).progress is False and p.parse_args([]).progress is True
    t = bench_train.build_parser()
    assert t.parse_args([]).augment_at_gather is None
    assert t.parse_args(["--augment_at_gather=false"]).augment_at_gather is False
    lp = bench_learner.build_parser()
    assert lp.parse_args([]).augment_at_gather is None
    assert lp.parse_args(["--augment_at_gather=false,true"]).augment_at_gather == [False, True]
    assert lp.parse_args(["--no_flops"]).flops is False
    with pytest.raises(validate.UsageError, match="allowed: true, false"):
        t.parse_args(["--augment_at_gather=on"])


def test_cpu_sized_defaults(monkeypatch, capsys):
    """physics_sweep and the env / render benches: the GPU sizes on GPU, smaller ones on CPU."""
    import jax
    assert validate.by_backend(7, 4096, 64) == 7
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert validate.by_backend(None, 4096, 64, "num_envs") == 4096
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    capsys.readouterr()
    assert validate.by_backend(None, 4096, 64, "num_envs") == 64
    assert "--num_envs=64, the CPU-sized default (on GPU: 4096)" in capsys.readouterr().err
    assert validate.backend_default([64, 1024], [8]) == "[default: 64 1024 on GPU, 8 on CPU]"
