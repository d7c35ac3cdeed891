"""The persistent XLA compilation cache shared by runs, benchmarks and tests.

Its own module (no jax import at load) so the device helper can read the
path without importing jax.
"""
from __future__ import annotations

import os


def cache_dir() -> str:
    """$S2P_JAX_CACHE, else ~/.cache/s2p_jax/xla."""
    return os.environ.get("S2P_JAX_CACHE", os.path.expanduser("~/.cache/s2p_jax/xla"))


def enable() -> None:
    """Point jax at the cache; programs compiled in >= 1 s are stored and reloaded."""
    import jax
    jax.config.update("jax_compilation_cache_dir", cache_dir())
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
