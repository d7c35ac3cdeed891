"""`mujoco.mjx`, imported once here so its Warp notice stays out of stdout.

`import mujoco.mjx` tries its optional Warp backend and, where Warp is absent (this
project runs MJX's JAX backend), prints "Failed to import warp: ..." and "Failed to import
mujoco_warp: ..." to stdout: two lines at the top of every command's output, `--help` and
`experiments.plot --table` included. Those two lines are dropped; anything else the import
prints passes through. The project's modules take `mjx` from here.
"""
import contextlib
import io
import sys

_WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")

_printed = io.StringIO()
try:
    with contextlib.redirect_stdout(_printed):
        from mujoco import mjx
finally:  # a failed import keeps what it printed
    sys.stdout.write("".join(line for line in _printed.getvalue().splitlines(keepends=True)
                             if not line.startswith(_WARP_NOTICES)))

__all__ = ["mjx"]
