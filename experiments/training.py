"""A whole training run as a library call: `train(config(...), progress)` -> the metrics.

    from experiments import training
    cfg = training.config("smoke", task="square", num_seeds=3, logdir="runs/sq")
    result = training.train(cfg, progress=lambda p: print(p["chunk"], "/", p["total_chunks"]))
    result.metrics          # the lines of metrics.jsonl (one per seed per chunk)

It lives on the experiments side because it wires the two libraries
together: `s2p_jax` (the compiled loop, agents, replay, checkpoints) never
imports `mjx_envs` (the MJX env) nor the reverse. `experiments.run` is this
module plus argument parsing; `experiments.serve`, `experiments.bench train`
and the notebook call the same public functions.

A run directory holds config.json (written atomically before anything
compiles), metrics.jsonl, videos/ (wrist-camera GIF and third-person GIF of
the same eval episode), checkpoints/ (orbax), tb/ (if a TensorBoard writer
imports) and .lock (held while a run uses the directory). It is always
either resumable or restartable: `train(..., resume=True)` continues from the
newest checkpoint that restores, and restarts from chunk 0 when the run was
stopped before its first checkpoint. See docs/training.md.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import dataclasses
import fcntl
import importlib
import json
import math
import os
import shutil
import signal
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments import compile_cache, presets, validate
from s2p_jax import checkpoint as ckpt_lib
from s2p_jax import replay as replay_lib
from s2p_jax import train as train_lib
from s2p_jax.agents import drqv2, maple, s2p_drqv2, s2p_sac, svea
from s2p_jax.agents.base import AgentModule
from s2p_jax.agents.drqv2_core import DrQV2Config
from s2p_jax.networks import CONV_IMPLS


# ------------------------------------------------------------------ methods

@dataclasses.dataclass(frozen=True)
class Method:
    """How a method maps onto an agent module and a primitive scheme."""

    agent: AgentModule    # the agent's module (s2p_jax.agents.base.AgentModule)
    scheme: str           # mjx_envs.wrappers scheme, unconstrained tasks
    force_scheme: str     # scheme under the force penalty (SPEC.md s3, s6)

    def make_spec(self, obs_shape, action_dims, agent_config):
        """The agent module's make_spec(obs_shape, *per-stream dims, config=...)."""
        return self.agent.make_spec(tuple(obs_shape), *action_dims, config=agent_config)


# Method names as runs store them (config.json "method"), their agents imported here so a
# reader finds every user of an agent module.
METHODS = {
    "s2p_drqv2": Method(s2p_drqv2, "s2p", "s2p_force"),
    "drqv2": Method(drqv2, "drqv2", "drqv2_planned"),
    "s2p_sac": Method(s2p_sac, "s2p", "s2p_force"),
    "maple": Method(maple, "maple", "maple_force"),
    "svea": Method(svea, "s2p_sim2real", "s2p_sim2real"),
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


FIELDS = tuple(f.name for f in dataclasses.fields(RunConfig))
STDDEV_SCHEDULE_UNITS = ("decisions", "frames")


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


def config(preset: str = "smoke", **overrides) -> RunConfig:
    """The validated RunConfig of `preset` with `overrides` (RunConfig field names).

    `logdir` defaults to runs/<preset>_<task>_<method>_s<seed>. Raises
    validate.UsageError (one line) on a bad value.
    """
    validate.preset(preset, presets.PRESETS)
    unknown = sorted(set(overrides) - set(FIELDS) | ({"preset"} & set(overrides)))
    if unknown:
        raise validate.UsageError(f"unknown config field {unknown[0]!r}; allowed: "
                                  f"{', '.join(f for f in FIELDS if f != 'preset')}")
    values = resolve_seed_updates({**presets.resolve(preset), **overrides})
    cfg = RunConfig(preset=preset, **{k: v for k, v in values.items() if k in FIELDS})
    if not cfg.logdir:
        cfg = dataclasses.replace(cfg, logdir=os.path.join(
            "runs", f"{preset}_{cfg.task}_{cfg.method}_s{cfg.seed}"))
    validate_config(cfg)
    return cfg


def _jsonable(v):
    return json.loads(json.dumps(v))


def saved_run_defaults(saved: dict) -> dict:
    """A config.json "run" of an older run with the values it ran under for fields added since
    (in place; also returned): what `load_config` and experiments.serve read."""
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


def load_config(logdir: str) -> RunConfig:
    """The RunConfig saved in `logdir`/config.json (logdir set to `logdir`), older runs'
    missing fields filled by `saved_run_defaults`."""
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
    saved_run_defaults(saved)
    try:
        cfg = RunConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in saved.items() if k in FIELDS})
    except TypeError as e:
        raise validate.UsageError(f"--resume: {path} is unreadable ({e})") from None
    return dataclasses.replace(cfg, logdir=logdir)


def validate_config(cfg: RunConfig) -> None:
    """One-line UsageError for any value that cannot run, before anything compiles."""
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
    validate.choice("seed_updates", cfg.seed_updates, train_lib.SEED_UPDATES)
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
    scheme = make_scheme(cfg)
    if cfg.max_episode_steps % scheme.env_steps_per_decision:
        raise validate.UsageError(f"--max_episode_steps={cfg.max_episode_steps} is not a multiple of the "
                                  f"{scheme.env_steps_per_decision} env steps of a {scheme.name} decision")
    # replay memory, per device
    spec = make_spec(cfg, scheme)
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

def make_scheme(cfg: RunConfig):
    """The mjx_envs.wrappers primitive scheme of the config's method (and force penalty)."""
    from mjx_envs import wrappers
    m = METHODS[cfg.method]
    return wrappers.make_scheme(m.force_scheme if cfg.force_penalty else m.scheme,
                                action_repeat=cfg.action_repeat)


def agent_config(cfg: RunConfig):
    """The agent's config. The agents count agent steps; --stddev_schedule_unit=frames gives the
    schedule's 30000 in env frames as its duration in agent steps (30000 / frames per decision)."""
    init, final, duration = DrQV2Config.stddev_schedule
    if cfg.stddev_schedule_unit == "frames":
        duration = duration / make_scheme(cfg).env_steps_per_decision
    return DrQV2Config(stddev_schedule=(init, final, duration), batch_size=cfg.batch_size, utd=cfg.utd,
                       channels=tuple(cfg.channels), feature_dim=cfg.feature_dim,
                       hidden_dims=tuple(cfg.hidden_dims), conv_impl=cfg.conv_impl, conv_dtype=cfg.conv_dtype,
                       augment_at_gather=cfg.augment_at_gather, num_expl_steps=cfg.num_expl_steps)


def make_spec(cfg: RunConfig, scheme):
    """The agent's spec (obs shape, per-stream action dims, agent config) for `scheme`."""
    obs_shape = (scheme.frame_stack, cfg.image_size, cfg.image_size, 3)
    return METHODS[cfg.method].make_spec(obs_shape, scheme.action_dims, agent_config(cfg))


def agent_module(cfg: RunConfig) -> AgentModule:
    """The agent module of the config's method."""
    return METHODS[cfg.method].agent


def chunk_iters(cfg: RunConfig, frames_per_decision: int) -> int:
    return max(1, cfg.log_every // (cfg.num_envs * frames_per_decision))


def total_chunks(cfg: RunConfig, frames_per_decision: int | None = None) -> int:
    fpd = make_scheme(cfg).env_steps_per_decision if frames_per_decision is None else frames_per_decision
    per_chunk = chunk_iters(cfg, fpd) * cfg.num_envs * fpd
    return math.ceil(cfg.frames / per_chunk)


def _capacity(cfg: RunConfig, scheme) -> int:
    fpd = scheme.env_steps_per_decision
    frames = total_chunks(cfg, fpd) * chunk_iters(cfg, fpd) * cfg.num_envs * fpd
    return replay_lib.default_capacity_per_env(frames, fpd, cfg.num_envs,
                                               cfg.max_episode_steps // fpd)


# The eval video's second view: the fixed scene camera (mjx_envs.scene), this size.
SCENE_VIDEO_SIZE = 64


@dataclasses.dataclass
class Built:
    env: Any                  # SchemeEnv
    env_fns: train_lib.EnvFns
    spec: Any
    train_config: train_lib.TrainConfig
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


def make_env(cfg: RunConfig):
    """The SchemeEnv (primitive scheme over mjx_envs.PegInHole) a run of `cfg` trains on."""
    import mjx_envs as envs
    from mjx_envs import wrappers
    env = envs.load(cfg.task, observation="pixels", image_size=cfg.image_size, camera_mount=cfg.camera_mount,
                    max_episode_steps=cfg.max_episode_steps, force_penalty=cfg.force_penalty,
                    reach_orientation_scale=cfg.reach_orientation_scale,
                    complete_dist=1e-3 * cfg.complete_dist_mm,
                    domain_randomization=domain_randomization(cfg))
    return wrappers.SchemeEnv(env, make_scheme(cfg))


def build(cfg: RunConfig) -> Built:
    """Env, agent and the (not yet compiled) jitted functions; memoised on the static config."""
    key = cfg.static_key()
    if key in _BUILT:
        return _BUILT[key]
    from mjx_envs import env as env_lib
    senv = make_env(cfg)
    scheme = senv.scheme
    reset, auto_reset, eval_reset = senv.reset, senv.auto_reset, None
    if cfg.domain_randomization:      # training resets at the curriculum's strength
        reset = lambda rng, frames: senv.reset(rng, dr_strength(cfg, frames))               # noqa: E731
        auto_reset = lambda st, frames: senv.auto_reset(st, dr_strength(cfg, frames))     # noqa: E731
        eval_reset = senv.reset       # clean eval: the default scene, no "dr_*" state
    if cfg.eval_domain_randomization:
        eval_reset = lambda rng: senv.reset(rng, 1.0)                                     # noqa: E731
    scene_frame = None
    if cfg.videos:
        size = SCENE_VIDEO_SIZE
        scene_frame = lambda st: senv.env.render_one(st.env, camera="scene", size=size)   # noqa: E731
    fns = train_lib.EnvFns(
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
        blowup=lambda st: st.env.metrics["blowup"], video_frame=scene_frame)
    spec = make_spec(cfg, scheme)
    fpd = scheme.env_steps_per_decision
    tcfg = train_lib.TrainConfig(num_envs=cfg.num_envs, num_seeds=cfg.num_seeds,
                                 chunk_iters=chunk_iters(cfg, fpd), utd=cfg.utd,
                                 warmup_frames=cfg.warmup_frames, capacity_per_env=_capacity(cfg, scheme),
                                 eval_episodes=cfg.eval_episodes,
                                 terminal_on_success=cfg.terminal_on_success,
                                 seed_updates=cfg.seed_updates)
    agent = agent_module(cfg)
    shardings = None
    if len(jax.devices()) > 1:
        mesh = jax.sharding.Mesh(np.array(jax.devices()), ("d",))
        init0, _, _ = train_lib.make_train(fns, agent, spec, tcfg)
        shardings = train_lib.state_shardings(jax.eval_shape(init0, train_lib.seed_keys(0, cfg.num_seeds)), mesh)
    init, run_chunk, evaluate = train_lib.make_train(fns, agent, spec, tcfg, shardings)
    init = jax.jit(init, out_shardings=shardings) if shardings is not None else jax.jit(init)
    built = Built(senv, fns, spec, tcfg, init, run_chunk, evaluate, shardings,
                  tcfg.chunk_iters * cfg.num_envs * fpd)
    _BUILT[key] = built
    return built


def precompile(b: Built, cfg: RunConfig, log: Callable[[str], None] | None = None) -> None:
    """Compile init, evaluate and run_chunk at the same time, in threads.

    The three are independent given the state's shapes (jax.eval_shape), and
    each carries the MJX physics and the renderer; compiled one after the other
    they were most of a run's start-up. Tracing stays serial (Python), the XLA
    compiles overlap. Single-device only (sharded programs compile lazily);
    S2P_JAX_SERIAL_COMPILE=1 turns it off. Memoised in `b.compiled`. `log` (default:
    stderr) gets the compile notice: what the silent minutes are, then how long they took.
    """
    if b.compiled or b.shardings is not None or os.environ.get("S2P_JAX_SERIAL_COMPILE") == "1":
        return
    from concurrent.futures import ThreadPoolExecutor
    log = _log if log is None else log
    t0 = time.time()
    guess = _COLD_COMPILE["cpu" if jax.default_backend() == "cpu" else "gpu"]
    log(f"tracing and compiling the training programs (init, evaluate, run_chunk): {guess} on a "
        f"first run; cached in {compile_cache.cache_dir()}, a rerun of this config loads them in seconds")
    keys = train_lib.seed_keys(cfg.seed, cfg.num_seeds)
    state = jax.eval_shape(b.init, keys)
    eval_keys = jax.eval_shape(lambda: train_lib.eval_keys(cfg.seed, cfg.num_seeds, 0))
    lower = {"init": lambda: b.init.lower(keys), "evaluate": lambda: b.evaluate.lower(state.seeds.agent, eval_keys),
             "run_chunk": lambda: b.run_chunk.lower(state)}
    lowered, traced = {}, {}
    for name, fn in lower.items():
        t = time.time()
        lowered[name] = fn()
        traced[name] = time.time() - t
    with ThreadPoolExecutor(len(lowered)) as pool:
        futures = {k: pool.submit(_timed_compile, low) for k, low in lowered.items()}
        _report_compile(futures, t0, log)
        done = {k: f.result() for k, f in futures.items()}
    b.compiled.update({k: exe for k, (exe, _) in done.items()})
    log("  per program, trace / compile s (compiles overlap): " + ", ".join(
        f"{k} {traced[k]:.1f} / {done[k][1]:.1f}" for k in lowered))


def _timed_compile(lowered):
    """(executable, seconds) of one XLA compile: which program dominates a cold start."""
    t = time.time()
    return lowered.compile(), time.time() - t


# Cold compile of the three programs, measured: the README's CPU command on 2 cores
# (docs/benchmarks.md, "The README's CPU command, cold") and the paper's config on an H100.
_COLD_COMPILE = {"cpu": "about 3 minutes on 2 CPU cores", "gpu": "about 2 minutes"}


def _report_compile(futures, t0: float, log: Callable[[str], None], every: float = 30.0) -> None:
    """A line every `every` s until the compiles are done, then their time since `t0`
    (stderr by default, so metrics on stdout stay clean): the silent minutes are visibly the compile."""
    import concurrent.futures as cf
    log(f"  traced in {time.time() - t0:.0f} s; compiling")
    pending = set(futures.values())
    while pending:
        _, pending = cf.wait(pending, timeout=every)
        if pending:
            log(f"  still compiling ({time.time() - t0:.0f} s)")
    log(f"compiled in {time.time() - t0:.0f} s")


# ------------------------------------------------------------------ outputs

# chunk metrics written above in their own form; every other key of run_chunk's
# metrics is the agent's (critic_loss, ..., S2P-SAC's alpha_0, MAPLE's alpha_s, ...)
CHUNK_KEYS = frozenset({"train_return", "train_success", "train_episodes", "env_frames",
                        "train_reward", "updates", "train_blowups", "nonfinite_updates"})
# train's default max_nonfinite_chunks (experiments.run --max_nonfinite_chunks)
MAX_NONFINITE_CHUNKS = 3


def nonfinite_streaks(streaks: list[int], updates, nonfinite) -> list[int]:
    """Per seed, consecutive chunks (up to this one) whose every update had non-finite metrics."""
    return [k + 1 if int(u) > 0 and int(b) >= int(u) else 0 for k, u, b in zip(streaks, updates, nonfinite)]


def _due(every: int, frames: int, prev: int) -> bool:
    return frames // every > prev // every


def _scalar(x):
    x = float(x)
    return None if not math.isfinite(x) else round(x, 6)


# TensorBoard writers, tried in order: tensorboardX is the `.[tb]` extra (numpy and protobuf
# only); torch's serves where torch and tensorboard are installed anyway.
TB_MODULES = ("tensorboardX", "torch.utils.tensorboard")


def tb_writer(path: str, log: Callable[[str], None] | None = None):
    """A SummaryWriter from the first of TB_MODULES that is installed, else None (TensorBoard is
    optional: metrics.jsonl has every scalar). One installed but failing is logged, not fatal."""
    for mod in TB_MODULES:
        try:
            return importlib.import_module(mod).SummaryWriter(path)
        except ModuleNotFoundError as e:
            if e.name == mod.split(".")[0]:
                continue                   # not installed
            why = e
        except Exception as e:             # e.g. a protobuf it cannot use
            why = e
        (log or _log)(f"warning: {mod} is installed but its SummaryWriter failed "
                      f"({type(why).__name__}: {' '.join(str(why).split())[:160]}); no tb/ from it")
    return None


def tb_scalars(tb, lines: list[dict]) -> None:
    """Every float of each metrics line as the scalar `seed<seed>/<key>` at step `frames`."""
    for line in lines:
        for k, v in line.items():
            if isinstance(v, float):
                tb.add_scalar(f"seed{line['seed']}/{k}", v, line["frames"])


def write_gif(path: str, frames: np.ndarray, scale: int = 1, ms: int = 80) -> None:
    """uint8 (T, H, W, 3) -> animated GIF (pillow)."""
    from PIL import Image
    imgs = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST)
            for f in np.asarray(frames, np.uint8)]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=ms, loop=0)


def read_metrics(run_dir: str) -> list[dict]:
    """The lines of run_dir/metrics.jsonl (a truncated last line, from a kill mid-write, is skipped)."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    out = []
    with open(path) as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except ValueError:
                break
    return out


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


def _write_json_atomic(path: str, obj) -> None:
    """Write then rename: a kill leaves the old file or the new one, never half of one."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, default=str)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


# ------------------------------------------------------------------ run directories

LOCK_NAME = ".lock"


class RunDirLock:
    """An exclusive flock on run_dir/.lock for as long as a run uses the directory.

    The kernel drops it when the process dies (kill -9 included), so a stale
    lock file never blocks a resume; a live holder makes a second run on the
    directory fail at once with a one-line error, before anything compiles.
    """

    def __init__(self, run_dir: str):
        self.run_dir = run_dir
        self.path = os.path.join(run_dir, LOCK_NAME)
        self._fh = None

    def __enter__(self):
        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise validate.UsageError(f"--logdir={self.run_dir} is in use by another run (pid {holder}); "
                                      f"wait for it to end or stop it") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._fh = fh
        return self

    def __exit__(self, *exc):
        if self._fh is not None:
            fcntl.flock(self._fh, fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None


def is_empty_run_dir(run_dir: str) -> bool:
    """True if run_dir is missing or holds nothing but a lock file."""
    return not os.path.isdir(run_dir) or not (set(os.listdir(run_dir)) - {LOCK_NAME})


class _Stop:
    """SIGINT/SIGTERM set a flag; the run checkpoints after the running chunk and exits.

    Installed before the compile, so a Ctrl-C or a SIGTERM while compiling stops
    the run at the next boundary (after the compile, after checkpoint 0)
    instead of killing it between config.json and checkpoint 0.
    """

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


def _checkpoint_steps(ckpt_dir: str) -> list[int]:
    if not os.path.isdir(ckpt_dir):
        return []
    return sorted(int(s) for s in os.listdir(ckpt_dir) if s.isdigit())


def _restore_newest(b: Built, cfg: RunConfig, ckpt_dir: str, log: Callable[[str], None]):
    """(state, meta) of the newest checkpoint that restores; unreadable newer ones are moved
    to run_dir/unreadable_checkpoints/ (orbax only saves steps above its latest). None if
    there is no checkpoint; UsageError if none restores (nothing moved then)."""
    steps = _checkpoint_steps(ckpt_dir)
    if not steps:
        return None
    abstract = jax.eval_shape(b.init, train_lib.seed_keys(cfg.seed, cfg.num_seeds))
    if b.shardings is not None:
        abstract = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                abstract, b.shardings)
    errors = []
    ckpt = ckpt_lib.Checkpointer(ckpt_dir, create=False)
    try:
        for step in reversed(steps):
            try:
                state, meta = ckpt.restore(abstract, step)
                int(meta["chunk"]), int(meta["metrics_lines"])
                break
            except (ckpt_lib.CheckpointError, KeyError, TypeError, ValueError) as e:
                errors.append(str(e))
        else:
            raise validate.UsageError(f"--resume: no checkpoint in {ckpt_dir} restores: {'; '.join(errors)}")
    finally:
        ckpt.close()
    bad = [s for s in steps if s > step]
    if bad:
        aside = os.path.join(os.path.dirname(ckpt_dir), "unreadable_checkpoints")
        os.makedirs(aside, exist_ok=True)
        for s in bad:
            dest = os.path.join(aside, f"{s}_{int(time.time())}")
            shutil.move(os.path.join(ckpt_dir, str(s)), dest)
        log(f"resume: {errors[0]}; resuming from checkpoint {step} (the unreadable one is kept in {aside})")
    return state, meta


def checkpoint_meta(run_dir: str) -> dict | None:
    """The JSON metadata of run_dir's newest checkpoint (chunk, metrics_lines, frames), or None.

    Reads one small file: how `--resume` tells a finished run without compiling.
    """
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    for step in reversed(_checkpoint_steps(ckpt_dir)):
        ckpt = ckpt_lib.Checkpointer(ckpt_dir, create=False)
        try:
            return ckpt.read_meta(step)
        except ckpt_lib.CheckpointError:
            continue
        finally:
            ckpt.close()
    return None


# ------------------------------------------------------------------ train

@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What a call of `train` leaves: the run directory and its metrics.jsonl lines."""

    run_dir: str
    metrics: list           # one dict per seed per chunk (all of metrics.jsonl, earlier calls included)
    chunks_done: int
    total_chunks: int
    signal: int | None = None   # SIGINT / SIGTERM that stopped this call, if one did
    # seeds whose losses were NaN/inf in every update of max_nonfinite_chunks consecutive
    # chunks: this call stopped there, checkpointed (a resume continues the run)
    diverged: tuple = ()

    @property
    def complete(self) -> bool:
        return self.chunks_done >= self.total_chunks

    def per_seed(self, key: str = "eval_success") -> dict[int, tuple[list, list]]:
        """{seed: (frames, values)} of the lines where `key` is set (e.g. the evaluations)."""
        out: dict[int, tuple[list, list]] = {}
        for x in self.metrics:
            if x.get(key) is not None:
                f, v = out.setdefault(x["seed"], ([], []))
                f.append(x["frames"])
                v.append(x[key])
        return out


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def train(cfg: RunConfig, progress: Callable[[dict], None] | None = None, *, resume: bool = False,
          stop_after_chunks: int | None = None, max_nonfinite_chunks: int = MAX_NONFINITE_CHUNKS,
          preset_source: str = "explicit", log: Callable[[str], None] = _log) -> TrainResult:
    """Train (or resume) the run of `cfg` in cfg.logdir; returns its metrics.

    progress(info) is called after the first evaluation and after every chunk
    with info = {"chunk", "total_chunks", "frames", "total_frames", "fps",
    "lines"} ("lines": this chunk's metrics.jsonl lines, one per seed).
    resume=True continues cfg.logdir from its newest checkpoint that restores
    (its config.json must equal `cfg`; `load_config(logdir)` gives it), or
    restarts it from chunk 0 if it was stopped before checkpoint 0; a finished
    run returns at once. SIGINT / SIGTERM stop after the running chunk with a
    checkpoint (result.signal set). So does a seed whose losses were NaN/inf in
    every update of `max_nonfinite_chunks` consecutive chunks (result.diverged;
    0 = never): such a run does not recover, its budget would be spent on NaNs.
    stop_after_chunks stops (checkpointed) after that many chunks of this call.
    Bad input: validate.UsageError, one line.
    """
    t_start = time.time()
    compile_cache.enable()   # a repeated config (resume, another seed) loads its programs
    if stop_after_chunks is not None:
        validate.positive_int("stop_after_chunks", stop_after_chunks)
    validate.nonnegative_int("max_nonfinite_chunks", max_nonfinite_chunks)
    validate_config(cfg)
    run_dir = cfg.logdir
    if not run_dir:
        raise validate.UsageError("RunConfig.logdir is empty; give the run a directory")
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    metrics_path = os.path.join(run_dir, "metrics.jsonl")
    fpd = make_scheme(cfg).env_steps_per_decision
    n_chunks = total_chunks(cfg, fpd)

    if resume:
        saved = load_config(run_dir)
        diff = [k for k in FIELDS if k != "logdir" and _jsonable(getattr(saved, k)) != _jsonable(getattr(cfg, k))]
        if diff:
            raise validate.UsageError(f"--{diff[0]}={getattr(cfg, diff[0])!r} differs from the run's "
                                      f"{getattr(saved, diff[0])!r} ({run_dir}/config.json); drop it to resume")
    elif not is_empty_run_dir(run_dir):
        raise validate.UsageError(f"--logdir={run_dir} exists and is not empty; pass --resume to continue "
                                  f"it or choose another --logdir")
    validate.writable_dir("logdir", run_dir, must_exist=resume)
    os.makedirs(run_dir, exist_ok=True)
    with RunDirLock(run_dir), _Stop() as stop:
        if resume:
            meta = checkpoint_meta(run_dir)
            if meta is not None and int(meta.get("chunk", -1)) >= n_chunks:
                log(f"--resume: the run in {run_dir} is complete ({int(meta['chunk'])} of {n_chunks} chunks); "
                    f"nothing to do")
                return TrainResult(run_dir, read_metrics(run_dir), int(meta["chunk"]), n_chunks)
        elif not is_empty_run_dir(run_dir):   # another process got here first
            raise validate.UsageError(f"--logdir={run_dir} exists and is not empty; pass --resume to continue "
                                      f"it or choose another --logdir")
        b = build(cfg)
        resolved = {"run": dataclasses.asdict(cfg),
                    "derived": {"chunk_iters": b.train_config.chunk_iters, "frames_per_chunk": b.frames_per_chunk,
                                "total_chunks": n_chunks, "total_frames": n_chunks * b.frames_per_chunk,
                                "capacity_per_env": b.train_config.capacity_per_env,
                                "warmup_iters": train_lib.warmup_iters(b.env_fns, b.spec, b.train_config),
                                "updates_per_iter": b.train_config.updates_per_iter,
                                "frames_per_decision": fpd,
                                "decisions_per_episode": b.env_fns.decisions_per_episode,
                                "scheme": b.env.scheme.name, "action_dims": list(b.env_fns.action_dims),
                                "replay_bytes": replay_lib.buffer_bytes(b.spec.replay_config(
                                    cfg.num_envs, b.train_config.capacity_per_env)) * cfg.num_seeds,
                                "devices": [str(d) for d in jax.devices()],
                                "preset_source": preset_source},
                    "agent": dataclasses.asdict(b.spec.config)}
        dr = domain_randomization(cfg)
        if dr is not None:
            resolved["domain_randomization"] = dataclasses.asdict(dr)
        tb = tb_writer(os.path.join(run_dir, "tb"), log)
        resolved["derived"]["tensorboard"] = "tb/" if tb is not None else "unavailable (pip install '.[tb]')"
        if not resume:
            # before the compile: from here on the directory is a run that --resume continues
            _write_json_atomic(os.path.join(run_dir, "config.json"), resolved)
        seeds = [cfg.seed + i for i in range(cfg.num_seeds)]

        def stopped_early(where: str) -> TrainResult:
            log(f"stopped by signal {stop.signum} {where}; resume with --resume --logdir={run_dir}")
            return TrainResult(run_dir, read_metrics(run_dir), 0, n_chunks, stop.signum)

        precompile(b, cfg, log)
        if stop.signum is not None:
            return stopped_early("during the compile")

        restored = None
        if resume:
            restored = _restore_newest(b, cfg, ckpt_dir, log)
            if restored is None:
                lines = read_metrics(run_dir)
                if any(x.get("chunk", 0) for x in lines):
                    raise validate.UsageError(f"--resume: no checkpoint in {ckpt_dir}, but {metrics_path} has "
                                              f"lines past chunk 0; the run cannot continue")
                log(f"resume: {run_dir} has no checkpoint (stopped before checkpoint 0); starting it from chunk 0")
        if restored is not None:
            state, meta = restored
            chunk, n_lines = int(meta["chunk"]), int(meta["metrics_lines"])
            try:
                _truncate_lines(metrics_path, n_lines)
            except ckpt_lib.CheckpointError as e:
                raise validate.UsageError(f"--resume: {e}") from None
        else:
            if os.path.exists(metrics_path):
                os.remove(metrics_path)
            state, chunk, n_lines = b.fn("init")(train_lib.seed_keys(cfg.seed, cfg.num_seeds)), 0, 0
        ckpt = ckpt_lib.Checkpointer(ckpt_dir)
        state = train_lib.place(state, b.shardings)

        def evaluate(c: int) -> dict:
            m, video = b.fn("evaluate")(state.seeds.agent, train_lib.eval_keys(cfg.seed, cfg.num_seeds, c))
            m = jax.tree.map(np.asarray, m)
            frames = c * b.frames_per_chunk
            vid_every = max(1, cfg.frames // max(cfg.videos - 1, 1))
            if cfg.videos and (c == 0 or c == n_chunks or _due(vid_every, frames, frames - b.frames_per_chunk)):
                wrist, scene = video if isinstance(video, tuple) else (video, None)
                os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
                write_gif(os.path.join(run_dir, "videos", f"eval_{frames:08d}_seed{seeds[0]}.gif"),
                          np.asarray(wrist[0]), scale=max(1, 96 // cfg.image_size))
                if scene is not None:     # the same episode from the fixed scene camera, at the same pace
                    per_decision = max(1, (wrist.shape[1] - 1) // max(1, scene.shape[1] - 1))
                    write_gif(os.path.join(run_dir, "videos", f"3rd_person_{frames:08d}_seed{seeds[0]}.gif"),
                              np.asarray(scene[0]), scale=max(1, 128 // SCENE_VIDEO_SIZE), ms=80 * per_decision)
            return m

        def write(lines: list[dict]) -> None:
            nonlocal n_lines
            with open(metrics_path, "a") as fh:
                for line in lines:
                    fh.write(json.dumps(line) + "\n")
            n_lines += len(lines)
            if tb is not None:
                tb_scalars(tb, lines)

        def save(c: int) -> None:
            ckpt.save(c, state, {"chunk": c, "metrics_lines": n_lines, "frames": c * b.frames_per_chunk})

        def report(c: int, lines: list[dict], fps) -> None:
            if progress is not None:
                progress({"chunk": c, "total_chunks": n_chunks, "frames": c * b.frames_per_chunk,
                          "total_frames": n_chunks * b.frames_per_chunk, "fps": fps, "lines": lines})

        try:
            if restored is None:       # a fresh start (a restored checkpoint 0 has its eval lines)
                m = evaluate(0)
                lines = [{"frames": 0, "env_frames": 0, "seed": s, "chunk": 0, "train_return": None,
                          "eval_success": _scalar(m["eval_success"][i]), "eval_return": _scalar(m["eval_return"][i]),
                          **{k: _scalar(v[i]) for k, v in m.items() if k not in ("eval_success", "eval_return")},
                          "fps": None, "wall_seconds": round(time.time() - t_start, 1)}
                         for i, s in enumerate(seeds)]
                write(lines)
                save(0)
                report(0, lines, None)
            done_here = 0
            streaks, diverged = [0] * len(seeds), ()
            while chunk < n_chunks and stop.signum is None:
                t0 = time.time()
                state, m = b.fn("run_chunk")(state)
                m = jax.tree.map(np.asarray, m)          # waits for the chunk
                dt = time.time() - t0
                chunk += 1
                done_here += 1
                frames = chunk * b.frames_per_chunk
                fps = b.frames_per_chunk * cfg.num_seeds / dt
                due_eval = chunk == n_chunks or _due(cfg.eval_every, frames, frames - b.frames_per_chunk)
                ev = evaluate(chunk) if due_eval else None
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
                diverged = tuple(s for s, k in zip(seeds, streaks)
                                 if max_nonfinite_chunks and k >= max_nonfinite_chunks)
                stopping = stop.signum is not None or bool(diverged) or (stop_after_chunks is not None
                                                                         and done_here >= stop_after_chunks)
                if chunk == n_chunks or stopping or _due(cfg.checkpoint_every, frames, frames - b.frames_per_chunk):
                    save(chunk)
                report(chunk, lines, fps)
                if stopping:
                    break
        finally:
            ckpt.close()
            if tb is not None:
                tb.close()
    if stop.signum is not None:
        if chunk < n_chunks:
            log(f"stopped by signal {stop.signum} after chunk {chunk}; resume with "
                f"--resume --logdir={run_dir}")
        else:   # it came during the last chunk: nothing is left to resume
            log(f"signal {stop.signum} came during the last chunk; the run is complete ({chunk} chunks)")
    return TrainResult(run_dir, read_metrics(run_dir), chunk, n_chunks, stop.signum,
                       diverged if chunk < n_chunks else ())


def resume(logdir: str, progress: Callable[[dict], None] | None = None, **kwargs) -> TrainResult:
    """Continue the run in `logdir` (its config.json rules)."""
    return train(load_config(logdir), progress, resume=True, **kwargs)
