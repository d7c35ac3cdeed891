"""Set XLA flags before jax is imported.

MJX on CPU is ~500x slower with XLA's fusion emitters (measured: 1.4 s per
step without the flag, 2-4 ms with it), and the slowdown is silent. The flag
only touches the CPU backend, so setting it unconditionally is harmless on GPU.
A test (tests/test_xla_flags.py) checks that it is in force.
"""
import os

_FLAG = "--xla_cpu_use_fusion_emitters=false"


def ensure_cpu_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + _FLAG).strip()


ensure_cpu_flags()
