"""One-line checks of command-line values, run before anything compiles.

Every CLI (experiments.run, oracle, plot, serve, bench and the probes, tools/*.py)
parses with `Parser` and checks values here, so a bad value is one line
`error: ...` naming it and the allowed ones, exit code 1, no traceback, before jax
compiles anything and before any file is written. One flag style everywhere
(docs/training.md, "Command-line conventions"): booleans via `bool_flag`
(`--x` / `--no_x`, `--x=true|false` accepted), `[default: ...]` in every --help,
`--task` for exactly one task and `--tasks` where several are allowed.
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import sys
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


def spell(value) -> str:
    """A default as the command line spells it: true/false, lists space-separated."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return " ".join(spell(v) for v in value)
    return str(value)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's help ends in `[default: ...]` (the one convention of every CLI).

    An option whose help already says `[default: ...]` (a default that depends on
    the preset or the backend, or None with a meaning) keeps its text; any other
    option with a default gets `[default: VALUE]` appended. Descriptions keep their
    line breaks.
    """

    def _get_help_string(self, action):
        text = action.help or ""
        if ("[default:" in text or not action.option_strings or action.required
                or action.default is None or action.default is argparse.SUPPRESS):
            return text
        return f"{text} [default: {spell(action.default).replace('%', '%%')}]".lstrip()


class Parser(argparse.ArgumentParser):
    """argparse with its errors as one line, `[default: ...]` in every option's help, and
    `bool_flag` booleans (`--flag`, `--no_flag`, `--flag=true|false`).

    (argparse's own error form prints the whole usage, 30+ lines for
    experiments.run, with the error last.)
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self._bool_flags: dict[str, _BoolFlag] = {}

    def error(self, message):
        raise UsageError(f"{' '.join(message.split())} (usage: {self.prog} --help)")

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        return super().parse_known_args(self._spell_bools(args), namespace)

    def _spell_bools(self, args: list[str]) -> list[str]:
        """`--flag=true|false` (the form of older commands) as `--flag` / `--no_flag`."""
        out = []
        for i, arg in enumerate(args):
            if arg == "--":
                return out + args[i:]
            name, eq, value = arg.partition("=")
            action = self._bool_flags.get(name)
            if not eq or action is None:
                out.append(arg)
            elif name == action.negative:
                self.error(f"{name} takes no value (got {arg!r}); use {name} or {action.positive}=false")
            else:
                out += [action.positive if v else action.negative for v in action.values(value, self)]
        return out


class _BoolFlag(argparse.Action):
    """`--flag` sets True, `--no_flag` False; a sweep flag collects a list ([False, True] ...)."""

    def __init__(self, option_strings, dest, default=None, sweep=False, help=None):
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)
        self.positive, self.negative, self.sweep = option_strings[0], option_strings[1], sweep

    def __call__(self, parser, namespace, values, option_string=None):
        value = option_string != self.negative
        if not self.sweep:
            setattr(namespace, self.dest, value)
            return
        got = getattr(namespace, self.dest, None)
        got = list(got) if isinstance(got, list) else []
        setattr(namespace, self.dest, got + [value] * (value not in got))

    def format_usage(self):
        return " | ".join(self.option_strings)

    def values(self, text: str, parser) -> list[bool]:
        words = text.split(",") if self.sweep else [text]
        bad = [w for w in words if w.lower() not in BOOL_WORDS]
        if bad or not words:
            many = ", comma-separated" if self.sweep else ""
            parser.error(f"{self.positive}={text!r} is not a boolean; allowed: true, false{many} "
                         f"(or {self.positive} / {self.negative})")
        return [BOOL_WORDS[w.lower()] for w in words]


BOOL_WORDS = {"true": True, "false": False}


def bool_flag(parser: Parser, name: str, default: bool | None = False, help: str = "",
              sweep: bool = False, dest: str | None = None, negative: str | None = None) -> None:
    """A boolean option of every CLI: `--NAME` (true), `--no_NAME` (false), and, as older
    commands spell it, `--NAME=true` / `--NAME=false`; any other value is a one-line error.

    default None: absent means "not given" (the preset's value; say it in `help` as
    `[default: ...]`). sweep=True: a list of the values given, in order, for
    benchmarks that sweep both (`--NAME=false,true`, or `--no_NAME --NAME`); absent:
    `default`. `dest` (default NAME) and `negative` (default `--no_NAME`) for a config
    tree's flags (`--reward.force_penalty` / `--reward.no_force_penalty`).
    """
    if not isinstance(parser, Parser):
        raise TypeError("bool_flag needs a validate.Parser (it spells --NAME=true|false)")
    action = parser.add_argument(f"--{name}", negative or f"--no_{name}", dest=dest or name, action=_BoolFlag,
                                 default=default, sweep=sweep, help=help)
    if not parser._bool_flags:
        parser.epilog = BOOL_NOTE + (f"\n{parser.epilog}" if parser.epilog else "")
    parser._bool_flags[action.positive] = parser._bool_flags[action.negative] = action


BOOL_NOTE = "booleans: --x or --no_x; --x=true or --x=false (the form of older commands) also parse"


def by_backend(value, gpu, cpu, flag: str | None = None):
    """`value` if it was given (not None), else the GPU-sized or the CPU-sized default
    for jax's default backend (jax starts here: call it after parsing). With `flag`,
    taking the CPU-sized one says so on stderr."""
    if value is not None:
        return value
    import jax
    if jax.default_backend() != "cpu":
        return gpu
    if flag:
        print(f"note: --{flag}={spell(cpu)}, the CPU-sized default (on GPU: {spell(gpu)}); "
              f"pass --{flag} to choose", file=sys.stderr)
    return cpu


def backend_default(gpu, cpu) -> str:
    """The help text of a `by_backend` default."""
    return f"[default: {spell(gpu)} on GPU, {spell(cpu)} on CPU]"


def backend_sized(parser: Parser, name: str, gpu, cpu, help: str, **kwargs) -> None:
    """An option whose default is GPU- or CPU-sized: parses to None when not given,
    for `by_backend(value, gpu, cpu, name)` after parsing; --help shows both."""
    parser.add_argument(f"--{name}", default=None, help=f"{help} {backend_default(gpu, cpu)}", **kwargs)


def tasks_flag(parser: Parser, default, extra=(), help: str = "") -> None:
    """`--tasks A B ...` where several tasks are allowed (`--task` is for exactly one).

    `extra`: names allowed besides the tasks ('all', 'test'). `--task=A[,B..]`, the
    spelling of older commands of these CLIs, still parses (hidden from --help)
    into the same list. Names are checked at parse time.
    """
    text = help or f"peg/hole tasks, space-separated; of {', '.join(list(shapes.TASKS) + list(extra))}"
    parser.add_argument("--tasks", nargs="+", default=list(default), type=_task_or(extra),
                        metavar="TASK", help=text)
    one = _task_or(extra)
    parser.add_argument("--task", dest="tasks", type=lambda text: [one(t) for t in text.split(",")],
                        help=argparse.SUPPRESS)


def _task_or(extra):
    def check(name: str) -> str:
        return name if name in extra else task(name)
    return check


def expand_tasks(names) -> list[str]:
    """`--tasks` with 'all' replaced by every task (order kept, no repeats)."""
    out: list[str] = []
    for n in names:
        for t in (shapes.TASKS if n == "all" else (n,)):
            if t not in out:
                out.append(t)
    return out


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def positive_int(flag: str, value, high: int = MAX_INT) -> int:
    if not _is_int(value) or not 1 <= value <= high:
        raise UsageError(f"--{flag}={value!r} must be a positive integer (at most {high})")
    return value


def num_envs(value, multiple_of: int = 1, flag: str = "num_envs") -> int:
    if not _is_int(value) or not (1 <= value <= MAX_NUM_ENVS):
        raise UsageError(f"--{flag}={value!r} must be an integer in [1, {MAX_NUM_ENVS}]")
    if value % multiple_of:
        raise UsageError(f"--{flag}={value} must be a multiple of {multiple_of} (the device count)")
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
