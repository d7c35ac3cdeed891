"""Shared test set-up: XLA CPU flag, persistent compilation cache, markers.

Other test modules may append fixtures below; keep this header first.
"""
import os

# MuJoCo's reference renderer runs headless on OSMesa, as in tools/test.sh; without this a bare
# `pytest` picks GLFW, which aborts the whole process (not a test) on a machine with no display.
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import mjx_envs  # noqa: E402,F401  (sets XLA_FLAGS before jax is imported)

from experiments import compile_cache

# Compiles dominate CPU test time; a persistent cache makes re-runs fast.
compile_cache.enable()


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long tests, deselect with -m 'not slow'")
