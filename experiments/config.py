"""A run's config: one tree, declared once; its presets, CLI flags and config.json come from it.

    RunConfig(preset, task, method, seed, num_seeds, logdir,
              env=EnvGroup(...),        # the MJX env and its primitive scheme
              reward=RewardGroup(...),  # the staged reward's options
              agent=AgentGroup(...),    # the learner: optimiser, UTD, networks, exploration
              train=TrainGroup(...))    # the loop: budget, envs, warm-up, eval, checkpoints

Each field is declared here once, with its default, its --help text, its allowed
values (`choices`, from a registry where there is one) and its check. Where a
library config has the same knob (mjx_envs EnvConfig / RewardConfig, s2p_jax
DrQV2Config / TrainConfig) the default is read from it, and experiments.training
hands the group's fields to that config by name. From the tree come:

- the flags of experiments.run (`add_flags`): `--GROUP.FIELD` (`--agent.lr`,
  `--env.image_size`), typed, choices and `[default: ...]` in --help; booleans in
  validate.bool_flag's style (`--reward.force_penalty` / `--reward.no_force_penalty`);
- presets (experiments.presets): overrides of the tree, nested or dotted;
- config.json's "run": the tree as nested JSON (`from_json` also reads the flat
  "run" of older runs);
- `RunConfig.static_key`: the fields that shape the compiled program.

A leaf's name is unique across the groups, so its bare name is an alias of the
dotted one wherever a name is given: `--frames` (older commands), `config("smoke",
frames=...)`, `cfg.frames` (read only).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import typing
from typing import Any

from experiments import presets, validate
from experiments.methods import METHODS, PLANNED_METHODS
from mjx_envs import scene, shapes
from mjx_envs.env import EnvConfig, RewardConfig
from s2p_jax.agents.drqv2_core import DrQV2Config
from s2p_jax.networks import CONV_IMPLS
from s2p_jax.train import SEED_UPDATES, TrainConfig

_ENV, _REWARD, _AGENT, _TRAIN = EnvConfig(), RewardConfig(), DrQV2Config(), TrainConfig()
STDDEV_SCHEDULE_UNITS = ("decisions", "frames")
CONV_DTYPES = ("float32", "bfloat16")


def field(default, help: str, *, choices=None, check=None, static: bool = True, shown: str | None = None):
    """A config field: `choices` (a tuple, or a callable giving it: a registry), `check(flag, value)`
    (one-line validate.UsageError), `static` (it shapes the compiled program), `shown` (the
    --help default text where the value alone does not say it)."""
    return dataclasses.field(default=default, metadata=dict(help=help, choices=choices, check=check,
                                                            static=static, shown=shown))


def _range(low, high, kind=float):
    check = validate.float_range if kind is float else validate.int_range
    return lambda flag, v: check(flag, v, low, high)


def _positive_ints(flag: str, value) -> None:
    if not (isinstance(value, tuple) and value and all(type(v) is int and v > 0 for v in value)):
        raise validate.UsageError(f"--{flag}={value!r} must be one or more positive integers")


def _optional_positive(flag: str, value) -> None:
    if value is not None:
        validate.positive_int(flag, value)


@dataclasses.dataclass(frozen=True)
class EnvGroup:
    """The MJX env (mjx_envs.EnvConfig) and its primitive scheme (mjx_envs.wrappers)."""

    image_size: int = field(_ENV.image_size, "wrist-camera image side in pixels", check=_range(8, 512, int))
    camera_mount: str = field(_ENV.camera_mount, "wrist-camera mount (docs/env.md, 'Camera mount'); "
                              "bracket_v1 is the first bracket, whose view the peg covers near the hole",
                              choices=lambda: tuple(scene.CAMERA_MOUNTS))
    clearance_mm: float = field(round(_ENV.clearance * 1e3, 6), "radial peg-hole clearance in mm",
                                check=_range(0.1, 5.0))
    max_episode_steps: int = field(_ENV.max_episode_steps, "env steps per episode", check=validate.positive_int)
    action_repeat: int | None = field(None, "action repeat per primitive", check=_optional_positive,
                                      shown="1 for S2P, 2 for DrQ-v2 and MAPLE, 1 for both under the force penalty")
    domain_randomization: bool = field(False, "curriculum domain randomisation of light, appearance, camera "
                                       "pose and dynamics in the training resets (mjx_envs/randomize.py, "
                                       "docs/env.md); the paper's sim2real recipe is --method=svea with it "
                                       "(preset sim2real)")
    dr_start_frames: int = field(0, "frames before the randomisation starts to grow from 0 (strength 0: the "
                                 "default look and dynamics)", check=validate.nonnegative_int)
    dr_ramp_frames: int = field(30_000, "frames over which the strength ramps linearly from 0 to 1 (full "
                                "ranges) after --env.dr_start_frames; 0: full strength at once",
                                check=validate.nonnegative_int)
    eval_domain_randomization: bool = field(False, "evaluate under full-strength randomisation instead of "
                                            "the default scene (clean eval)")


@dataclasses.dataclass(frozen=True)
class RewardGroup:
    """The staged reward (mjx_envs.RewardConfig)."""

    force_penalty: bool = field(_REWARD.force_penalty, "force-penalised reward; S2P uses (x, y, 0, r)+(z), "
                                "DrQ-v2 the planned AR-1 sequence, MAPLE (x, y, 0, r) or (z) at AR 1")
    reach_orientation_scale: float = field(
        _REWARD.reach_orientation_scale, "deviation option (docs/learning.md): k in 1/rad; the reaching "
        "reward is multiplied by 1 - tanh(k * orientation error); 0 = the paper", check=validate.nonnegative_float)
    complete_dist_mm: float = field(
        round(_REWARD.complete_dist * 1e3, 6), "eps_f: completion when the tip is within this distance of the "
        "hole's bottom centre, in mm; 1.0 = the paper. Deviation option (docs/learning.md): a peg at the "
        "bottom sits up to 1.7 mm off-centre, so at 2 every peg pushed to the bottom completes",
        check=_range(0.1, 10.0))


@dataclasses.dataclass(frozen=True)
class AgentGroup:
    """The learner (s2p_jax DrQV2Config and its subclasses; `utd` goes to TrainConfig)."""

    lr: float = field(_AGENT.lr, "Adam learning rate of every optimiser (encoder + critic, actors, SAC's "
                      "temperature)", check=_range(1e-8, 1.0))
    batch_size: int = field(_AGENT.batch_size, "replay batch per update", check=validate.positive_int)
    utd: int = field(_TRAIN.utd, "updates per collected transition (utd * num_envs per vector step)",
                     check=validate.positive_int)
    num_expl_steps: int = field(_AGENT.num_expl_steps, "agent steps (decisions summed over envs; DrQ-v2's "
                                "num_expl_steps) of uniform random actions at the start",
                                check=validate.nonnegative_int)
    stddev_schedule_unit: str = field(
        "decisions", "what the exploration schedule linear(1.0, 0.1, 30000) counts: decisions (agent steps, "
        "DrQ-v2's code) or frames (env frames; deviation option, the reading of older runs)",
        choices=STDDEV_SCHEDULE_UNITS)
    channels: tuple = field(_AGENT.channels, "encoder conv channels, one per stride-2 layer",
                            check=_positive_ints)
    feature_dim: int = field(_AGENT.feature_dim, "actor/critic trunk width", check=validate.positive_int)
    hidden_dims: tuple = field(_AGENT.hidden_dims, "actor/critic MLP widths", check=_positive_ints)
    conv_impl: str = field(_AGENT.conv_impl, "encoder conv: xla (GPU), im2col (fast in lax.scan on CPU) or "
                           "im2col_first (first layer as a patch matmul, xla after it; slower on an H100: 5.85 vs 4.00 ms per "
                           "S2P update)", choices=CONV_IMPLS)
    conv_dtype: str = field(_AGENT.conv_dtype, "encoder conv compute dtype: float32 (the paper) or bfloat16 "
                            "(faster on GPU; params, optimiser and heads stay float32)", choices=CONV_DTYPES)
    augment_at_gather: bool = field(_AGENT.augment_at_gather, "store replay frames edge-padded so the random "
                                    "shift is a crop in the replay gather (same function and draws; faster)")
    flat_optimizer: bool = field(_AGENT.flat_optimizer, "run Adam on each optimiser's parameters raveled into "
                                 "one vector (optax.flatten): the same arithmetic in fewer GPU kernels")


@dataclasses.dataclass(frozen=True)
class TrainGroup:
    """The compiled loop (s2p_jax TrainConfig) and its run: budget, eval, checkpoints, videos."""

    frames: int = field(60_000, "training budget in env frames per seed (rounded up to whole chunks)",
                        check=validate.positive_int)
    num_envs: int = field(_TRAIN.num_envs, "parallel training envs per seed",
                          check=lambda flag, v: validate.num_envs(v, flag=flag))
    warmup_frames: int = field(_TRAIN.warmup_frames, "frames before the first update (DrQ-v2 num_seed_frames)",
                               check=validate.nonnegative_int)
    log_every: int = field(2_560, "env frames per compiled chunk = per metrics line", check=validate.positive_int)
    eval_every: int = field(2_500, "env frames between evaluations (also one at 0 and at the end)",
                            check=validate.positive_int, static=False)
    eval_episodes: int = field(_TRAIN.eval_episodes, "deterministic eval episodes per seed (parallel eval envs)",
                               check=validate.positive_int)
    checkpoint_every: int = field(10_000, "env frames between checkpoints (also at the end and on "
                                  "SIGINT/SIGTERM)", check=validate.positive_int, static=False)
    videos: int = field(4, "eval points that write a wrist-camera GIF and a third-person GIF of the same "
                        "episode", check=validate.nonnegative_int, static=False)
    seed_updates: str = field("auto", "how the updates of --num_seeds seeds run: vmap (one batched program; "
                              "the convs become grouped convs), map (one seed after another, dense convs; same "
                              "results) or auto: map with xla convs on one device (vmap's grouped convs were 14-18x slower on "
                              "an H100), else vmap",
                              choices=SEED_UPDATES + ("auto",))
    terminal_on_success: bool = field(_TRAIN.terminal_on_success, "success ends the episode without bootstrap "
                                      "(discount 0); off: the paper's truncation, which bootstraps")


GROUPS = {"env": EnvGroup, "reward": RewardGroup, "agent": AgentGroup, "train": TrainGroup}


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """The whole config of a run (module doc). Read a leaf as `cfg.agent.lr` (or `cfg.lr`)."""

    preset: str = field("default", "named config: overrides of the defaults below", static=False,
                        choices=lambda: tuple(presets.PRESETS), shown="default on GPU, smoke on CPU")
    task: str = field(_ENV.task, "peg/hole task", choices=lambda: shapes.TASKS, check=lambda f, v: validate.task(v))
    method: str = field("s2p_drqv2", "agent and primitive scheme", choices=lambda: tuple(METHODS),
                        check=lambda f, v: validate.method(v, METHODS, PLANNED_METHODS))
    seed: int = field(0, "first seed; seeds are seed, seed+1, ...", static=False)   # checked with num_seeds
    num_seeds: int = field(1, "seeds trained in one compiled program (vmapped, sharded over devices)",
                           check=validate.positive_int)
    logdir: str = field("", "run directory", static=False, shown="runs/<preset>_<task>_<method>_s<seed>")
    env: EnvGroup = dataclasses.field(default_factory=EnvGroup)
    reward: RewardGroup = dataclasses.field(default_factory=RewardGroup)
    agent: AgentGroup = dataclasses.field(default_factory=AgentGroup)
    train: TrainGroup = dataclasses.field(default_factory=TrainGroup)

    def __getattr__(self, name: str):      # only for names that are not attributes: the bare leaf names
        group = ALIASES.get(name, "").partition(".")[0]
        if not group:
            raise AttributeError(f"{type(self).__name__} has no field {name!r}")
        return getattr(getattr(self, group), name)

    def get(self, name: str):
        """The value of a leaf, by dotted (`agent.lr`) or bare (`lr`) name."""
        group, _, leaf = _dotted(name).rpartition(".")
        return getattr(getattr(self, group) if group else self, leaf)

    def leaves(self) -> dict[str, Any]:
        """{dotted name: value} of every leaf, in the tree's order."""
        return {name: self.get(name) for name in LEAVES}

    def replace(self, **overrides) -> "RunConfig":
        """A copy with `overrides` (bare, dotted via **{"agent.lr": ...}, or nested group dicts)."""
        return from_values({**self.leaves(), **normalize(overrides)})

    def static_key(self) -> tuple:
        """Fields that shape the compiled program (seed, schedule and paths do not)."""
        return tuple((name, value) for name, value in self.leaves().items() if LEAVES[name].metadata["static"])


def _leaf_fields() -> dict[str, dataclasses.Field]:
    out = {}
    for f in dataclasses.fields(RunConfig):
        if f.name in GROUPS:
            out.update({f"{f.name}.{g.name}": g for g in dataclasses.fields(GROUPS[f.name])})
        else:
            out[f.name] = f
    return out


LEAVES: dict[str, dataclasses.Field] = _leaf_fields()      # dotted name -> its field
ALIASES: dict[str, str] = {n.rpartition(".")[2]: n for n in LEAVES}   # bare name -> dotted name
assert len(ALIASES) == len(LEAVES), "a leaf name is repeated across the config groups"
FIELDS = tuple(LEAVES)
LEAF_TYPES = {**typing.get_type_hints(RunConfig),
              **{f"{g}.{k}": t for g, cls in GROUPS.items() for k, t in typing.get_type_hints(cls).items()}}


def leaf_type(name: str):
    """int, float, str, bool or tuple (of ints) of a leaf; `int | None` is int."""
    t = LEAF_TYPES[name]
    args = [a for a in typing.get_args(t) if a is not type(None)]
    return args[0] if args else t


def _dotted(name: str) -> str:
    return name if name in LEAVES else ALIASES.get(name, name)


def choices(name: str) -> tuple | None:
    c = LEAVES[name].metadata.get("choices")
    return tuple(c()) if callable(c) else c


# ------------------------------------------------------------------ values

def normalize(overrides: dict, what: str = "config field") -> dict[str, Any]:
    """{dotted name: value} of overrides given as bare names, dotted names or nested group dicts
    (lists become tuples); an unknown name is a one-line UsageError naming the allowed ones."""
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        if key in GROUPS and isinstance(value, (dict, GROUPS[key])):
            inner = dataclasses.asdict(value) if not isinstance(value, dict) else value
            for k, v in inner.items():
                if f"{key}.{k}" not in LEAVES:
                    _unknown(f"{key}.{k}", what)
                out[f"{key}.{k}"] = v
            continue
        name = _dotted(key)
        if name not in LEAVES:
            _unknown(key, what)
        out[name] = value
    return {k: tuple(v) if isinstance(v, list) and leaf_type(k) is tuple else v for k, v in out.items()}


def _unknown(key: str, what: str):
    raise validate.UsageError(f"unknown {what} {key!r}; allowed: {', '.join(LEAVES)} (or their bare names)")


def from_values(values: dict[str, Any]) -> RunConfig:
    """The RunConfig of {dotted name: value} (missing leaves: the defaults)."""
    top = {k: v for k, v in values.items() if "." not in k}
    groups = {g: cls(**{k.partition(".")[2]: v for k, v in values.items() if k.startswith(g + ".")})
              for g, cls in GROUPS.items()}
    return RunConfig(**top, **groups)


def defaults() -> dict[str, Any]:
    """{dotted name: default} of the tree: the paper's config (preset 'default')."""
    return RunConfig().leaves()


def preset_overrides(name: str) -> dict[str, Any]:
    """A preset's overrides of the tree, {dotted name: value}."""
    validate.preset(name, presets.PRESETS)
    return normalize(presets.PRESETS[name], what=f"field of preset {name!r}:")


def preset_values(name: str) -> dict[str, Any]:
    """{dotted name: value} of `name`: the defaults with the preset's overrides."""
    return {**defaults(), **preset_overrides(name)}


def resolve_seed_updates(values: dict) -> dict:
    """`seed_updates="auto"` -> map for lax (cuDNN) convs on one device, else vmap (dotted or bare keys).

    Measured on an H100 (docs/benchmarks.md): 5 seeds' S2P updates take 19.8 ms
    under lax.map and 273 ms under vmap, whose per-seed kernels make every conv
    a grouped conv; one seed under map is the plain program the learner bench
    times (im2col_first keeps cuDNN convs after its first layer: map too). im2col
    convs are matmuls, which vmap batches well (the CPU default), and several
    devices shard the vmapped seeds.
    """
    su = "train.seed_updates" if "train.seed_updates" in values else "seed_updates"
    ci = "agent.conv_impl" if "agent.conv_impl" in values else "conv_impl"
    if values.get(su) != "auto":
        return values
    import jax
    single = len(jax.devices()) == 1 and values.get(ci, "xla") in ("xla", "im2col_first")
    return {**values, su: "map" if single else "vmap"}


def make(preset: str = "smoke", overrides: dict | None = None) -> RunConfig:
    """The RunConfig of `preset` with `overrides` (bare, dotted or nested names), `seed_updates`
    resolved, `logdir` defaulting to runs/<preset>_<task>_<method>_s<seed>. Field checks
    only (`check_fields`); experiments.training.config adds the build's."""
    overrides = dict(overrides or {})
    if "preset" in overrides:
        _unknown("preset", "config field")
    values = resolve_seed_updates({**preset_values(preset), **normalize(overrides), "preset": preset})
    cfg = from_values(values)
    if not cfg.logdir:
        cfg = cfg.replace(logdir=os.path.join("runs", f"{preset}_{cfg.task}_{cfg.method}_s{cfg.seed}"))
    return cfg


def check_fields(cfg: RunConfig) -> None:
    """Each field's own check (type, range, choices), one-line UsageError naming `--FIELD`."""
    for name, f in LEAVES.items():
        value, check = cfg.get(name), f.metadata["check"]
        if leaf_type(name) is bool and not isinstance(value, bool):
            raise validate.UsageError(f"--{name}={value!r}; allowed: true, false")
        if check is not None:
            check(name, value)
        elif choices(name) is not None and name != "preset":
            validate.choice(name, value, choices(name))
    validate.seed(cfg.seed, cfg.num_seeds)


# ------------------------------------------------------------------ config.json

# Values older runs ran under for leaves added since, by the name their flat config.json
# would have used: a leaf added later gets its line here (flat and nested config.json alike).
OLD_RUN_VALUES = {
    "augment_at_gather": False,         # before the option: unpadded replay frames
    "complete_dist_mm": 1.0,            # the paper's eps_f
    "stddev_schedule_unit": "frames",   # before the schedule counted agent steps
    "camera_mount": "bracket_v1",       # the first bracket
    "clearance_mm": 1.25,               # shapes.DEFAULT_CLEARANCE, unchanged since the first env
    "lr": 1e-4,                         # DrQV2Config.lr, unless config.json's "agent" says otherwise
    "flat_optimizer": False,            # per-leaf Adam, the only one before the option
}


def is_flat(saved: dict) -> bool:
    """True for the flat "run" of runs saved before the tree (no group is an object)."""
    return not any(isinstance(saved.get(g), dict) for g in GROUPS)


def saved_run_defaults(saved: dict, agent: dict | None = None) -> dict:
    """A flat config.json "run" of an older run with the values it ran under for the fields
    added since (in place; also returned); `agent`: that file's "agent" (the lr it used)."""
    if "num_expl_frames" in saved:   # frames, and their uniform phase in frames (2-frame decisions)
        saved.setdefault("num_expl_steps", saved.pop("num_expl_frames") // 2)
    if isinstance(agent, dict) and "lr" in agent:
        saved.setdefault("lr", agent["lr"])
    for k, v in OLD_RUN_VALUES.items():
        saved.setdefault(k, v)
    return saved


def to_json(cfg: RunConfig) -> dict:
    """config.json's "run": the tree as nested JSON."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_json(saved: dict, agent: dict | None = None) -> RunConfig:
    """The RunConfig of a config.json "run": the nested tree, or the flat dict of older runs
    (their missing fields as they ran, `saved_run_defaults`). Unknown names are skipped."""
    if not isinstance(saved, dict):
        raise TypeError(f"its 'run' is a {type(saved).__name__}, not an object")
    if is_flat(saved):
        saved = saved_run_defaults(dict(saved), agent)
        items = [(_dotted(k), v) for k, v in saved.items()]
    else:
        items = [(k, v) for k, v in saved.items() if k not in GROUPS]
        items += [(f"{g}.{k}", v) for g in GROUPS for k, v in (saved.get(g) or {}).items()]
        present = {k for k, _ in items}   # a leaf added since the tree was saved: as it ran then
        items += [(_dotted(k), v) for k, v in OLD_RUN_VALUES.items() if _dotted(k) not in present]
    return from_values(normalize({k: v for k, v in items if k in LEAVES}))


def flat_view(saved: dict) -> dict:
    """A config.json "run", nested or flat, as {bare name: value} (what experiments.plot reads)."""
    if is_flat(saved):
        return dict(saved)
    return {**{k: v for k, v in saved.items() if k not in GROUPS},
            **{k: v for g in GROUPS for k, v in (saved.get(g) or {}).items()}}


def load_config(logdir: str) -> RunConfig:
    """The RunConfig saved in `logdir`/config.json (logdir set to `logdir`); UsageError if unreadable."""
    path = os.path.join(logdir, "config.json")
    if not os.path.isfile(path):
        raise validate.UsageError(f"--resume: no run in {logdir} (missing config.json)")
    try:
        with open(path) as fh:
            data = json.load(fh)
        cfg = from_json(data["run"], data.get("agent"))
    except (ValueError, KeyError, TypeError, AttributeError, OSError) as e:
        raise validate.UsageError(f"--resume: {path} is unreadable ({type(e).__name__}: {e})") from None
    return cfg.replace(logdir=logdir)


def check_resume(saved: RunConfig, given: dict, run_dir: str) -> None:
    """UsageError naming the first of `given` (names as `normalize` takes them) whose value
    differs from the saved run's: a resume runs the config it was started with."""
    for name, value in normalize(given).items():
        if name != "logdir" and json.dumps(value) != json.dumps(saved.get(name)):
            raise validate.UsageError(f"--{name}={value!r} differs from the run's {saved.get(name)!r} "
                                      f"({run_dir}/config.json); drop it to resume")


# ------------------------------------------------------------------ flags

def help_text(name: str, shown_default: str | None = None) -> str:
    """A leaf's --help: its text, its choices, `[default: ...]`."""
    f = LEAVES[name]
    text = f.metadata["help"]
    c = choices(name)
    if c is not None:
        text += f"; one of {', '.join(c)}"
    shown = f.metadata["shown"] or shown_default
    return f"{text} [default: {shown}]" if shown is not None else text


def flags(shown_default=None) -> dict[str, tuple[Any, str]]:
    """{flag name: (type, help)} of every leaf (`shown_default(name)`: the default text)."""
    return {name: (leaf_type(name), help_text(name, shown_default(name) if shown_default else None))
            for name in LEAVES}


def add_flags(parser: validate.Parser, shown_default=None) -> None:
    """`--NAME` for every leaf (dotted in its group), parsing to None when not given; the bare
    name of a group leaf is a hidden alias (the flag of older commands)."""
    for name, (typ, text) in flags(shown_default).items():
        bare = name.rpartition(".")[2]
        names = [name] + ([bare] if bare != name else [])
        for i, flag in enumerate(names):
            help_ = text if i == 0 else argparse.SUPPRESS
            if typ is bool:
                group, _, leaf = name.rpartition(".")
                negative = f"--{group}.no_{leaf}" if i == 0 and group else f"--no_{flag}"
                validate.bool_flag(parser, flag, default=None, help=help_, dest=name, negative=negative)
            elif typ is tuple:
                parser.add_argument(f"--{flag}", dest=name, type=int, nargs="+", default=None,
                                    metavar="N", help=help_)
            else:
                parser.add_argument(f"--{flag}", dest=name, type=typ, default=None,
                                    metavar=bare.upper(), help=help_)


def parsed(args: argparse.Namespace) -> dict[str, Any]:
    """{dotted name: value} of the leaves given on the command line (add_flags' flags)."""
    return normalize({name: getattr(args, name) for name in LEAVES if getattr(args, name, None) is not None})
