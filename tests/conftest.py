"""Shared test set-up: XLA CPU flag, persistent compilation cache, markers.

Other test modules may append fixtures below; keep this header first.
"""
from mjx_envs import xla_flags  # sets XLA_FLAGS before jax is imported

# MuJoCo's reference renderer runs headless on OSMesa; without this a bare `pytest` picks GLFW,
# which aborts the whole process (not a test) on a machine with no display.
xla_flags.set_mujoco_gl_default(headless=True)

from experiments import compile_cache

# Compiles dominate CPU test time; a persistent cache makes re-runs fast.
compile_cache.enable()


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long tests, deselect with -m 'not slow'")
