"""One-line checks of command-line values, run before anything compiles."""
from __future__ import annotations

from mjx_envs import shapes

MAX_NUM_ENVS = 65536


class UsageError(SystemExit):
    """A bad command-line value: exits with a one-line message, no traceback."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")


def task(name: str) -> str:
    if name not in shapes.TASKS:
        raise UsageError(f"unknown task {name!r}; allowed: {', '.join(shapes.TASKS)}")
    return name


def positive_int(flag: str, value) -> int:
    if not isinstance(value, int) or value < 1:
        raise UsageError(f"--{flag}={value!r} must be a positive integer")
    return value


def num_envs(value, multiple_of: int = 1) -> int:
    if not isinstance(value, int) or not (1 <= value <= MAX_NUM_ENVS):
        raise UsageError(f"--num_envs={value!r} must be an integer in [1, {MAX_NUM_ENVS}]")
    if value % multiple_of:
        raise UsageError(f"--num_envs={value} must be a multiple of {multiple_of} (the device count)")
    return value


def nonnegative_int(flag: str, value) -> int:
    if not isinstance(value, int) or value < 0:
        raise UsageError(f"--{flag}={value!r} must be a non-negative integer")
    return value


def nonnegative_float(flag: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise UsageError(f"--{flag}={value!r} must be a number >= 0")
    return float(value)


def float_range(flag: str, value, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (low <= value <= high):
        raise UsageError(f"--{flag}={value!r} must be a number in [{low}, {high}]")
    return float(value)


def int_range(flag: str, value, low: int, high: int) -> int:
    if not isinstance(value, int) or not (low <= value <= high):
        raise UsageError(f"--{flag}={value!r} must be an integer in [{low}, {high}]")
    return value


def choice(flag: str, value, allowed) -> str:
    if value not in allowed:
        raise UsageError(f"--{flag}={value!r}; allowed: {', '.join(allowed)}")
    return value


def method(name: str, methods, planned=()) -> str:
    if name in planned:
        raise UsageError(f"--method={name!r} is not implemented yet; allowed: {', '.join(methods)}")
    if name not in methods:
        raise UsageError(f"unknown method {name!r}; allowed: {', '.join(methods)}")
    return name


def preset(name: str, presets) -> str:
    if name not in presets:
        raise UsageError(f"unknown preset {name!r}; allowed: {', '.join(presets)}")
    return name
