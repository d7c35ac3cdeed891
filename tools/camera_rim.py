"""Rim pixels: how much of the hole's rim and mouth the wrist camera sees beside the peg.

    python tools/camera_rim.py [--tasks trapezoid x_shape] [--mounts bracket_v1,bracket_v2]
                               [--heights_mm 40,20,5,0] [--yaws 0,...] [--per_yaw]

The peg is placed upright over the hole's centre (kinematic IK, C MuJoCo) with
its tip `h` above the mouth and a yaw error; each frame is rendered by the env's
renderer (`mjx_envs.render`, 96x96, default look) with its per-pixel geom id.
Each pixel's primary ray is cut with the plane of the fixture's top face
(the mouth plane). Per frame:

* rim: pixels whose ray meets the mouth plane within `band` (5 mm = the
  alignment tolerance eps_a) outside the hole's outline AND whose visible geom
  is a hole wall, i.e. the fixture's top face around the hole's edge, not
  covered by the peg, the fingers or anything else.
* band: pixels whose ray meets that band at all, covered or not (so
  rim / band is the uncovered share of the band that is in the frame).
* mouth: pixels whose ray meets the plane inside the hole's outline and whose
  visible geom is a hole wall or the hole's floor: looking into the hole.

Rim and mouth together are the hole's edge as the policy sees it: the bright
top face against the dark opening.
"""
from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import mjx_envs  # noqa: E402,F401  (XLA flags before jax)
import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import shapely  # noqa: E402

from experiments import validate  # noqa: E402
from mjx_envs import env as env_lib, render, scene  # noqa: E402

HEIGHTS_MM = (40.0, 20.0, 5.0, 0.0)
YAWS = (-0.3, -0.15, 0.0, 0.15, 0.3)   # the reset's yaw range, EnvConfig.reset_yaw_range = 0.3
BAND = 0.005                            # m: the rim band's width (eps_a, RewardConfig.align_dist)


def _orientation_error(rot, rot_des):
    """Rotation vector taking rot to rot_des (osc.orientation_error, numpy)."""
    r = rot_des @ rot.T
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin, cos = 0.5 * np.linalg.norm(axis), 0.5 * (np.trace(r) - 1.0)
    return axis * (np.arctan2(sin, cos) / (2 * sin) if sin > 1e-9 else 0.5)


def place(model, info, tip_offset, yaw, iterations=60) -> mujoco.MjData:
    """MjData (forward done) with the peg tip at hole top + tip_offset, upright at `yaw`.

    Damped least squares from the env's nominal pose, as `osc.solve_ik`, in C MuJoCo
    so that no XLA compile is needed.
    """
    d = mujoco.MjData(model)
    d.qpos[:] = env_lib.NOMINAL_QPOS
    target = np.array([*info.hole_xy, info.hole_surface_z]) + np.asarray(tip_offset, float)
    c, s = np.cos(yaw), np.sin(yaw)
    rot_des = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for _ in range(iterations):
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        mujoco.mj_jacSite(model, d, jacp, jacr, info.tip_site)
        jac = np.concatenate([jacp, jacr])
        err = np.concatenate([target - d.site_xpos[info.tip_site],
                              _orientation_error(d.xmat[info.peg_body].reshape(3, 3), rot_des)])
        d.qpos[:] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
    mujoco.mj_forward(model, d)
    if np.abs(d.site_xpos[info.tip_site] - target).max() > 1e-5:
        raise RuntimeError(f"IK did not converge for tip offset {tip_offset}, yaw {yaw}")
    return d


def _geom_ids(model, prefix):
    return [g for g in range(model.ngeom)
            if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith(prefix)]


_JITS = {}


def _render_fn(tables):
    """jit(vmap) of (rgb, geom id, ray origin, ray directions) for one RenderTables."""
    if tables not in _JITS:
        params = render.default_render_params(tables)

        def one(x):
            img, seg = render.render_with_segmentation(tables, params, x)
            o, _, d = render.camera_rays(tables, params, x)
            return img, seg, o, d
        _JITS[tables] = jax.jit(jax.vmap(one))
    return _JITS[tables]


def measure(task="trapezoid", mount=scene.DEFAULT_CAMERA_MOUNT, heights_mm=HEIGHTS_MM, yaws=YAWS,
            band=BAND, image_size=96, xy_mm=(0.0, 0.0)):
    """Counts per (height, yaw): dict of (len(heights), len(yaws)) int arrays "rim", "band",
    "mouth"; also "images" (H, Y, S, S, 3) uint8 and "rim_mask" (H, Y, S, S) bool."""
    key = (task, mount, image_size)
    if key not in _SCENES:
        model, info = scene.build_model(scene.SceneConfig(task=task, camera_mount=mount))
        tables = render.build_render_tables(model, "wrist_cam", image_size, image_size, shadows=False)
        _SCENES[key] = (model, info, tables)
    return count(*_SCENES[key], heights_mm, yaws, band, xy_mm)


_SCENES = {}


def count(model, info, tables, heights_mm=HEIGHTS_MM, yaws=YAWS, band=BAND, xy_mm=(0.0, 0.0)):
    """`measure` on a compiled scene and its render tables (tip offset xy_mm off the hole's axis)."""
    poses = [(h, y) for h in heights_mm for y in yaws]
    inputs = [render.render_inputs(place(model, info, (1e-3 * xy_mm[0], 1e-3 * xy_mm[1], 1e-3 * h), y))
              for h, y in poses]
    batch = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *inputs)
    img, seg, o, d = (np.asarray(a) for a in _render_fn(tables)(batch))
    seg = seg.reshape(len(poses), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (info.hole_surface_z - o[:, None, 2]) / d[..., 2]
    hit = np.isfinite(t) & (t > 0)
    p = o[:, None, :2] + np.where(hit, t, 0.0)[..., None] * d[..., :2] - info.hole_xy
    hole = info.task.hole_outline
    ring = hole.buffer(band, join_style="mitre", mitre_limit=10.0).difference(hole)
    x, y = p[..., 0], p[..., 1]
    in_hole = hit & shapely.contains_xy(hole, x, y)
    in_band = hit & shapely.contains_xy(ring, x, y)
    walls = _geom_ids(model, "hole_wall_")
    fixture = walls + _geom_ids(model, "fixture_floor")
    rim = in_band & np.isin(seg, walls)
    mouth = in_hole & np.isin(seg, fixture)
    shape = (len(heights_mm), len(yaws))
    s = tables.height
    return {"rim": rim.sum(-1).reshape(shape), "band": in_band.sum(-1).reshape(shape),
            "mouth": mouth.sum(-1).reshape(shape), "images": img.reshape(*shape, s, s, 3),
            "rim_mask": rim.reshape(*shape, s, s), "mouth_mask": mouth.reshape(*shape, s, s),
            "seg": seg.reshape(*shape, s, s)}


def overlay(results, yaw_index) -> np.ndarray:
    """One row per result: its frames at `yaw_index` over the heights, each beside a copy
    with rim pixels magenta and mouth pixels green (uint8)."""
    rows = []
    for r in results:
        cells = []
        for img, rim, mouth in zip(r["images"][:, yaw_index], r["rim_mask"][:, yaw_index],
                                   r["mouth_mask"][:, yaw_index]):
            marked = img.copy()
            marked[rim], marked[mouth] = (255, 0, 255), (0, 220, 0)
            cells += [img, marked, np.full((img.shape[0], 4, 3), 255, np.uint8)]
        rows += [np.concatenate(cells[:-1], 1), np.full((4, sum(c.shape[1] for c in cells[:-1]), 3), 255,
                                                        np.uint8)]
    return np.concatenate(rows[:-1], 0)


def _floats(text):
    return tuple(float(v) for v in text.split(","))


def build_parser():
    p = validate.Parser(prog="python tools/camera_rim.py", description=__doc__.splitlines()[0])
    validate.tasks_flag(p, ["trapezoid"])
    p.add_argument("--mounts", default=",".join(scene.CAMERA_MOUNTS), help="comma list of camera mounts")
    p.add_argument("--heights_mm", type=_floats, default=HEIGHTS_MM, help=f"comma list of tip heights in mm [default: {','.join(map(str, HEIGHTS_MM))}]")
    p.add_argument("--yaws", type=_floats, default=YAWS, help=f"comma list of yaws in rad [default: {','.join(map(str, YAWS))}]")
    validate.bool_flag(p, "per_yaw", help="one row per yaw, not min / mean over yaws")
    p.add_argument("--out", default="", help="PNG: per mount (rows), the frames at the yaw nearest 0 "
                   "over the heights, each beside its rim (magenta) and mouth (green) pixels; first task "
                   "[default: none]")
    return p


def main(argv=None):
    p = build_parser()
    a = p.parse_args(argv)
    tasks = a.tasks
    mounts = a.mounts.split(",")
    for mount in mounts:
        if mount not in scene.CAMERA_MOUNTS:
            p.error(f"--mounts: {mount!r}; allowed: {', '.join(scene.CAMERA_MOUNTS)}")
    print(f"rim / band / mouth pixels of 96x96, yaws {', '.join(f'{y:g}' for y in a.yaws)} rad, "
          f"band {BAND * 1e3:g} mm")
    heads = "".join(f" | {h:g} mm rim band mouth" for h in a.heights_mm)
    shown = []
    for task in tasks:
        for mount in mounts:
            r = measure(task, mount, a.heights_mm, a.yaws)
            if task == tasks[0]:
                shown.append(r)
            rows = ([(f"yaw {y:+.2f}", lambda k, i, j=j: f"{r[k][i, j]}") for j, y in enumerate(a.yaws)]
                    if a.per_yaw else
                    [("min", lambda k, i: f"{r[k][i].min()}"), ("mean", lambda k, i: f"{r[k][i].mean():.0f}")])
            print(f"{task} {mount}{heads}")
            for name, cell in rows:
                print(f"  {name:9s}" + "".join(f" | {cell('rim', i):>9s} {cell('band', i):>4s} "
                                                f"{cell('mouth', i):>5s}" for i in range(len(a.heights_mm))))
    if a.out:
        from PIL import Image
        grid = overlay(shown, int(np.argmin(np.abs(np.asarray(a.yaws)))))
        Image.fromarray(grid).resize((2 * grid.shape[1], 2 * grid.shape[0]), Image.NEAREST).save(a.out)
        print(a.out)


if __name__ == "__main__":
    main()
