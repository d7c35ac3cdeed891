"""A run directory's files: lock, atomic JSON, metrics.jsonl, checkpoint metadata, GIFs, TensorBoard.

A run directory holds config.json (written atomically before anything
compiles), metrics.jsonl, videos/, checkpoints/ (orbax), tb/ (if a TensorBoard
writer imports) and .lock (held while a run uses the directory).
experiments.training's loop writes them with these functions; experiments.serve
and experiments.plot read them.
"""
from __future__ import annotations

import fcntl
import importlib
import json
import os
import sys
from typing import Callable

import numpy as np

from experiments import validate
from s2p_jax import checkpoint as ckpt_lib


def stderr_log(msg: str) -> None:
    """The default log of a run: a line on stderr (metrics on stdout stay clean)."""
    print(msg, file=sys.stderr, flush=True)


# TensorBoard writers, tried in order: tensorboardX is the `.[tb]` extra (numpy and protobuf
# only); torch's serves where torch and tensorboard are installed anyway.
TB_MODULES = ("tensorboardX", "torch.utils.tensorboard")


def tb_writer(path: str, log: Callable[[str], None] | None = None):
    """A SummaryWriter from the first of TB_MODULES that is installed, else None (TensorBoard is
    optional: metrics.jsonl has every scalar). One installed but failing is logged, not fatal."""
    for mod in TB_MODULES:
        try:
            return importlib.import_module(mod).SummaryWriter(path)
        except ModuleNotFoundError as e:
            if e.name == mod.split(".")[0]:
                continue                   # not installed
            why = e
        except Exception as e:             # e.g. a protobuf it cannot use
            why = e
        (log or stderr_log)(f"warning: {mod} is installed but its SummaryWriter failed "
                      f"({type(why).__name__}: {' '.join(str(why).split())[:160]}); no tb/ from it")
    return None


def tb_scalars(tb, lines: list[dict]) -> None:
    """Every float of each metrics line as the scalar `seed<seed>/<key>` at step `frames`."""
    for line in lines:
        for k, v in line.items():
            if isinstance(v, float):
                tb.add_scalar(f"seed{line['seed']}/{k}", v, line["frames"])


def write_gif(path: str, frames: np.ndarray, scale: int = 1, ms: int = 80) -> None:
    """uint8 (T, H, W, 3) -> animated GIF (pillow)."""
    from PIL import Image
    imgs = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST)
            for f in np.asarray(frames, np.uint8)]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=ms, loop=0)


def read_metrics(run_dir: str) -> list[dict]:
    """The lines of run_dir/metrics.jsonl (a truncated last line, from a kill mid-write, is skipped)."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    out = []
    with open(path) as fh:
        for line in fh:
            try:
                out.append(json.loads(line))
            except ValueError:
                break
    return out


def truncate_lines(path: str, n: int) -> None:
    if not os.path.exists(path):
        if n:
            raise ckpt_lib.CheckpointError(f"{path} is missing but the checkpoint expects {n} lines")
        return
    with open(path) as fh:
        lines = fh.readlines()
    if len(lines) < n:
        raise ckpt_lib.CheckpointError(f"{path} has {len(lines)} lines, the checkpoint expects {n}")
    with open(path, "w") as fh:
        fh.writelines(lines[:n])


def write_json_atomic(path: str, obj) -> None:
    """Write then rename: a kill leaves the old file or the new one, never half of one."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, default=str)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)



# ------------------------------------------------------------------ locking

LOCK_NAME = ".lock"


class RunDirLock:
    """An exclusive flock on run_dir/.lock for as long as a run uses the directory.

    The kernel drops it when the process dies (kill -9 included), so a stale
    lock file never blocks a resume; a live holder makes a second run on the
    directory fail at once with a one-line error, before anything compiles.
    """

    def __init__(self, run_dir: str):
        self.run_dir = run_dir
        self.path = os.path.join(run_dir, LOCK_NAME)
        self._fh = None

    def __enter__(self):
        fh = open(self.path, "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise validate.UsageError(f"--logdir={self.run_dir} is in use by another run (pid {holder}); "
                                      f"wait for it to end or stop it") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._fh = fh
        return self

    def __exit__(self, *exc):
        if self._fh is not None:
            fcntl.flock(self._fh, fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None


def is_empty_run_dir(run_dir: str) -> bool:
    """True if run_dir is missing or holds nothing but a lock file."""
    return not os.path.isdir(run_dir) or not (set(os.listdir(run_dir)) - {LOCK_NAME})



def checkpoint_steps(ckpt_dir: str) -> list[int]:
    if not os.path.isdir(ckpt_dir):
        return []
    return sorted(int(s) for s in os.listdir(ckpt_dir) if s.isdigit())



def checkpoint_meta(run_dir: str) -> dict | None:
    """The JSON metadata of run_dir's newest checkpoint (chunk, metrics_lines, frames), or None.

    Reads one small file: how `--resume` tells a finished run without compiling.
    """
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    for step in reversed(checkpoint_steps(ckpt_dir)):
        ckpt = ckpt_lib.Checkpointer(ckpt_dir, create=False)
        try:
            return ckpt.read_meta(step)
        except ckpt_lib.CheckpointError:
            continue
        finally:
            ckpt.close()
    return None
