"""One-line checks of command-line values, run before anything compiles.

Every CLI (run, oracle, plot, serve) parses with `Parser` and checks values
here, so a bad value is one line `error: ...` naming it and the allowed ones,
exit code 1, no traceback, before jax compiles
anything and before any file is written.
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import tempfile

from mjx_envs import shapes

MAX_NUM_ENVS = 65536
MAX_INT = 2**31 - 1          # frame counters and step counters are int32 on the device
MAX_SEED = 2**32 - 1         # jax.random.PRNGKey takes the seed as uint32 words


class UsageError(SystemExit):
    """A bad command-line value: exits with a one-line message, no traceback."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")


def task(name: str) -> str:
    if name not in shapes.TASKS:
        raise UsageError(f"unknown task {name!r}; allowed: {', '.join(shapes.TASKS)}")
    return name


class Parser(argparse.ArgumentParser):
    """argparse with its errors as one line: the error, then where the usage is.

    (argparse's own form prints the whole usage, 30+ lines for experiments.run,
    with the error last.)
    """

    def error(self, message):
        raise UsageError(f"{' '.join(message.split())} (usage: {self.prog} --help)")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def positive_int(flag: str, value, high: int = MAX_INT) -> int:
    if not _is_int(value) or not 1 <= value <= high:
        raise UsageError(f"--{flag}={value!r} must be a positive integer (at most {high})")
    return value


def num_envs(value, multiple_of: int = 1) -> int:
    if not isinstance(value, int) or not (1 <= value <= MAX_NUM_ENVS):
        raise UsageError(f"--num_envs={value!r} must be an integer in [1, {MAX_NUM_ENVS}]")
    if value % multiple_of:
        raise UsageError(f"--num_envs={value} must be a multiple of {multiple_of} (the device count)")
    return value


def nonnegative_int(flag: str, value, high: int = MAX_INT) -> int:
    if not _is_int(value) or not 0 <= value <= high:
        raise UsageError(f"--{flag}={value!r} must be a non-negative integer (at most {high})")
    return value


def _is_finite_number(value) -> bool:
    return (not isinstance(value, bool) and isinstance(value, (int, float))
            and math.isfinite(float(value)))


def nonnegative_float(flag: str, value) -> float:
    """A finite number >= 0 (inf is refused: inf * 0 is NaN in the reward)."""
    if not _is_finite_number(value) or not value >= 0:
        raise UsageError(f"--{flag}={value!r} must be a finite number >= 0")
    return float(value)


def float_range(flag: str, value, low: float, high: float) -> float:
    if not _is_finite_number(value) or not (low <= value <= high):
        raise UsageError(f"--{flag}={value!r} must be a number in [{low}, {high}]")
    return float(value)


def int_range(flag: str, value, low: int, high: int) -> int:
    if not _is_int(value) or not (low <= value <= high):
        raise UsageError(f"--{flag}={value!r} must be an integer in [{low}, {high}]")
    return value


def seed(value, num_seeds: int = 1, flag: str = "seed") -> int:
    """Seeds value .. value + num_seeds - 1 must all be valid PRNG seeds."""
    return int_range(flag, value, 0, MAX_SEED - max(num_seeds, 1) + 1)


def port(value, flag: str = "port") -> int:
    return int_range(flag, value, 0, 65535)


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


# ------------------------------------------------------------------ paths

def _existing_ancestor(path: str) -> str:
    path = os.path.abspath(path)
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return path


def _probe_writable(directory: str) -> str | None:
    """None if a file can be created in `directory` (tried, then removed), else why not.

    A real probe, not os.access: root passes every access check, and a
    read-only mount fails only at the write.
    """
    try:
        fd, name = tempfile.mkstemp(prefix=".s2p_probe_", dir=directory)
    except OSError as e:
        return os.strerror(e.errno) if e.errno else str(e)
    os.close(fd)
    os.unlink(name)
    return None


def writable_dir(flag: str, path: str, must_exist: bool = False) -> str:
    """`path` is (or can be created as) a directory we can write in; nothing is created."""
    if not path:
        raise UsageError(f"--{flag} is empty; give a directory path")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"--{flag}={path} is a file, not a directory; choose a directory path")
    if must_exist and not os.path.isdir(path):
        raise UsageError(f"--{flag}={path} does not exist")
    base = _existing_ancestor(path)
    if not os.path.isdir(base):
        raise UsageError(f"--{flag}={path} cannot be created: {base} is a file, not a directory")
    why = _probe_writable(base)
    if why is not None:
        where = "" if os.path.abspath(base) == os.path.abspath(path) else f" ({base})"
        raise UsageError(f"--{flag}={path} is not writable{where}: {why}")
    return path


def writable_file(flag: str, path: str) -> str:
    """`path` can be written: its directory exists and takes a new file, and it is not a directory."""
    if not path:
        raise UsageError(f"--{flag} is empty; give a file path")
    if os.path.isdir(path):
        raise UsageError(f"--{flag}={path} is a directory; give a file path")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        what = "is a file" if os.path.exists(parent) else "does not exist"
        raise UsageError(f"--{flag}={path}: its directory {parent} {what}")
    why = _probe_writable(parent)
    if why is None and os.path.exists(path) and not os.access(path, os.W_OK):
        why = os.strerror(errno.EACCES)
    if why is not None:
        raise UsageError(f"--{flag}={path} is not writable: {why}")
    return path


# ------------------------------------------------------------------ memory

def host_memory_available() -> int | None:
    """Bytes the kernel reports as available (MemAvailable of /proc/meminfo), or None."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None
