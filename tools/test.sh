#!/usr/bin/env bash
# Install everything the tests need and run them: the README's test command.
set -euo pipefail
cd "$(dirname "$0")/.."
# MuJoCo's own renderer (the reference for our rasteriser) runs headless on OSMesa.
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  (apt-get update -qq && apt-get install -y -qq libosmesa6) >/dev/null 2>&1 \
    || echo "warning: could not install libosmesa6; render-agreement tests will fail" >&2
fi
python -m pip install -q -e ".[test,notebooks]"
# tests/conftest.py selects OSMesa (MUJOCO_GL, PYOPENGL_PLATFORM) for every pytest run.
set +e
python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "error: pytest collected no tests" >&2; exit 1; fi
exit "$rc"
