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

The config is experiments.config's tree (RunConfig, presets, config.json);
the run directory's files are experiments.rundir's (config.json written
atomically before anything compiles, metrics.jsonl, videos/ with the wrist-camera
and third-person GIFs of one eval episode, checkpoints/, tb/, .lock); both are
re-exported here. A run directory is always either resumable or restartable:
`train(..., resume=True)` continues from the newest checkpoint that restores,
and restarts from chunk 0 when the run was stopped before its first
checkpoint. See docs/training.md.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import dataclasses
import json
import math
import os
import shutil
import signal
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments import compile_cache, validate
from experiments import config as config_lib
from experiments.config import (FIELDS, STDDEV_SCHEDULE_UNITS, RunConfig, from_json, load_config,  # noqa: F401
                                resolve_seed_updates, saved_run_defaults)
from experiments.methods import METHODS, PLANNED_METHODS, Method  # noqa: F401
# the run directory's files, as experiments.training has always exposed them
from experiments.rundir import (LOCK_NAME, TB_MODULES, RunDirLock, checkpoint_meta, checkpoint_steps,  # noqa: F401
                                is_empty_run_dir, read_metrics, stderr_log, tb_scalars, tb_writer,
                                truncate_lines, write_gif, write_json_atomic)
from s2p_jax import checkpoint as ckpt_lib
from s2p_jax import replay as replay_lib
from s2p_jax import train as train_lib
from s2p_jax.agents.base import AgentModule
from s2p_jax.agents.drqv2_core import DrQV2Config


# ------------------------------------------------------------------ config

def config(preset: str = "smoke", **overrides) -> RunConfig:
    """The validated RunConfig of `preset` with `overrides`: experiments.config field names,
    bare (`frames=...`), dotted (`**{"train.frames": ...}`) or nested (`train={"frames": ...}`).

    `logdir` defaults to runs/<preset>_<task>_<method>_s<seed>. Raises
    validate.UsageError (one line) on a bad value.
    """
    cfg = config_lib.make(preset, overrides)
    validate_config(cfg)
    return cfg


def validate_config(cfg: RunConfig) -> None:
    """One-line UsageError for any value that cannot run, before anything compiles: each
    field's check (experiments.config), then what the devices, scheme and memory allow."""
    config_lib.check_fields(cfg)
    ndev = len(jax.devices())
    validate.num_envs(cfg.train.num_envs, 1 if ndev == 1 or cfg.num_seeds % ndev == 0 else ndev, "train.num_envs")
    if cfg.train.seed_updates == "map" and ndev > 1:
        raise validate.UsageError(f"--train.seed_updates=map runs seeds one after another on one device; "
                                  f"with {ndev} devices use vmap (seeds are sharded across them)")
    scheme = make_scheme(cfg)
    if cfg.env.max_episode_steps % scheme.env_steps_per_decision:
        raise validate.UsageError(f"--env.max_episode_steps={cfg.env.max_episode_steps} is not a multiple of "
                                  f"the {scheme.env_steps_per_decision} env steps of a {scheme.name} decision")
    # replay memory, per device
    spec = make_spec(cfg, scheme)
    num_envs, num_seeds = cfg.train.num_envs, cfg.num_seeds
    try:
        if jax.default_backend() == "cpu":     # CPU devices share the host's memory: all seeds' buffers
            replay_lib.check_fits(spec.replay_config(num_envs * num_seeds, _capacity(cfg, scheme)),
                                  available=validate.host_memory_available())
        else:
            replay_lib.check_fits(spec.replay_config(max(1, num_envs * num_seeds // ndev), _capacity(cfg, scheme)))
    except MemoryError as e:
        raise validate.UsageError(str(e)) from None


# ------------------------------------------------------------------ build

def make_scheme(cfg: RunConfig):
    """The mjx_envs.wrappers primitive scheme of the config's method (and force penalty)."""
    from mjx_envs import wrappers
    m = METHODS[cfg.method]
    return wrappers.make_scheme(m.force_scheme if cfg.reward.force_penalty else m.scheme,
                                action_repeat=cfg.env.action_repeat)


def shared_fields(lib_config: type, *groups) -> dict:
    """The fields of the config groups that `lib_config` (a library's config dataclass) has too:
    how a group's values reach DrQV2Config / TrainConfig without restating them."""
    names = {f.name for f in dataclasses.fields(lib_config)}
    return {k: v for g in groups for k, v in dataclasses.asdict(g).items() if k in names}


def agent_config(cfg: RunConfig):
    """The agent's DrQV2Config: the agent group's fields it has (lr, batch_size, networks, ...).
    The agents count agent steps; --agent.stddev_schedule_unit=frames gives the schedule's
    30000 in env frames as its duration in agent steps (30000 / frames per decision)."""
    init, final, duration = DrQV2Config.stddev_schedule
    if cfg.agent.stddev_schedule_unit == "frames":
        duration = duration / make_scheme(cfg).env_steps_per_decision
    return DrQV2Config(stddev_schedule=(init, final, duration), **shared_fields(DrQV2Config, cfg.agent))


def make_spec(cfg: RunConfig, scheme):
    """The agent's spec (obs shape, per-stream action dims, agent config) for `scheme`."""
    obs_shape = (scheme.frame_stack, cfg.env.image_size, cfg.env.image_size, 3)
    return METHODS[cfg.method].make_spec(obs_shape, scheme.action_dims, agent_config(cfg))


def agent_module(cfg: RunConfig) -> AgentModule:
    """The agent module of the config's method."""
    return METHODS[cfg.method].agent


def chunk_iters(cfg: RunConfig, frames_per_decision: int) -> int:
    return max(1, cfg.train.log_every // (cfg.train.num_envs * frames_per_decision))


def total_chunks(cfg: RunConfig, frames_per_decision: int | None = None) -> int:
    fpd = make_scheme(cfg).env_steps_per_decision if frames_per_decision is None else frames_per_decision
    per_chunk = chunk_iters(cfg, fpd) * cfg.train.num_envs * fpd
    return math.ceil(cfg.train.frames / per_chunk)


def _capacity(cfg: RunConfig, scheme) -> int:
    fpd = scheme.env_steps_per_decision
    frames = total_chunks(cfg, fpd) * chunk_iters(cfg, fpd) * cfg.train.num_envs * fpd
    return replay_lib.default_capacity_per_env(frames, fpd, cfg.train.num_envs,
                                               cfg.env.max_episode_steps // fpd)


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
    if not (cfg.env.domain_randomization or cfg.env.eval_domain_randomization):
        return None
    from mjx_envs import randomize
    return randomize.DomainRandomization()


def dr_strength(cfg: RunConfig, frames):
    """The curriculum's strength at `frames` nominal training frames (jittable; numpy in, jax out)."""
    from mjx_envs import randomize
    return randomize.curriculum_strength(frames, cfg.env.dr_start_frames, cfg.env.dr_ramp_frames)


def make_env(cfg: RunConfig):
    """The SchemeEnv (primitive scheme over mjx_envs.PegInHole) a run of `cfg` trains on."""
    import mjx_envs as envs
    from mjx_envs import wrappers
    e, r = cfg.env, cfg.reward
    env = envs.load(cfg.task, observation="pixels", image_size=e.image_size, camera_mount=e.camera_mount,
                    clearance=1e-3 * e.clearance_mm, max_episode_steps=e.max_episode_steps,
                    force_penalty=r.force_penalty, reach_orientation_scale=r.reach_orientation_scale,
                    complete_dist=1e-3 * r.complete_dist_mm, domain_randomization=domain_randomization(cfg))
    return wrappers.SchemeEnv(env, make_scheme(cfg))


def build(cfg: RunConfig) -> Built:
    """Env, agent and the (not yet compiled) jitted functions; memoised on the static config."""
    key = (cfg.static_key(), bool(cfg.train.videos))   # videos add the third-person camera to evaluate
    if key in _BUILT:
        return _BUILT[key]
    from mjx_envs import env as env_lib
    senv = make_env(cfg)
    scheme = senv.scheme
    reset, auto_reset, eval_reset = senv.reset, senv.auto_reset, None
    if cfg.env.domain_randomization:      # training resets at the curriculum's strength
        reset = lambda rng, frames: senv.reset(rng, dr_strength(cfg, frames))               # noqa: E731
        auto_reset = lambda st, frames: senv.auto_reset(st, dr_strength(cfg, frames))     # noqa: E731
        eval_reset = senv.reset       # clean eval: the default scene, no "dr_*" state
    if cfg.env.eval_domain_randomization:
        eval_reset = lambda rng: senv.reset(rng, 1.0)                                     # noqa: E731
    scene_frame = None
    if cfg.train.videos:
        size = SCENE_VIDEO_SIZE
        scene_frame = lambda st: senv.env.render_one(st.env, camera="scene", size=size)   # noqa: E731
    fns = train_lib.EnvFns(
        reset=reset, step_stream=lambda st, stream, action: senv.step_stream(st, stream, action),
        auto_reset=auto_reset, success=lambda st: st.env.metrics["success"],
        action_dims=scheme.action_dims, obs_shape=(scheme.frame_stack, cfg.env.image_size, cfg.env.image_size, 3),
        frames_per_decision=scheme.env_steps_per_decision,
        decisions_per_episode=senv.decisions_per_episode,
        step_any=senv.step_any if senv.uniform else None,
        diagnostics=lambda st: {"stage": st.env.metrics["stage"].astype(jnp.float32),
                                "tip_to_hole_mm": 1e3 * st.env.metrics["ds1"],
                                "tip_to_bottom_mm": 1e3 * st.env.metrics["ds2"],
                                "lateral_mm": 1e3 * st.env.metrics["lateral"],
                                "orientation_err_deg": jnp.degrees(st.env.metrics["orientation_error"])},
        stage_names=env_lib.STAGES,
        reset_takes_frames=cfg.env.domain_randomization, eval_reset=eval_reset,
        blowup=lambda st: st.env.metrics["blowup"], video_frame=scene_frame)
    spec = make_spec(cfg, scheme)
    fpd = scheme.env_steps_per_decision
    tcfg = train_lib.TrainConfig(num_seeds=cfg.num_seeds, chunk_iters=chunk_iters(cfg, fpd),
                                 capacity_per_env=_capacity(cfg, scheme),
                                 **shared_fields(train_lib.TrainConfig, cfg.agent, cfg.train))
    agent = agent_module(cfg)
    shardings = None
    if len(jax.devices()) > 1:
        mesh = jax.sharding.Mesh(np.array(jax.devices()), ("d",))
        init0, _, _ = train_lib.make_train(fns, agent, spec, tcfg)
        shardings = train_lib.state_shardings(jax.eval_shape(init0, train_lib.seed_keys(0, cfg.num_seeds)), mesh)
    init, run_chunk, evaluate = train_lib.make_train(fns, agent, spec, tcfg, shardings)
    init = jax.jit(init, out_shardings=shardings) if shardings is not None else jax.jit(init)
    built = Built(senv, fns, spec, tcfg, init, run_chunk, evaluate, shardings,
                  tcfg.chunk_iters * cfg.train.num_envs * fpd)
    _BUILT[key] = built
    return built


def lowerings(b: Built, cfg: RunConfig) -> dict[str, Callable]:
    """name -> a function tracing that program (init, evaluate, run_chunk) to its jax Lowered,
    at the run's shapes (jax.eval_shape: nothing runs)."""
    keys = train_lib.seed_keys(cfg.seed, cfg.num_seeds)
    state = jax.eval_shape(b.init, keys)
    eval_keys = jax.eval_shape(lambda: train_lib.eval_keys(cfg.seed, cfg.num_seeds, 0))
    return {"init": lambda: b.init.lower(keys), "evaluate": lambda: b.evaluate.lower(state.seeds.agent, eval_keys),
            "run_chunk": lambda: b.run_chunk.lower(state)}


def precompile(b: Built, cfg: RunConfig, log: Callable[[str], None] | None = None) -> None:
    """Compile init, evaluate and run_chunk at the same time, in threads.

    The three are independent given the state's shapes (jax.eval_shape), and
    each carries the MJX physics and the renderer; compiled one after the other
    they were most of a run's start-up. Tracing stays serial (Python); each XLA
    compile starts as soon as its program is traced, the longest (run_chunk)
    first, so the later traces overlap it. Single-device only (sharded programs compile lazily);
    S2P_JAX_SERIAL_COMPILE=1 turns it off. Memoised in `b.compiled`. `log` (default:
    stderr) gets the compile notice: what the silent minutes are, then how long they took.
    """
    if b.compiled or b.shardings is not None or os.environ.get("S2P_JAX_SERIAL_COMPILE") == "1":
        return
    from concurrent.futures import ThreadPoolExecutor
    log = stderr_log if log is None else log
    t0 = time.time()
    guess = _COLD_COMPILE["cpu" if jax.default_backend() == "cpu" else "gpu"]
    log(f"tracing and compiling the training programs (init, evaluate, run_chunk): {guess} on a "
        f"first run; cached in {compile_cache.cache_dir()}, a rerun of this config loads them in seconds")
    lower, traced, futures = lowerings(b, cfg), {}, {}
    with ThreadPoolExecutor(len(lower)) as pool:
        for name in sorted(lower, key=lambda k: _COMPILE_ORDER.index(k) if k in _COMPILE_ORDER else len(_COMPILE_ORDER)):
            t = time.time()
            low = lower[name]()
            traced[name] = time.time() - t
            futures[name] = pool.submit(_timed_compile, low)
        _report_compile(futures, t0, log)
        done = {k: f.result() for k, f in futures.items()}
    b.compiled.update({k: exe for k, (exe, _) in done.items()})
    log("  per program, trace / compile s (compiles overlap): " + ", ".join(
        f"{k} {traced[k]:.1f} / {done[k][1]:.1f}" for k in lower))


# Longest compile first (docs/benchmarks.md: run_chunk, then evaluate, then init, on CPU and GPU)
_COMPILE_ORDER = ("run_chunk", "evaluate", "init")


def _timed_compile(lowered):
    """(executable, seconds) of one XLA compile: which program dominates a cold start."""
    t = time.time()
    return lowered.compile(), time.time() - t


# Cold compile of the three programs, measured: the README's CPU command on 2 cores
# (docs/benchmarks.md, "The README's CPU command, cold") and the paper's config on an H100.
_COLD_COMPILE = {"cpu": "1-2 minutes on 2 CPU cores", "gpu": "about 2 minutes"}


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


def _restore_newest(b: Built, cfg: RunConfig, ckpt_dir: str, log: Callable[[str], None]):
    """(state, meta) of the newest checkpoint that restores; unreadable newer ones are moved
    to run_dir/unreadable_checkpoints/ (orbax only saves steps above its latest). None if
    there is no checkpoint; UsageError if none restores (nothing moved then)."""
    steps = checkpoint_steps(ckpt_dir)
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


def train(cfg: RunConfig, progress: Callable[[dict], None] | None = None, *, resume: bool = False,
          stop_after_chunks: int | None = None, max_nonfinite_chunks: int = MAX_NONFINITE_CHUNKS,
          preset_source: str = "explicit", log: Callable[[str], None] = stderr_log) -> TrainResult:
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
        config_lib.check_resume(load_config(run_dir), cfg.leaves(), run_dir)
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
        resolved = {"run": config_lib.to_json(cfg),
                    "derived": {"chunk_iters": b.train_config.chunk_iters, "frames_per_chunk": b.frames_per_chunk,
                                "total_chunks": n_chunks, "total_frames": n_chunks * b.frames_per_chunk,
                                "capacity_per_env": b.train_config.capacity_per_env,
                                "warmup_iters": train_lib.warmup_iters(b.env_fns, b.spec, b.train_config),
                                "updates_per_iter": b.train_config.updates_per_iter,
                                "frames_per_decision": fpd,
                                "decisions_per_episode": b.env_fns.decisions_per_episode,
                                "scheme": b.env.scheme.name, "action_dims": list(b.env_fns.action_dims),
                                "replay_bytes": replay_lib.buffer_bytes(b.spec.replay_config(
                                    cfg.train.num_envs, b.train_config.capacity_per_env)) * cfg.num_seeds,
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
            write_json_atomic(os.path.join(run_dir, "config.json"), resolved)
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
                truncate_lines(metrics_path, n_lines)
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
            videos = cfg.train.videos
            vid_every = max(1, cfg.train.frames // max(videos - 1, 1))
            if videos and (c == 0 or c == n_chunks or _due(vid_every, frames, frames - b.frames_per_chunk)):
                wrist, scene = video if isinstance(video, tuple) else (video, None)
                os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
                write_gif(os.path.join(run_dir, "videos", f"eval_{frames:08d}_seed{seeds[0]}.gif"),
                          np.asarray(wrist[0]), scale=max(1, 96 // cfg.env.image_size))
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
                due_eval = chunk == n_chunks or _due(cfg.train.eval_every, frames, frames - b.frames_per_chunk)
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
                               if cfg.env.domain_randomization else {}),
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
                if chunk == n_chunks or stopping or _due(cfg.train.checkpoint_every, frames, frames - b.frames_per_chunk):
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
