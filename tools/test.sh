#!/usr/bin/env bash
# The README's test command (.ci/run calls exactly this): build a fresh virtual environment
# from constraints.txt, install the project into it, run the whole suite there.
# A new environment every run, so nothing left installed on a machine can hide a missing
# install step. S2P_JAX_TEST_VENV moves it (default: .venv-test in the repo, git-ignored).
set -euo pipefail
cd "$(dirname "$0")/.."
# MuJoCo's own renderer (the reference for our rasteriser) runs headless on OSMesa.
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  (apt-get update -qq && apt-get install -y -qq libosmesa6) >/dev/null 2>&1 \
    || echo "warning: could not install libosmesa6; render-agreement tests will fail" >&2
fi
venv=${S2P_JAX_TEST_VENV:-$PWD/.venv-test}
t0=$(date +%s)
rm -rf "$venv"
python3 -m venv "$venv"
# (this machine's pip config names local index folders that may not exist: drop those warnings)
"$venv/bin/python" -m pip install -q -c constraints.txt -e ".[test,notebooks,tb]" \
  2> >(grep -v "^WARNING: Location 'file:" >&2) \
  || { echo "error: installing the project into $venv failed" >&2; exit 1; }
echo "fresh test environment $venv: $(( $(date +%s) - t0 )) s" \
     "(mujoco $("$venv/bin/python" -c 'import mujoco; print(mujoco.__version__)')," \
     "jax $("$venv/bin/python" -c 'import jax; print(jax.__version__)'))"
# tests/conftest.py selects OSMesa (MUJOCO_GL, PYOPENGL_PLATFORM) for every pytest run.
set +e
# Two workers, one test file each at a time (module fixtures stay shared): the suite is
# mostly single-threaded tracing and XLA compiles, so two cores run it in about 2/3 the time.
"$venv/bin/python" -m pytest -n "${S2P_JAX_TEST_WORKERS:-2}" --dist loadfile "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "error: pytest collected no tests" >&2; exit 1; fi
exit "$rc"
