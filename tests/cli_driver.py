"""Run CLI invocations as forked subprocesses of one warm interpreter (tests/test_cli_errors.py).

    python tests/cli_driver.py results.json < cases.json

cases.json: [[module, [args...]], ...]. The heavy imports (jax, orbax, flax,
MuJoCo) are done once here, before any backend starts; each case is then a
fork that runs `python -m experiments.<module> args...` exactly as the
interpreter would (runpy as __main__, SystemExit -> exit status and message),
with its own stdout / stderr. Two cases run at a time. results.json:
[{"rc", "stdout", "stderr", "seconds"}, ...] in the order of the cases.
"""
from __future__ import annotations

import json
import os
import runpy
import sys
import tempfile
import time
import traceback

import mjx_envs  # noqa: F401  (XLA flags before jax)
import jax  # noqa: F401
import experiments.oracle  # noqa: F401
import experiments.plot  # noqa: F401
import experiments.run  # noqa: F401
import experiments.serve  # noqa: F401
import mjx_envs.wrappers  # noqa: F401

TIMEOUT_S = 60.0


def _child(module: str, args: list[str], out_path: str, err_path: str) -> None:
    out = os.open(out_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    err = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(out, 1)
    os.dup2(err, 2)
    sys.argv = [f"experiments/{module}.py", *args]
    code = 0
    try:
        runpy.run_module(f"experiments.{module}", run_name="__main__", alter_sys=True)
    except SystemExit as e:                      # as the interpreter handles it
        if e.code is None:
            code = 0
        elif isinstance(e.code, int):
            code = e.code
        else:
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main() -> None:
    cases = json.load(sys.stdin)
    tmp = tempfile.mkdtemp(prefix="cli_driver_")
    results: list[dict | None] = [None] * len(cases)
    running: dict[int, tuple[int, float]] = {}        # pid -> (case index, start)
    todo = list(range(len(cases)))
    while todo or running:
        while todo and len(running) < 2:
            i = todo.pop(0)
            module, args = cases[i]
            pid = os.fork()
            if pid == 0:
                _child(module, args, f"{tmp}/{i}.out", f"{tmp}/{i}.err")
            running[pid] = (i, time.monotonic())
        pid, status = os.waitpid(-1, os.WNOHANG)
        if pid == 0:
            for p, (i, t0) in list(running.items()):
                if time.monotonic() - t0 > TIMEOUT_S:
                    os.kill(p, 9)
            time.sleep(0.01)
            continue
        i, t0 = running.pop(pid)
        seconds = time.monotonic() - t0
        with open(f"{tmp}/{i}.out") as fh_out, open(f"{tmp}/{i}.err") as fh_err:
            results[i] = {"rc": os.waitstatus_to_exitcode(status), "stdout": fh_out.read(),
                          "stderr": fh_err.read(), "seconds": seconds}
    with open(sys.argv[1], "w") as fh:          # not stdout: MuJoCo's import prints there
        json.dump(results, fh)


if __name__ == "__main__":
    main()
