#!/usr/bin/env bash
# The wheels the GPU machine lacks, into ./.whl (carry [".whl"] in every device call), at the
# versions of constraints.txt, so the CPU and GPU machines run the same packages (the GPU
# machine keeps its own python 3.12, jax + CUDA, numpy and scipy).
# shared/tools/device-wheels does the download: its built-in list is replaced, entry by entry,
# by NAME==VERSION from constraints.txt for every package named in DEVICE_PACKAGES.
# After a version change, delete .whl first: a wheel left from the old version stops the install.
set -euo pipefail
top=$(git rev-parse --show-toplevel)
DEVICE_PACKAGES=(mujoco mujoco-core mujoco-mjx flax optax chex orbax-checkpoint etils trimesh
  absl-py glfw pyopengl treescope msgpack tensorstore humanize simplejson rich toolz
  prometheus-client aiofiles uvloop psutil protobuf shapely)
pins=()
for p in "${DEVICE_PACKAGES[@]}"; do
  line=$(grep -iE "^${p//-/[-_]}==" "$top/constraints.txt" || true)
  [ -n "$line" ] || { echo "error: $p is not in constraints.txt" >&2; exit 1; }
  pins+=("$p==${line#*==}")   # the built-in list's spelling of the name
done
"$top/../shared/tools/device-wheels" "${pins[@]}" "$@"
# That tool reports a failed download and exits 0: check here that .whl holds each pin's
# wheel, and no other version of it (pip stops on two), before a device call finds out.
bad=0
for pin in "${pins[@]}"; do
  n=$(echo "${pin%%==*}" | tr '[:upper:]-' '[:lower:]_'); v=${pin#*==}
  have=$(ls "$top/.whl" | tr '[:upper:]' '[:lower:]' | grep "^${n}-" || true)
  echo "$have" | grep -q "^${n}-${v}-" || { echo "error: .whl has no wheel of $pin" >&2; bad=1; }
  if echo "$have" | grep -v "^${n}-${v}-" | grep -q .; then
    echo "error: .whl holds another version of ${pin%%==*} beside $v: delete .whl and fetch again" >&2; bad=1
  fi
done
exit $bad
