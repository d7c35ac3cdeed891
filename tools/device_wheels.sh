#!/usr/bin/env bash
# The wheels the GPU machine lacks, into ./.whl (carry [".whl"] in every device call):
# shared/tools/device-wheels' own list plus the runtime dependencies this project adds to it.
# shapely builds the peg and hole outlines (mjx_envs/shapes.py); pyproject pins >=2.0,<3.
set -euo pipefail
top=$(git rev-parse --show-toplevel)
exec "$top/../shared/tools/device-wheels" shapely==2.1.2 "$@"
