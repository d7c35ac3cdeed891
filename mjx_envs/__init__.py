"""Peg-in-hole environments on MJX: scene, OSC, renderer, env, wrappers.

Importing this package sets the XLA CPU flag MJX needs (see `xla_flags`);
jax and MuJoCo load only when an env is made (`load`).
"""
from mjx_envs import xla_flags  # noqa: F401  (must run before jax is imported)


def load(task: str, **overrides):
    """`mjx_envs.env.load`: the PegInHole env of `task`, EnvConfig / RewardConfig overrides."""
    from mjx_envs import env
    return env.load(task, **overrides)
