"""Wrist-camera frames over the hole: peg tip 50 / 20 / 3 mm above the hole's
top centre (columns), yaw error 0 / 0.05 / 0.3 rad (rows), 96x96, shown 2x.

    python tools/camera_frames.py [--task trapezoid] [--camera_mount bracket_v2]
                                  [--out docs/images/camera_height_yaw.png]

The first bracket's frames: `--camera_mount=bracket_v1 --out=docs/images/camera_height_yaw_old.png`.

Evidence for docs/learning.md: what the policy can see near the hole.
"""
from __future__ import annotations

import sys

sys.path.insert(0, ".")
import mjx_envs  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from experiments import validate  # noqa: E402
from mjx_envs import env as env_lib, scene  # noqa: E402

HEIGHTS = (0.05, 0.02, 0.003)
YAWS = (0.0, 0.05, 0.3)


def build_parser():
    p = validate.Parser(prog="python tools/camera_frames.py", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="trapezoid", type=validate.task, help="peg/hole task")
    p.add_argument("--camera_mount", default=scene.DEFAULT_CAMERA_MOUNT,
                   help=f"one of {', '.join(scene.CAMERA_MOUNTS)}")
    p.add_argument("--out", default="docs/images/camera_height_yaw.png", help="PNG written")
    return p


def main(argv=None):
    a = build_parser().parse_args(argv)
    env = env_lib.PegInHole(env_lib.EnvConfig(task=a.task, observation="pixels", image_size=96,
                                              camera_mount=a.camera_mount))
    offsets = jnp.array([[0.0, 0.0, h] for _ in YAWS for h in HEIGHTS])
    yaws = jnp.array([y for y in YAWS for _ in HEIGHTS])
    imgs = np.asarray(jax.jit(jax.vmap(lambda o, y: env.state_at(o, y).obs))(offsets, yaws))
    n = len(HEIGHTS)
    grid = np.concatenate([np.concatenate(list(imgs[r * n:(r + 1) * n]), 1) for r in range(len(YAWS))], 0)
    Image.fromarray(grid).resize((2 * grid.shape[1], 2 * grid.shape[0]), Image.NEAREST).save(a.out)
    print(a.out)


if __name__ == "__main__":
    main()
