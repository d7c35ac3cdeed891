"""Train one task and method, several seeds in one program: `python -m experiments.run --help`.

Everything is validated before anything compiles. Outputs in --logdir:
config.json (the resolved config), metrics.jsonl (one line per seed per
chunk), videos/*.gif (wrist camera, eval episodes), checkpoints/ (orbax),
tb/ (TensorBoard, only if tensorboardX or torch's writer imports).
See docs/training.md.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import argparse
import dataclasses
import importlib
import json
import math
import os
import signal
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import compile_cache, presets, validate
from s2p_jax import checkpoint as ckpt_lib
from s2p_jax import replay as replay_lib
from s2p_jax import train
from s2p_jax.networks import CONV_IMPLS


# ------------------------------------------------------------------ methods

@dataclasses.dataclass(frozen=True)
class Method:
    """How a method maps onto an agent module and a primitive scheme."""

    agent: str            # module with init / act / update_many / make_spec
    scheme: str           # mjx_envs.wrappers scheme, unconstrained tasks
    force_scheme: str     # scheme under the force penalty (SPEC.md s3, s6)

    def make_spec(self, obs_shape, action_dims, agent_config):
        """The agent module's make_spec(obs_shape, *per-stream dims, config=...)."""
        return importlib.import_module(self.agent).make_spec(tuple(obs_shape), *action_dims, config=agent_config)


METHODS = {
    "s2p_drqv2": Method("s2p_jax.agents.s2p_drqv2", "s2p", "s2p_force"),
    "drqv2": Method("s2p_jax.agents.drqv2", "drqv2", "drqv2_planned"),
    "s2p_sac": Method("s2p_jax.agents.s2p_sac", "s2p", "s2p_force"),
    "maple": Method("s2p_jax.agents.maple", "maple", "maple_force"),
    "svea": Method("s2p_jax.agents.svea", "s2p_sim2real", "s2p_sim2real"),
}
PLANNED_METHODS: tuple = ()   # SPEC.md s6: every method has landed; a planned one errors "not implemented yet"


# ------------------------------------------------------------------ config

@dataclasses.dataclass(frozen=True)
class RunConfig:
    preset: str
    task: str = "trapezoid"
    method: str = "s2p_drqv2"
    seed: int = 0
    num_seeds: int = 1
    num_envs: int = 64
    frames: int = 60_000
    utd: int = 2
    batch_size: int = 256
    force_penalty: bool = False
    terminal_on_success: bool = False
    reach_orientation_scale: float = 0.0
    complete_dist_mm: float = 1.0
    action_repeat: int | None = None
    eval_every: int = 2_500
    eval_episodes: int = 10
    checkpoint_every: int = 10_000
    log_every: int = 2_560
    warmup_frames: int = 4_000
    num_expl_steps: int = 2_000
    stddev_schedule_unit: str = "decisions"
    max_episode_steps: int = 200
    image_size: int = 96
    camera_mount: str = "bracket_v2"   # mjx_envs.scene.DEFAULT_CAMERA_MOUNT
    channels: tuple = (32, 64, 128, 256)
    feature_dim: int = 64
    hidden_dims: tuple = (1024, 1024)
    conv_impl: str = "xla"
    conv_dtype: str = "float32"
    augment_at_gather: bool = True
    seed_updates: str = "vmap"
    domain_randomization: bool = False
    dr_start_frames: int = 0
    dr_ramp_frames: int = 30_000
    eval_domain_randomization: bool = False
    videos: int = 4
    logdir: str = ""

    def static_key(self) -> tuple:
        """Fields that shape the compiled program (seed, schedule and paths do not)."""
        skip = {"seed", "eval_every", "checkpoint_every", "videos", "logdir", "preset"}
        return tuple((f.name, getattr(self, f.name)) for f in dataclasses.fields(self) if f.name not in skip)


# flag -> (type, help); defaults come from the preset (printed in --help)
FLAGS: dict[str, tuple[Any, str]] = {
    "task": (str, f"peg/hole task; one of {', '.join(presets.TASKS)}"),
    "method": (str, f"one of {', '.join(METHODS)}"
               + (f" (planned: {', '.join(PLANNED_METHODS)})" if PLANNED_METHODS else "")),
    "num_envs": (int, "parallel training envs per seed"),
    "frames": (int, "training budget in env frames per seed (rounded up to whole chunks)"),
    "seed": (int, "first seed; seeds are seed, seed+1, ..."),
    "num_seeds": (int, "seeds trained in one compiled program (vmapped, sharded over devices)"),
    "utd": (int, "updates per collected transition (utd * num_envs per vector step)"),
    "batch_size": (int, "replay batch per update"),
    "force_penalty": (bool, "force-penalised reward; S2P uses (x, y, 0, r)+(z), DrQ-v2 the planned AR-1 "
                      "sequence, MAPLE (x, y, 0, r) or (z) at AR 1"),
    "terminal_on_success": (bool, "success ends the episode without bootstrap (discount 0); "
                            "default: the paper's truncation, which bootstraps"),
    "reach_orientation_scale": (float, "deviation option (docs/learning.md): k in 1/rad; the reaching "
                                "reward is multiplied by 1 - tanh(k * orientation error); 0 = the paper"),
    "complete_dist_mm": (float, "eps_f: completion when the tip is within this distance of the hole's "
                         "bottom centre, in mm; 1.0 = the paper. Deviation option (docs/learning.md): a "
                         "peg at the bottom sits up to 1.7 mm off-centre (clearance 1.25 mm), so at 2 "
                         "every peg pushed to the bottom completes"),
    "action_repeat": (int, "action repeat per primitive (default: 1 for S2P, 2 for DrQ-v2 and MAPLE, "
                      "1 for both under the force penalty)"),
    "eval_every": (int, "env frames between evaluations (also one at 0 and at the end)"),
    "eval_episodes": (int, "deterministic eval episodes per seed (parallel eval envs)"),
    "checkpoint_every": (int, "env frames between checkpoints (also at the end and on SIGINT/SIGTERM)"),
    "log_every": (int, "env frames per compiled chunk = per metrics line"),
    "warmup_frames": (int, "frames before the first update (DrQ-v2 num_seed_frames)"),
    "num_expl_steps": (int, "agent steps (decisions summed over envs; DrQ-v2's num_expl_steps) of uniform "
                       "random actions at the start"),
    "stddev_schedule_unit": (str, "what the exploration schedule linear(1.0, 0.1, 30000) counts: decisions "
                             "(agent steps, DrQ-v2's code) or frames (env frames: sigma reaches 0.1 at 30K "
                             "frames; deviation option, the reading of runs before this option)"),
    "max_episode_steps": (int, "env steps per episode"),
    "image_size": (int, "wrist-camera image side in pixels"),
    "camera_mount": (str, "wrist-camera mount (docs/env.md, 'Camera mount'): bracket_v2, or bracket_v1, "
                     "the first bracket, whose view the peg covers near the hole"),
    "feature_dim": (int, "actor/critic trunk width"),
    "conv_impl": (str, "encoder conv: xla (GPU), im2col (fast in lax.scan on CPU) or im2col_first (first layer as a patch matmul, xla after it; slower on an H100: 5.85 vs 4.00 ms per S2P update)"),
    "conv_dtype": (str, "encoder conv compute dtype: float32 (the paper) or bfloat16 (faster on GPU; "
                   "params, optimiser and heads stay float32)"),
    "augment_at_gather": (bool, "store replay frames edge-padded so the random shift is a crop in the "
                          "replay gather (the same function and draws as shifting the batch; faster)"),
    "seed_updates": (str, "how the updates of --num_seeds seeds run: vmap (one batched program; the "
                     "convs become grouped convs), map (one seed after another, dense convs; same results) "
                     "or auto: map with xla convs on one device (vmap's grouped convs were 14-18x slower on "
                     "an H100), else vmap"),
    "domain_randomization": (bool, "curriculum domain randomisation of light, appearance, camera pose and "
                             "dynamics in the training resets (mjx_envs/randomize.py, docs/env.md); the "
                             "paper's sim2real recipe is --method=svea with it (preset sim2real)"),
    "dr_start_frames": (int, "frames before the randomisation starts to grow from 0 (strength 0: the default "
                        "look and dynamics)"),
    "dr_ramp_frames": (int, "frames over which the strength ramps linearly from 0 to 1 (full ranges) after "
                       "--dr_start_frames; 0: full strength at once"),
    "eval_domain_randomization": (bool, "evaluate under full-strength randomisation instead of the default "
                                  "scene (clean eval)"),
    "videos": (int, "eval points that write a wrist-camera GIF"),
}
DR_CURRICULUM_FLAGS = ("dr_start_frames", "dr_ramp_frames")
MAX_NONFINITE_CHUNKS = 3


def _bool(v: str) -> bool:
    if v.lower() in ("1", "true", "yes", "on"):
        return True
    if v.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{v!r} is not a boolean (true/false)")


def _parser() -> argparse.ArgumentParser:
    gpu, smoke = presets.resolve("default"), presets.resolve("smoke")
    p = validate.Parser(
        prog="python -m experiments.run",
        description="Train S2P or a baseline on an MJX peg-in-hole task. Without --preset: the "
                    "paper's config ('default') on GPU, the 'smoke' config on CPU.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="presets: " + ", ".join(presets.PRESETS) + "\n"
               "'smoke' overrides: " + ", ".join(f"{k}={v}" for k, v in presets.PRESETS["smoke"].items()))
    p.add_argument("--preset", default=None,
                   help=f"named config ({', '.join(presets.PRESETS)}); default: 'default' on GPU, 'smoke' on CPU")
    for name, (typ, text) in FLAGS.items():
        d = gpu.get(name, RunConfig.__dataclass_fields__[name].default)
        ds = smoke.get(name, d)
        default = f"{d}" if d == ds else f"{d} (smoke: {ds})"
        kw = dict(type=_bool, nargs="?", const=True) if typ is bool else dict(type=typ)
        p.add_argument(f"--{name}", default=None, help=f"{text} [default: {default}]", **kw)
    p.add_argument("--logdir", default=None,
                   help="run directory [default: runs/<preset>_<task>_<method>_s<seed>]")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --logdir from its latest checkpoint (its config.json rules)")
    p.add_argument("--stop_after_chunks", type=int, default=None,
                   help="checkpoint and stop after this many chunks of this invocation (tests)")
    p.add_argument("--no_progress", action="store_true", help="no tqdm progress bar")
    p.add_argument("--max_nonfinite_chunks", type=int, default=MAX_NONFINITE_CHUNKS,
                   help="stop (checkpointed, resumable) when a seed's losses were NaN/inf in every update "
                        f"of this many consecutive chunks; 0 = never [default: {MAX_NONFINITE_CHUNKS}]")
    return p


def resolve(argv) -> tuple[RunConfig, argparse.Namespace]:
    """Parse and validate flags into a RunConfig; raises UsageError (one line) on bad input."""
    args = _parser().parse_args(argv)
    explicit = {k: v for k, v in vars(args).items() if k in FLAGS and v is not None}
    if args.stop_after_chunks is not None:
        validate.positive_int("stop_after_chunks", args.stop_after_chunks)
    validate.nonnegative_int("max_nonfinite_chunks", args.max_nonfinite_chunks)
    if args.resume:
        if not args.logdir:
            raise validate.UsageError("--resume needs --logdir=RUN_DIR")
        if os.path.exists(args.logdir) and not os.path.isdir(args.logdir):
            raise validate.UsageError(f"--logdir={args.logdir} is a file, not a run directory")
        saved = _load_config(args.logdir)
        validate.writable_dir("logdir", args.logdir, must_exist=True)
        for k, v in explicit.items():
            if _jsonable(saved.get(k)) != _jsonable(v):
                raise validate.UsageError(f"--{k}={v!r} differs from the run's {saved.get(k)!r} "
                                          f"({args.logdir}/config.json); drop it to resume")
        fields = {f.name for f in dataclasses.fields(RunConfig)}
        try:
            cfg = RunConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                               for k, v in saved.items() if k in fields})
        except TypeError as e:
            raise validate.UsageError(f"--resume: {args.logdir}/config.json is unreadable ({e})") from None
        cfg = dataclasses.replace(cfg, logdir=args.logdir)
        _validate(cfg)
        return cfg, args
    preset = args.preset
    if preset is None:
        preset = "default" if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu") else "smoke"
    validate.preset(preset, presets.PRESETS)
    values = resolve_seed_updates({**presets.resolve(preset), **explicit})
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    cfg = RunConfig(preset=preset, **{k: v for k, v in values.items() if k in fields})
    logdir = args.logdir or os.path.join("runs", f"{preset}_{cfg.task}_{cfg.method}_s{cfg.seed}")
    cfg = dataclasses.replace(cfg, logdir=logdir)
    _validate(cfg)
    if not cfg.domain_randomization:
        for k in DR_CURRICULUM_FLAGS:
            if k in explicit:
                raise validate.UsageError(f"--{k}={explicit[k]!r} sets the randomisation curriculum; it needs "
                                          f"--domain_randomization=true (now false)")
    if os.path.isdir(logdir) and os.listdir(logdir):
        raise validate.UsageError(f"--logdir={logdir} exists and is not empty; pass --resume to continue "
                                  f"it or choose another --logdir")
    validate.writable_dir("logdir", logdir)
    return cfg, args


def resolve_seed_updates(values: dict) -> dict:
    """`seed_updates="auto"` -> map for lax (cuDNN) convs on one device, else vmap.

    Measured on an H100 (docs/benchmarks.md): 5 seeds' S2P updates take 19.8 ms
    under lax.map and 273 ms under vmap, whose per-seed kernels make every conv
    a grouped conv; one seed under map is the plain program the learner bench
    times (im2col_first keeps cuDNN convs after its first layer: map too). im2col
    convs are matmuls, which vmap batches well (the CPU default), and several
    devices shard the vmapped seeds.
    """
    if values.get("seed_updates") != "auto":
        return values
    single = len(jax.devices()) == 1 and values.get("conv_impl", "xla") in ("xla", "im2col_first")
    return {**values, "seed_updates": "map" if single else "vmap"}


def _jsonable(v):
    return json.loads(json.dumps(v))


def _load_config(logdir: str) -> dict:
    path = os.path.join(logdir, "config.json")
    if not os.path.isfile(path):
        raise validate.UsageError(f"--resume: no run in {logdir} (missing config.json)")
    try:
        with open(path) as fh:
            saved = json.load(fh)["run"]
    except (ValueError, KeyError, TypeError, OSError) as e:
        raise validate.UsageError(f"--resume: {path} is unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(saved, dict):
        raise validate.UsageError(f"--resume: {path} is unreadable (its 'run' is a {type(saved).__name__}, "
                                  f"not an object)")
    # runs saved before the field existed stored unpadded replay frames
    saved.setdefault("augment_at_gather", False)
    saved.setdefault("complete_dist_mm", 1.0)   # runs saved before the option: the paper's eps_f
    # runs saved before the schedule counted agent steps: frames, and their uniform phase in
    # frames (every such run had 2-frame decisions)
    saved.setdefault("stddev_schedule_unit", "frames")
    if "num_expl_frames" in saved:
        saved.setdefault("num_expl_steps", saved.pop("num_expl_frames") // 2)
    saved.setdefault("camera_mount", "bracket_v1")   # runs saved before the option: the first bracket
    return saved


def _validate(cfg: RunConfig) -> None:
    validate.task(cfg.task)
    validate.method(cfg.method, METHODS, PLANNED_METHODS)
    ndev = len(jax.devices())
    for name in ("frames", "num_seeds", "utd", "batch_size", "eval_every", "eval_episodes",
                 "checkpoint_every", "log_every", "max_episode_steps", "feature_dim"):
        validate.positive_int(name, getattr(cfg, name))
    for name in ("warmup_frames", "num_expl_steps", "videos", "dr_start_frames", "dr_ramp_frames"):
        validate.nonnegative_int(name, getattr(cfg, name))
    validate.seed(cfg.seed, cfg.num_seeds)
    validate.num_envs(cfg.num_envs, 1 if ndev == 1 or cfg.num_seeds % ndev == 0 else ndev)
    validate.nonnegative_float("reach_orientation_scale", cfg.reach_orientation_scale)
    validate.float_range("complete_dist_mm", cfg.complete_dist_mm, 0.1, 10.0)
    validate.choice("conv_impl", cfg.conv_impl, CONV_IMPLS)
    validate.choice("stddev_schedule_unit", cfg.stddev_schedule_unit, STDDEV_SCHEDULE_UNITS)
    validate.choice("seed_updates", cfg.seed_updates, train.SEED_UPDATES)
    if cfg.seed_updates == "map" and ndev > 1:
        raise validate.UsageError(f"--seed_updates=map runs seeds one after another on one device; "
                                  f"with {ndev} devices use vmap (seeds are sharded across them)")
    validate.choice("conv_dtype", cfg.conv_dtype, ("float32", "bfloat16"))
    validate.int_range("image_size", cfg.image_size, 8, 512)
    from mjx_envs import scene
    validate.choice("camera_mount", cfg.camera_mount, tuple(scene.CAMERA_MOUNTS))
    for name in ("domain_randomization", "eval_domain_randomization"):
        if not isinstance(getattr(cfg, name), bool):
            raise validate.UsageError(f"--{name}={getattr(cfg, name)!r}; allowed: true, false")
    if cfg.action_repeat is not None:
        validate.positive_int("action_repeat", cfg.action_repeat)
    scheme = _scheme(cfg)
    if cfg.max_episode_steps % scheme.env_steps_per_decision:
        raise validate.UsageError(f"--max_episode_steps={cfg.max_episode_steps} is not a multiple of the "
                                  f"{scheme.env_steps_per_decision} env steps of a {scheme.name} decision")
    # replay memory, per device
    spec = _spec(cfg, scheme)
    share = max(1, cfg.num_envs * cfg.num_seeds // ndev)
    try:
        if jax.default_backend() == "cpu":     # CPU devices share the host's memory: all seeds' buffers
            replay_lib.check_fits(spec.replay_config(cfg.num_envs * cfg.num_seeds, _capacity(cfg, scheme)),
                                  available=validate.host_memory_available())
        else:
            replay_lib.check_fits(spec.replay_config(share, _capacity(cfg, scheme)))
    except MemoryError as e:
        raise validate.UsageError(str(e)) from None


# ------------------------------------------------------------------ build

def _scheme(cfg: RunConfig):
    from mjx_envs import wrappers
    m = METHODS[cfg.method]
    return wrappers.make_scheme(m.force_scheme if cfg.force_penalty else m.scheme,
                                action_repeat=cfg.action_repeat)


STDDEV_SCHEDULE_UNITS = ("decisions", "frames")


def _agent_config(cfg: RunConfig):
    """The agent's config. The agents count agent steps; --stddev_schedule_unit=frames gives the
    schedule's 30000 in env frames as its duration in agent steps (30000 / frames per decision)."""
    from s2p_jax.agents.common import DrQV2Config
    init, final, duration = DrQV2Config.stddev_schedule
    if cfg.stddev_schedule_unit == "frames":
        duration = duration / _scheme(cfg).env_steps_per_decision
    return DrQV2Config(stddev_schedule=(init, final, duration), batch_size=cfg.batch_size, utd=cfg.utd, channels=tuple(cfg.channels),
                       feature_dim=cfg.feature_dim, hidden_dims=tuple(cfg.hidden_dims),
                       conv_impl=cfg.conv_impl, conv_dtype=cfg.conv_dtype,
                       augment_at_gather=cfg.augment_at_gather,
                       num_expl_steps=cfg.num_expl_steps)


def _spec(cfg: RunConfig, scheme):
    obs_shape = (scheme.frame_stack, cfg.image_size, cfg.image_size, 3)
    return METHODS[cfg.method].make_spec(obs_shape, scheme.action_dims, _agent_config(cfg))


def chunk_iters(cfg: RunConfig, frames_per_decision: int) -> int:
    return max(1, cfg.log_every // (cfg.num_envs * frames_per_decision))


def total_chunks(cfg: RunConfig, frames_per_decision: int) -> int:
    per_chunk = chunk_iters(cfg, frames_per_decision) * cfg.num_envs * frames_per_decision
    return math.ceil(cfg.frames / per_chunk)


def _capacity(cfg: RunConfig, scheme) -> int:
    fpd = scheme.env_steps_per_decision
    frames = total_chunks(cfg, fpd) * chunk_iters(cfg, fpd) * cfg.num_envs * fpd
    return replay_lib.default_capacity_per_env(frames, fpd, cfg.num_envs,
                                               cfg.max_episode_steps // fpd)


@dataclasses.dataclass
class Built:
    env: Any                  # SchemeEnv
    env_fns: train.EnvFns
    spec: Any
    train_config: train.TrainConfig
    init: Any
    run_chunk: Any
    evaluate: Any
    shardings: Any
    frames_per_chunk: int
    compiled: dict = dataclasses.field(default_factory=dict)   # name -> AOT executable (precompile)

    def fn(self, name: str):
        """The compiled executable of `init` / `evaluate` / `run_chunk` if precompiled, else the jit."""
        return self.compiled.get(name, getattr(self, name))


_BUILT: dict[tuple, Built] = {}


def build(cfg: RunConfig) -> Built:
    """Env, agent and the compiled functions; memoised on the static config (tests reuse compiles)."""
    key = cfg.static_key()
    if key in _BUILT:
        return _BUILT[key]
    from mjx_envs import env as env_lib, wrappers
    scheme = _scheme(cfg)
    env = env_lib.PegInHole(env_lib.EnvConfig(
        task=cfg.task, observation="pixels", image_size=cfg.image_size, camera_mount=cfg.camera_mount,
        max_episode_steps=cfg.max_episode_steps,
        reward=env_lib.RewardConfig(force_penalty=cfg.force_penalty,
                                    reach_orientation_scale=cfg.reach_orientation_scale,
                                    complete_dist=1e-3 * cfg.complete_dist_mm),
        domain_randomization=domain_randomization(cfg)))
    senv = wrappers.SchemeEnv(env, scheme)
    reset, auto_reset, eval_reset = senv.reset, senv.auto_reset, None
    if cfg.domain_randomization:      # training resets at the curriculum's strength
        reset = lambda rng, frames: senv.reset(rng, dr_strength(cfg, frames))               # noqa: E731
        auto_reset = lambda st, frames: senv.auto_reset(st, dr_strength(cfg, frames))     # noqa: E731
        eval_reset = senv.reset       # clean eval: the default scene, no "dr_*" state
    if cfg.eval_domain_randomization:
        eval_reset = lambda rng: senv.reset(rng, 1.0)                                     # noqa: E731
    fns = train.EnvFns(
        reset=reset, step_stream=lambda st, stream, action: senv.step_stream(st, stream, action),
        auto_reset=auto_reset, success=lambda st: st.env.metrics["success"],
        action_dims=scheme.action_dims, obs_shape=(scheme.frame_stack, cfg.image_size, cfg.image_size, 3),
        frames_per_decision=scheme.env_steps_per_decision,
        decisions_per_episode=senv.decisions_per_episode,
        step_any=senv.step_any if senv.uniform else None,
        diagnostics=lambda st: {"stage": st.env.metrics["stage"].astype(jnp.float32),
                                "tip_to_hole_mm": 1e3 * st.env.metrics["ds1"],
                                "tip_to_bottom_mm": 1e3 * st.env.metrics["ds2"],
                                "lateral_mm": 1e3 * st.env.metrics["lateral"],
                                "orientation_err_deg": jnp.degrees(st.env.metrics["orientation_error"])},
        stage_names=env_lib.STAGES,
        reset_takes_frames=cfg.domain_randomization, eval_reset=eval_reset,
        blowup=lambda st: st.env.metrics["blowup"])
    spec = _spec(cfg, scheme)
    fpd = scheme.env_steps_per_decision
    tcfg = train.TrainConfig(num_envs=cfg.num_envs, num_seeds=cfg.num_seeds,
                             chunk_iters=chunk_iters(cfg, fpd), utd=cfg.utd,
                             warmup_frames=cfg.warmup_frames, capacity_per_env=_capacity(cfg, scheme),
                             eval_episodes=cfg.eval_episodes,
                             terminal_on_success=cfg.terminal_on_success,
                             seed_updates=cfg.seed_updates)
    agent = importlib.import_module(METHODS[cfg.method].agent)
    shardings = None
    if len(jax.devices()) > 1:
        mesh = jax.sharding.Mesh(np.array(jax.devices()), ("d",))
        init0, _, _ = train.make_train(fns, agent, spec, tcfg)
        shardings = train.state_shardings(jax.eval_shape(init0, train.seed_keys(0, cfg.num_seeds)), mesh)
    init, run_chunk, evaluate = train.make_train(fns, agent, spec, tcfg, shardings)
    init = jax.jit(init, out_shardings=shardings) if shardings is not None else jax.jit(init)
    built = Built(senv, fns, spec, tcfg, init, run_chunk, evaluate, shardings,
                  tcfg.chunk_iters * cfg.num_envs * fpd)
    _BUILT[key] = built
    return built


def domain_randomization(cfg: RunConfig):
    """The env's randomisation ranges: the defaults of mjx_envs.randomize if any DR flag is on, else None."""
    if not (cfg.domain_randomization or cfg.eval_domain_randomization):
        return None
    from mjx_envs import randomize
    return randomize.DomainRandomization()


def dr_strength(cfg: RunConfig, frames):
    """The curriculum's strength at `frames` nominal training frames (jittable; numpy in, jax out)."""
    from mjx_envs import randomize
    return randomize.curriculum_strength(frames, cfg.dr_start_frames, cfg.dr_ramp_frames)


def precompile(b: Built, cfg: RunConfig) -> None:
    """Compile init, evaluate and run_chunk at the same time, in threads.

    The three are independent given the state's shapes (jax.eval_shape), and
    each carries the MJX physics and the renderer; compiled one after the other
    they were most of a run's start-up. Tracing stays serial (Python), the XLA
    compiles overlap. Single-device only (sharded programs compile lazily);
    S2P_JAX_SERIAL_COMPILE=1 turns it off. Memoised in `b.compiled`.
    """
    if b.compiled or b.shardings is not None or os.environ.get("S2P_JAX_SERIAL_COMPILE") == "1":
        return
    from concurrent.futures import ThreadPoolExecutor
    t0 = time.time()
    guess = _COLD_COMPILE["cpu" if jax.default_backend() == "cpu" else "gpu"]
    print(f"tracing and compiling the training programs (init, evaluate, run_chunk): {guess} on a "
          f"first run; cached in {compile_cache.cache_dir()}, a rerun of this config loads them in "
          f"seconds", file=sys.stderr, flush=True)
    keys = train.seed_keys(cfg.seed, cfg.num_seeds)
    state = jax.eval_shape(b.init, keys)
    eval_keys = jax.eval_shape(lambda: train.eval_keys(cfg.seed, cfg.num_seeds, 0))
    lowered = {"init": b.init.lower(keys), "evaluate": b.evaluate.lower(state.seeds.agent, eval_keys),
               "run_chunk": b.run_chunk.lower(state)}
    with ThreadPoolExecutor(len(lowered)) as pool:
        futures = {k: pool.submit(low.compile) for k, low in lowered.items()}
        _report_compile(futures, t0)
        b.compiled.update({k: f.result() for k, f in futures.items()})


# Cold compile of the three programs, measured (docs/benchmarks.md, "Start-up"): the README's
# CPU command on 2 cores and the paper's config on an H100.
_COLD_COMPILE = {"cpu": "about 3 minutes on 2 CPU cores", "gpu": "about 2 minutes"}


def _report_compile(futures, t0: float, every: float = 30.0) -> None:
    """A line every `every` s until the compiles are done, then their time since `t0`
    (stderr, so metrics on stdout stay clean): the silent minutes are visibly the compile."""
    import concurrent.futures as cf
    print(f"  traced in {time.time() - t0:.0f} s; compiling", file=sys.stderr, flush=True)
    pending = set(futures.values())
    while pending:
        _, pending = cf.wait(pending, timeout=every)
        if pending:
            print(f"  still compiling ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    print(f"compiled in {time.time() - t0:.0f} s", file=sys.stderr, flush=True)


# ------------------------------------------------------------------ outputs

# chunk metrics written above in their own form; every other key of run_chunk's
# metrics is the agent's (critic_loss, ..., S2P-SAC's alpha_0, MAPLE's alpha_s, ...)
CHUNK_KEYS = frozenset({"train_return", "train_success", "train_episodes", "env_frames",
                        "train_reward", "updates", "train_blowups", "nonfinite_updates"})


def nonfinite_streaks(streaks: list[int], updates, nonfinite) -> list[int]:
    """Per seed, consecutive chunks (up to this one) whose every update had non-finite metrics."""
    return [k + 1 if int(u) > 0 and int(b) >= int(u) else 0 for k, u, b in zip(streaks, updates, nonfinite)]


def _due(every: int, frames: int, prev: int) -> bool:
    return frames // every > prev // every


def _scalar(x):
    x = float(x)
    return None if not math.isfinite(x) else round(x, 6)


def _tb_writer(path: str):
    """A TensorBoard writer if one imports without new dependencies, else None."""
    for mod in ("tensorboardX", "torch.utils.tensorboard"):
        try:
            return importlib.import_module(mod).SummaryWriter(path)
        except Exception:
            continue
    return None


def write_gif(path: str, frames: np.ndarray, scale: int = 1, ms: int = 80) -> None:
    """uint8 (T, H, W, 3) -> animated GIF (pillow)."""
    from PIL import Image
    imgs = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST)
            for f in np.asarray(frames, np.uint8)]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=ms, loop=0)


def _truncate_lines(path: str, n: int) -> None:
    if not os.path.exists(path):
        if n:
            raise ckpt_lib.CheckpointError(f"{path} is missing but the checkpoint expects {n} lines")
        return
    with open(path) as fh:
        lines = fh.readlines()
    if len(lines) < n:
        raise ckpt_lib.CheckpointError(f"{path} has {len(lines)} lines, the checkpoint expects {n}")
    with open(path, "w") as fh:
        fh.writelines(lines[:n])


# ------------------------------------------------------------------ main

class _Stop:
    """SIGINT/SIGTERM set a flag; the loop checkpoints after the running chunk and exits."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:   # not the main thread
                pass
        return self

    def _handle(self, signum, _frame):
        self.signum = signum

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def main(argv=None) -> str:
    """Run (or resume) training; returns the run directory."""
    t_start = time.time()
    # A repeated config (resume, another seed) loads its programs instead of recompiling.
    compile_cache.enable()
    try:
        cfg, args = resolve(sys.argv[1:] if argv is None else list(argv))
    except validate.UsageError:
        raise
    run_dir = cfg.logdir
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    metrics_path = os.path.join(run_dir, "metrics.jsonl")
    b = build(cfg)
    precompile(b, cfg)
    fpd = b.env_fns.frames_per_decision
    n_chunks = total_chunks(cfg, fpd)
    seeds = [cfg.seed + i for i in range(cfg.num_seeds)]

    if args.resume:
        try:
            ckpt = ckpt_lib.Checkpointer(ckpt_dir, create=False)
            abstract = jax.eval_shape(b.init, train.seed_keys(cfg.seed, cfg.num_seeds))
            if b.shardings is not None:
                abstract = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                        abstract, b.shardings)
            state, meta = ckpt.restore(abstract)
            chunk, n_lines = int(meta["chunk"]), int(meta["metrics_lines"])
            _truncate_lines(metrics_path, n_lines)
        except ckpt_lib.CheckpointError as e:
            raise validate.UsageError(f"--resume: {e}") from None
    else:
        os.makedirs(run_dir, exist_ok=True)
        ckpt = ckpt_lib.Checkpointer(ckpt_dir)
        state, chunk, n_lines = b.fn("init")(train.seed_keys(cfg.seed, cfg.num_seeds)), 0, 0
    state = train.place(state, b.shardings)
    resolved = {"run": dataclasses.asdict(cfg),
                "derived": {"chunk_iters": b.train_config.chunk_iters, "frames_per_chunk": b.frames_per_chunk,
                            "total_chunks": n_chunks, "total_frames": n_chunks * b.frames_per_chunk,
                            "capacity_per_env": b.train_config.capacity_per_env,
                            "warmup_iters": train.warmup_iters(b.env_fns, b.spec, b.train_config),
                            "updates_per_iter": b.train_config.updates_per_iter,
                            "frames_per_decision": fpd, "decisions_per_episode": b.env_fns.decisions_per_episode,
                            "scheme": b.env.scheme.name, "action_dims": list(b.env_fns.action_dims),
                            "replay_bytes": replay_lib.buffer_bytes(b.spec.replay_config(
                                cfg.num_envs, b.train_config.capacity_per_env)) * cfg.num_seeds,
                            "devices": [str(d) for d in jax.devices()],
                            "preset_source": "explicit" if args.preset else f"auto ({jax.default_backend()})"},
                "agent": dataclasses.asdict(b.spec.config)}
    dr = domain_randomization(cfg)
    if dr is not None:
        resolved["domain_randomization"] = dataclasses.asdict(dr)
    tb = _tb_writer(os.path.join(run_dir, "tb"))
    resolved["derived"]["tensorboard"] = "tb/" if tb is not None else "unavailable (no tensorboardX/torch)"
    if not args.resume:
        with open(os.path.join(run_dir, "config.json"), "w") as fh:
            json.dump(resolved, fh, indent=1, default=str)

    latest_eval: dict[str, Any] = {}

    def evaluate(c: int) -> dict:
        m, video = b.fn("evaluate")(state.seeds.agent, train.eval_keys(cfg.seed, cfg.num_seeds, c))
        m = jax.tree.map(np.asarray, m)
        frames = c * b.frames_per_chunk
        vid_every = max(1, cfg.frames // max(cfg.videos - 1, 1))
        if cfg.videos and (c == 0 or c == n_chunks or _due(vid_every, frames, frames - b.frames_per_chunk)):
            os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
            write_gif(os.path.join(run_dir, "videos", f"eval_{frames:08d}_seed{seeds[0]}.gif"),
                      np.asarray(video[0]), scale=max(1, 96 // cfg.image_size))
        latest_eval.update(success=float(m["eval_success"].mean()))
        return m

    def write(lines: list[dict]) -> None:
        nonlocal n_lines
        with open(metrics_path, "a") as fh:
            for line in lines:
                fh.write(json.dumps(line) + "\n")
        n_lines += len(lines)
        if tb is not None:
            for line in lines:
                for k, v in line.items():
                    if isinstance(v, float) and k not in ("seed",):
                        tb.add_scalar(f"seed{line['seed']}/{k}", v, line["frames"])

    def save(c: int) -> None:
        ckpt.save(c, state, {"chunk": c, "metrics_lines": n_lines, "frames": c * b.frames_per_chunk})

    if chunk == 0:
        m = evaluate(0)
        write([{"frames": 0, "env_frames": 0, "seed": s, "chunk": 0, "train_return": None,
                "eval_success": _scalar(m["eval_success"][i]), "eval_return": _scalar(m["eval_return"][i]),
                **{k: _scalar(v[i]) for k, v in m.items() if k not in ("eval_success", "eval_return")},
                "fps": None, "wall_seconds": round(time.time() - t_start, 1)}
               for i, s in enumerate(seeds)])
        save(0)

    from tqdm import tqdm
    bar = tqdm(total=n_chunks * b.frames_per_chunk, initial=chunk * b.frames_per_chunk, unit="frame",
               disable=args.no_progress, dynamic_ncols=True, desc=f"{cfg.task}/{cfg.method}")
    done_here = 0
    streaks = [0] * len(seeds)
    diverged: list[int] = []
    with _Stop() as stop:
        while chunk < n_chunks:
            t0 = time.time()
            state, m = b.fn("run_chunk")(state)
            m = jax.tree.map(np.asarray, m)          # waits for the chunk
            dt = time.time() - t0
            chunk += 1
            done_here += 1
            frames = chunk * b.frames_per_chunk
            fps = b.frames_per_chunk * cfg.num_seeds / dt
            ev = evaluate(chunk) if (chunk == n_chunks or _due(cfg.eval_every, frames, frames - b.frames_per_chunk)) else None
            lines = []
            for i, s in enumerate(seeds):
                line = {"frames": frames, "env_frames": int(m["env_frames"][i]), "seed": s, "chunk": chunk,
                        "train_return": _scalar(m["train_return"][i]) if m["train_episodes"][i] else None,
                        "train_success": _scalar(m["train_success"][i]) if m["train_episodes"][i] else None,
                        "train_episodes": int(m["train_episodes"][i]),
                        "train_blowups": int(m["train_blowups"][i]),
                        "eval_success": _scalar(ev["eval_success"][i]) if ev else None,
                        "eval_return": _scalar(ev["eval_return"][i]) if ev else None,
                        **{k: _scalar(v[i]) for k, v in (ev or {}).items()
                           if k not in ("eval_success", "eval_return")},
                        **({"dr_strength": round(float(dr_strength(cfg, frames)), 6)}
                           if cfg.domain_randomization else {}),
                        "fps": round(fps, 2), "chunk_seconds": round(dt, 3),
                        "wall_seconds": round(time.time() - t_start, 1)}
                updated = bool(m["updates"][i])      # learner metrics are None before the first update
                for k in ("train_reward", "updates", *sorted(set(m) - CHUNK_KEYS)):
                    line[k] = _scalar(m[k][i]) if updated or k in ("train_reward", "updates") else None
                line["nonfinite_updates"] = int(m["nonfinite_updates"][i])   # NaN/inf losses: null above
                lines.append(line)
            write(lines)
            streaks = nonfinite_streaks(streaks, m["updates"], m["nonfinite_updates"])
            diverged = [s for s, k in zip(seeds, streaks) if args.max_nonfinite_chunks and k >= args.max_nonfinite_chunks]
            stopping = stop.signum is not None or bool(diverged) or (args.stop_after_chunks is not None
                                                                     and done_here >= args.stop_after_chunks)
            if chunk == n_chunks or stopping or _due(cfg.checkpoint_every, frames, frames - b.frames_per_chunk):
                save(chunk)
            bar.update(b.frames_per_chunk)
            bar.set_postfix(fps=f"{fps:.0f}", eval_success=latest_eval.get("success"))
            if stopping:
                break
    bar.close()
    ckpt.close()
    if tb is not None:
        tb.close()
    if diverged and chunk < n_chunks:
        raise SystemExit(f"error: the losses of seed{'s' * (len(diverged) > 1)} {', '.join(map(str, diverged))} were NaN/inf in every update "
                         f"of {args.max_nonfinite_chunks} consecutive chunks (metrics.jsonl: nonfinite_updates == "
                         f"updates); stopped after chunk {chunk}, checkpointed: --resume --logdir={run_dir} "
                         f"continues it (--max_nonfinite_chunks=0 never stops)")
    if stop.signum is not None:
        if chunk < n_chunks:
            print(f"stopped by signal {stop.signum} after chunk {chunk}; resume with "
                  f"--resume --logdir={run_dir}", file=sys.stderr)
            raise SystemExit(128 + stop.signum)
        # it came during the last chunk: nothing is left to resume
        print(f"signal {stop.signum} came during the last chunk; the run is complete "
              f"({chunk} chunks)", file=sys.stderr)
    return run_dir


if __name__ == "__main__":
    main()
