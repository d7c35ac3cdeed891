"""Shared test set-up: XLA CPU flag, persistent compilation cache, markers.

Other test modules may append fixtures below; keep this header first.
"""
import mjx_envs  # noqa: F401  (sets XLA_FLAGS before jax is imported)

from experiments import compile_cache

# Compiles dominate CPU test time; a persistent cache makes re-runs fast.
compile_cache.enable()


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long tests, deselect with -m 'not slow'")
