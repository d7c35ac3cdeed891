"""The config tree (experiments.config): flags generated from its fields, presets as overrides,
config.json as the nested tree, the flat config.json of older runs, the keyword API's names.
No training: everything here is parsing and dataclasses (plus one validate_config)."""
from __future__ import annotations

import dataclasses
import json
import os
import shutil

import pytest

from experiments import config, presets, run, training, validate

FIXTURE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures", "flat_config_2026-12-13.json")


def _dests(parser) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for a in parser._actions:
        out.setdefault(a.dest, []).extend(a.option_strings)
    return out


def test_every_field_of_the_tree_is_a_flag_with_its_bare_alias_and_shown_default(capsys, monkeypatch):
    """Read from the dataclasses themselves: a field added to a group is a flag with no other edit."""
    dests = _dests(run.build_parser())
    names = [f.name for f in dataclasses.fields(config.RunConfig) if f.name not in config.GROUPS]
    names += [f"{g}.{f.name}" for g, cls in config.GROUPS.items() for f in dataclasses.fields(cls)]
    assert set(names) == set(config.LEAVES)
    for name in names:
        bare = name.rpartition(".")[2]
        assert f"--{name}" in dests[name] and f"--{bare}" in dests[name], (name, dests.get(name))
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit):
        run.main(["--help"])
    text = capsys.readouterr().out
    shown = text.split("\noptions:\n", 1)[1]
    assert "--agent.lr LR" in shown and "--env.clearance_mm" in shown and "--frames " not in shown  # aliases hidden
    assert "--reward.force_penalty, --reward.no_force_penalty" in shown
    assert "one of xla, im2col, im2col_first" in shown                          # choices from the registry


def test_a_new_field_becomes_a_typed_flag(monkeypatch):
    """add_flags reads config.LEAVES: a test-only field (added the way a group field is) is a flag."""
    extra = dataclasses.field(default=0.5, metadata=dict(help="a test-only knob", choices=None, check=None,
                                                         static=True, shown=None))
    monkeypatch.setitem(config.LEAVES, "agent.test_knob", extra)
    monkeypatch.setitem(config.LEAF_TYPES, "agent.test_knob", float)
    p = validate.Parser(prog="t")
    config.add_flags(p)
    assert getattr(p.parse_args(["--agent.test_knob=0.25"]), "agent.test_knob") == 0.25
    assert getattr(p.parse_args(["--test_knob", "2"]), "agent.test_knob") == 2.0
    assert "a test-only knob" in p.format_help()


@pytest.mark.parametrize("argv, name, value", [
    (["--frames=60000"], "train.frames", 60000), (["--train.frames", "7"], "train.frames", 7),
    (["--eval_every=5000"], "train.eval_every", 5000), (["--eval_episodes=20"], "train.eval_episodes", 20),
    (["--reach_orientation_scale=2"], "reward.reach_orientation_scale", 2.0),
    (["--seed_updates=map"], "train.seed_updates", "map"), (["--conv_impl=xla"], "agent.conv_impl", "xla"),
    (["--agent.lr=3e-4"], "agent.lr", 3e-4), (["--lr=3e-4"], "agent.lr", 3e-4),
    (["--channels", "8", "16"], "agent.channels", (8, 16)),
    (["--terminal_on_success=true"], "train.terminal_on_success", True),
    (["--no_augment_at_gather"], "agent.augment_at_gather", False),
    (["--env.domain_randomization=false"], "env.domain_randomization", False),
])
def test_old_flat_flags_are_aliases_of_the_dotted_ones(argv, name, value):
    assert config.parsed(run.build_parser().parse_args(argv)) == {name: value}


def test_keyword_api_takes_bare_dotted_and_nested_names():
    a = training.config("smoke", frames=800, lr=3e-4, eval_every=400)
    b = training.config("smoke", **{"train.frames": 800, "agent.lr": 3e-4, "train.eval_every": 400})
    c = training.config("smoke", train={"frames": 800, "eval_every": 400}, agent={"lr": 3e-4})
    assert a == b == c and a.train.frames == a.frames == 800 and a.agent.lr == 3e-4
    assert training.agent_config(a).lr == 3e-4                       # the one lr every optax.adam reads
    assert a.replace(frames=1600).train.frames == 1600 and a.train.frames == 800
    with pytest.raises(validate.UsageError) as e:
        training.config("smoke", learning_rate=1e-3)
    msg = str(e.value.code)
    assert msg.startswith("error: unknown config field 'learning_rate'; allowed: ") and "agent.lr" in msg
    assert "\n" not in msg
    with pytest.raises(validate.UsageError, match=r"--agent.conv_impl='cudnn'; allowed: xla, im2col, im2col_first"):
        training.config("smoke", conv_impl="cudnn")
    with pytest.raises(validate.UsageError, match=r"--agent.channels=\(8, 0\) must be one or more positive"):
        training.config("smoke", channels=(8, 0))


def test_utd_and_lr_live_in_one_place():
    from s2p_jax.agents.drqv2_core import DrQV2Config
    assert "utd" not in {f.name for f in dataclasses.fields(DrQV2Config)}
    cfg = training.config("smoke", utd=3)
    assert cfg.agent.utd == 3
    assert config.defaults()["agent.lr"] == DrQV2Config.lr == 1e-4   # SPEC.md: Adam lr 1e-4


@pytest.mark.parametrize("name", list(presets.PRESETS))
def test_presets_are_overrides_of_the_tree(name):
    over = config.preset_overrides(name)
    values = config.preset_values(name)
    assert values == {**config.defaults(), **over}
    for k, v in over.items():          # an override changes something: no default is restated
        assert v != config.defaults()[k], (name, k)
    assert presets.resolve(name) == {k.rpartition(".")[2]: v for k, v in values.items() if k != "preset"}


def test_config_json_is_the_tree_and_round_trips():
    cfg = training.config("smoke", task="square", lr=3e-4, channels=(8, 8))
    saved = json.loads(json.dumps(config.to_json(cfg)))
    assert set(config.GROUPS) <= set(saved) and saved["agent"]["lr"] == 3e-4
    assert saved["agent"]["channels"] == [8, 8] and saved["train"]["frames"] == cfg.train.frames
    assert not config.is_flat(saved)
    assert config.from_json(saved) == cfg


def test_static_key_leaves_out_seed_schedule_and_paths():
    a = training.config("smoke")
    b = a.replace(seed=7, eval_every=123, checkpoint_every=456, videos=0, logdir="/elsewhere", preset="default")
    assert a.static_key() == b.static_key()
    for change in ({"lr": 3e-4}, {"frames": 8000}, {"image_size": 16}, {"force_penalty": True}, {"utd": 1}):
        assert a.replace(**change).static_key() != a.static_key(), change


def test_a_nested_config_json_gets_the_old_value_of_a_leaf_added_since():
    """A run saved as the tree before a leaf existed ran as OLD_RUN_VALUES says, not as today's
    default: it resumes so (e.g. its checkpoint holds per-leaf Adam state; its camera was the first)."""
    cfg = training.config("smoke", task="square")
    saved = json.loads(json.dumps(config.to_json(cfg)))
    del saved["agent"]["flat_optimizer"], saved["env"]["camera_mount"]
    old = config.from_json(saved)
    assert cfg.env.camera_mount == "bracket_v2" and old.env.camera_mount == "bracket_v1"
    assert old.agent.flat_optimizer is False
    assert old.replace(camera_mount="bracket_v2") == cfg
    saved["env"]["camera_mount"] = "bracket_v2"     # a saved value always wins
    saved["agent"]["flat_optimizer"] = False
    assert config.from_json(saved) == cfg


def test_an_old_flat_config_json_loads_with_the_values_it_ran_under(tmp_path, monkeypatch):
    d = tmp_path / "old"
    d.mkdir()
    shutil.copy(FIXTURE, d / "config.json")
    cfg = training.load_config(str(d))
    assert cfg.logdir == str(d) and (cfg.task, cfg.method) == ("trapezoid", "drqv2")
    assert cfg.reward.reach_orientation_scale == 2.0 and cfg.train.eval_every == 5000
    # fields added after it was saved: the values it ran under
    assert cfg.agent.num_expl_steps == 2000 and cfg.agent.stddev_schedule_unit == "frames"   # num_expl_frames 4000
    assert cfg.env.camera_mount == "bracket_v1" and cfg.reward.complete_dist_mm == 1.0
    assert cfg.agent.lr == 1e-4 and cfg.env.clearance_mm == 1.25
    # --resume takes it (its config rules; a differing flag is refused, by its dotted name)
    monkeypatch.setattr(validate, "host_memory_available", lambda: None)   # the paper's GPU-sized replay
    resumed, _ = run.resolve(["--resume", f"--logdir={d}"])
    assert resumed == cfg
    with pytest.raises(validate.UsageError, match=r"--train.eval_every=100 differs from the run's 5000"):
        run.resolve(["--resume", f"--logdir={d}", "--eval_every=100"])
    # the serve and plot readers take it too
    assert config.flat_view(json.load(open(d / "config.json"))["run"])["method"] == "drqv2"


def test_bad_tree_values_in_config_json_are_one_line(tmp_path):
    d = tmp_path / "bad"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"run": {"task": "square", "env": {}, "agent": [1, 2]}}))
    with pytest.raises(validate.UsageError, match="config.json is unreadable"):
        training.load_config(str(d))


def test_build_memo_keeps_runs_with_and_without_videos_apart():
    """build() is memoised on the program's fields; videos add the third-person camera to
    `evaluate`, so a build without them must not be reused by a run that records them."""
    from experiments import training
    cfg = training.config("smoke", task="square", videos=0, logdir="/tmp/unused_memo_run")
    plain, filmed = training.build(cfg), training.build(cfg.replace(videos=3))
    assert plain is not filmed
    assert plain.env_fns.video_frame is None and filmed.env_fns.video_frame is not None
    assert training.build(cfg.replace(seed=5)) is plain   # the seed does not shape the program
