"""Peg-in-hole environments on MJX: scene, OSC, renderer, env, wrappers.

Importing this package sets the XLA CPU flag MJX needs (see `_xla_flags`).
"""
from mjx_envs import _xla_flags  # noqa: F401  (must run before jax is imported)
