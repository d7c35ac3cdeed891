"""Set XLA flags before jax is imported.

MJX on CPU is ~500x slower with XLA's fusion emitters (measured: 1.4 s per
step without the flag, 2-4 ms with it), and the slowdown is silent. The flag
only touches the CPU backend, so setting it unconditionally is harmless on GPU.
jaxlib 0.11 no longer knows the flag and aborts on it, so it is set only for
older jaxlib. A test (tests/test_xla_flags.py) checks that it is in force.
"""
import importlib.metadata
import os

_FLAG = "--xla_cpu_use_fusion_emitters=false"


def jaxlib_knows_flag() -> bool:
    try:
        version = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return False
    major, minor = (int(p) for p in version.split(".")[:2])
    return (major, minor) < (0, 11)


def ensure_cpu_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG not in flags and jaxlib_knows_flag():
        os.environ["XLA_FLAGS"] = (flags + " " + _FLAG).strip()


def set_mujoco_gl_default(headless: bool = False) -> None:
    """Headless MuJoCo rendering: OSMesa where its library exists (CPU machines).

    `headless` picks OSMesa even without the library (the tests): a missing one then fails
    as an error a test can report, where GLFW on a machine with no display aborts the process.
    """
    import ctypes.util
    if "MUJOCO_GL" not in os.environ and (headless or ctypes.util.find_library("OSMesa")):
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


ensure_cpu_flags()
