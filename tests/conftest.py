"""Shared test set-up: XLA CPU flag, persistent compilation cache, markers.

Other test modules may append fixtures below; keep this header first.
"""
import mjx_envs  # noqa: F401  (sets XLA_FLAGS before jax is imported)

import os

import jax

# Compiles dominate CPU test time; a persistent cache makes re-runs fast.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("S2P_JAX_CACHE", os.path.expanduser("~/.cache/s2p_jax/xla")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long tests, deselect with -m 'not slow'")
