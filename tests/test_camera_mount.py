"""The wrist camera's mount: the hole's rim stays in view near contact, the bracket never does.

Rim and mouth pixels are `tools/camera_rim.py`'s (docs/env.md, "Camera mount").
C MuJoCo IK and one render compile per scene, so this runs in seconds on a CPU.
"""
import dataclasses
import itertools
import os
import sys

import jax
import mujoco
import numpy as np
import pytest

from mjx_envs import env as env_lib, randomize, render, scene

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tools"))
import camera_rim  # noqa: E402

# The comparison tasks. Measured minima over the reset's yaws (+-0.3 rad) at 5 and
# 0 mm for bracket_v2: rim 278 / 260 (trapezoid), 484 / 438 (x_shape), 429 / 384 (v_shape);
# mouth at 5 mm 151, 274, 189. The first bracket's mouth at 5 mm: 92, 126, 99.
TASKS = ("trapezoid", "x_shape", "v_shape")
MIN_RIM = 200      # px of the 5 mm band around the hole, uncovered, at 5 mm and at contact
MIN_MOUTH_5MM = 120  # px looking into the hole with the tip 5 mm above it


@pytest.mark.parametrize("task", TASKS)
def test_default_mount_sees_the_rim_beside_the_peg_down_to_contact(task):
    r = camera_rim.measure(task, scene.DEFAULT_CAMERA_MOUNT, heights_mm=(40.0, 5.0, 0.0))
    assert r["rim"].min() >= MIN_RIM, r["rim"]
    assert r["mouth"][1].min() >= MIN_MOUTH_5MM, r["mouth"]
    assert r["mouth"][0].min() > r["mouth"][1].max(), "the opening shows most from above"


def test_first_bracket_loses_the_opening_near_contact():
    """The reason for bracket_v2: the measure above fails on the first bracket."""
    r = camera_rim.measure("trapezoid", "bracket_v1", heights_mm=(5.0,))
    assert r["mouth"].min() < MIN_MOUTH_5MM, r["mouth"]


@pytest.mark.parametrize("mount", sorted(scene.CAMERA_MOUNTS))
def test_housing_and_bracket_stay_out_of_view_and_never_collide(mount):
    model, info = scene.build_model(scene.SceneConfig(task="trapezoid", camera_mount=mount))
    own = camera_rim._geom_ids(model, "camera_")
    assert sorted(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in own) == [
        "camera_body_vis", "camera_bracket_vis"]
    for g in own:
        assert model.geom_group[g] == scene.VISUAL_GROUP
        assert model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
    paired = set(model.pair_geom1.tolist()) | set(model.pair_geom2.tolist())
    assert not paired & set(own)
    # The randomised camera pose's extremes (domain randomisation at full strength).
    dr = randomize.DomainRandomization()
    tables = render.build_render_tables(model, "wrist_cam", 48, 48, shadows=False)
    base = render.default_render_params(tables)
    pos, rot = 1e-3 * dr.cam_pos_mm, np.radians(dr.cam_rot_deg)
    corners = list(itertools.product((-1.0, 1.0), repeat=3))
    params = [dataclasses.replace(base, cam_pos=pos * np.array(c), cam_rot=rot * np.array(c[::-1]),
                           fovy=base.fovy + dr.fovy_deg) for c in corners]
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *params)
    seg_fn = jax.jit(jax.vmap(lambda p, x: render.render_with_segmentation(tables, p, x)[1], (0, None)))
    for h, yaw in ((0.04, -0.3), (0.0, 0.3)):
        d = render.render_inputs(camera_rim.place(model, info, (0.0, 0.0, h), yaw))
        seg = np.asarray(seg_fn(stacked, d))
        assert not np.isin(seg, own).any()
        assert np.isin(seg, camera_rim._geom_ids(model, "peg_")).any()


def test_housing_clears_the_fixture_with_the_peg_at_the_bottom():
    model, info = scene.build_model(scene.SceneConfig(task="trapezoid"))
    own = camera_rim._geom_ids(model, "camera_")
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    lowest = np.inf
    for yaw, x, y in itertools.product((-0.6, 0.6), (-0.05, 0.05), (-0.05, 0.05)):
        d = camera_rim.place(model, info, (x, y, -0.025), yaw)
        for g in own:
            world = d.geom_xpos[g] + (signs * model.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T
            lowest = min(lowest, world[:, 2].min())
    assert lowest - scene.FIXTURE_HEIGHT > 0.03   # measured 47 mm


def test_mount_option_and_its_errors():
    assert scene.DEFAULT_CAMERA_MOUNT == "bracket_v2"
    assert env_lib.EnvConfig().camera_mount == "bracket_v2"
    g = scene.mount_geometry("bracket_v2")
    assert g["bracket_length"] <= 0.15
    assert 35.0 < g["off_axis_deg"] < 45.0
    # the first bracket's camera, exactly as it was
    model, info = scene.build_model(scene.SceneConfig(camera_mount="bracket_v1"))
    np.testing.assert_allclose(model.cam_pos[info.camera], (0.0, -0.085, 0.071))
    with pytest.raises(ValueError, match="camera_mount='wide'; allowed: bracket_v1, bracket_v2"):
        env_lib.EnvConfig(camera_mount="wide").validate()
    with pytest.raises(ValueError, match="allowed: bracket_v1, bracket_v2"):
        scene.build_model(scene.SceneConfig(camera_mount="wide"))


def test_run_flag_and_resume_of_runs_saved_before_it(tmp_path):
    import json
    from experiments import config, run, validate
    assert config.RunConfig().env.camera_mount == scene.DEFAULT_CAMERA_MOUNT
    cfg, _ = run.resolve(["--preset=smoke", "--camera_mount=bracket_v1", f"--logdir={tmp_path / 'a'}"])
    assert cfg.camera_mount == "bracket_v1"
    with pytest.raises(validate.UsageError, match="--env.camera_mount='wide'; allowed: bracket_v1, bracket_v2"):
        run.resolve(["--preset=smoke", "--camera_mount=wide", f"--logdir={tmp_path / 'b'}"])
    old = config.flat_view(config.to_json(config.RunConfig(preset="smoke")))   # the flat form of older runs
    del old["camera_mount"]   # a config.json written before the option
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "config.json").write_text(json.dumps({"run": old}))
    cfg, _ = run.resolve(["--resume", f"--logdir={tmp_path / 'c'}"])
    assert cfg.camera_mount == "bracket_v1"
