"""A `Policy` from a run directory (config.json and an orbax checkpoint, read-only), or
an untrained one of a preset.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import json
import os
import types

import jax

from experiments.serve.policy import DEFAULT_MAX_BATCH, Policy
from s2p_jax.checkpoint import CheckpointError


def _read_config(run_dir: str) -> dict:
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        raise CheckpointError(f"{run_dir} is not a run directory (missing config.json)")
    try:
        with open(path) as fh:
            saved = json.load(fh)
        saved["run"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path} is unreadable ({type(e).__name__}: {e})") from None
    return saved


def _run_config(saved: dict, path: str):
    from experiments import training
    try:   # the nested tree, or the flat "run" of older runs (as experiments.training.load_config)
        cfg = training.from_json(saved["run"], saved.get("agent"))
    except (TypeError, AttributeError) as e:
        raise CheckpointError(f"{path} is unreadable ({e})") from None
    if cfg.method not in training.METHODS:
        raise CheckpointError(f"method {cfg.method!r} of {path} cannot be served; supported: "
                              f"{', '.join(training.METHODS)}")
    return cfg


def load_policy(run_dir: str, step: int | None = None, seed_index: int = 0,
                max_batch: int = DEFAULT_MAX_BATCH) -> Policy:
    """The frozen policy of `run_dir`'s checkpoint `step` (latest if None), seed `seed_index`.

    Read-only: nothing in run_dir is created or changed. Raises CheckpointError
    (one line) for a missing run, config or checkpoint, or an unreadable one.
    """
    from experiments import training
    from s2p_jax import checkpoint as ckpt_lib, train
    run_dir = os.path.abspath(run_dir)
    if not os.path.isdir(run_dir):
        raise CheckpointError(f"no run directory {run_dir}")
    saved = _read_config(run_dir)
    cfg = _run_config(saved, os.path.join(run_dir, "config.json"))
    if not 0 <= seed_index < cfg.num_seeds:
        raise ValueError(f"--seed_index={seed_index} not allowed; the run has seeds 0..{cfg.num_seeds - 1} "
                         f"(seed {cfg.seed}..{cfg.seed + cfg.num_seeds - 1})")
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    ckpt = ckpt_lib.Checkpointer(ckpt_dir, create=False)
    try:
        steps = sorted(ckpt.all_steps())
        if not steps:
            raise CheckpointError(f"no checkpoint in {ckpt_dir}")
        if step is not None and step not in steps:
            raise CheckpointError(f"no checkpoint step {step} in {ckpt_dir}; steps: {', '.join(map(str, steps))}")
        step = steps[-1] if step is None else step
        b = training.build(cfg)
        abstract = jax.eval_shape(b.init, train.seed_keys(cfg.seed, cfg.num_seeds))
        try:
            agents, meta = ckpt.restore_part(abstract, lambda s: s.seeds.agent, step)
        except CheckpointError as e:
            others = [s for s in steps if s != step]
            hint = f"; other steps: {', '.join(map(str, others))} (--step)" if others else ""
            raise CheckpointError(f"{e}{hint}") from None
    finally:
        ckpt.close()
    agent_state = jax.tree.map(lambda x: x[seed_index], agents)
    info = {"task": cfg.task, "force_penalty": cfg.force_penalty, "run_dir": run_dir,
            "seed": cfg.seed + seed_index,
            "checkpoint": {"step": int(step), "frames": meta.get("frames"), "steps": steps}}
    module = training.agent_module(cfg)
    return Policy(cfg.method, module, agent_state, b.env, b.env.env.config, info, max_batch=max_batch)


def untrained_policy(method: str = "s2p_drqv2", task: str = "square", preset: str = "default",
                     force_penalty: bool = False, action_repeat: int | None = None, image_size: int | None = None,
                     seed: int = 0, max_batch: int = DEFAULT_MAX_BATCH) -> Policy:
    """A freshly initialised (untrained) policy of `preset`'s network and image size: the
    same program as a trained run of that config, for client plumbing and latency. No
    MJX env is built (the command mapping needs only the scheme and the env config)."""
    from experiments import config, training
    from mjx_envs import env as env_lib, wrappers
    values = dict(method=method, task=task, force_penalty=force_penalty, action_repeat=action_repeat, seed=seed)
    if image_size is not None:
        values["image_size"] = image_size
    if method not in training.METHODS:
        raise ValueError(f"unknown method {method!r}; allowed: {', '.join(training.METHODS)}")
    cfg = config.make(preset, values)
    scheme = training.make_scheme(cfg)
    spec = training.make_spec(cfg, scheme)
    module = training.agent_module(cfg)
    env_config = env_lib.EnvConfig(task=task, observation="pixels", image_size=cfg.image_size,
                                   max_episode_steps=cfg.max_episode_steps)
    scheme_env = wrappers.SchemeEnv(types.SimpleNamespace(config=env_config), scheme)  # commands only
    info = {"task": task, "force_penalty": force_penalty, "run_dir": None, "seed": seed,
            "checkpoint": None, "untrained": True}
    # eager, not jitted: jax.jit(critic init) at the paper's widths hung on a 2-core CPU (jax 0.10.2)
    state = module.init(jax.random.PRNGKey(seed), spec)
    return Policy(method, module, state, scheme_env, env_config, info, max_batch=max_batch)
