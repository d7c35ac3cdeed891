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


def clearance(value: float) -> float:
    try:
        shapes.task_geometry("square", value)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return value
