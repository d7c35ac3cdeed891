"""The task registry (mjx_envs.shapes.PEG_TASKS): every entry's geometry, and every reader of it.

Parametrised over the registry, so a new peg shape is tested by adding its entry.
"""
import mujoco
import pytest
from shapely.geometry import Polygon
from shapely.ops import unary_union

from mjx_envs import env as env_lib, scene, shapes


@pytest.mark.parametrize("task", shapes.TASKS)
def test_peg_pieces_are_disjoint_convex_prisms_that_fit_the_hole(task):
    peg = shapes.peg_task(task)
    pieces = peg.pieces()
    assert pieces and all(p.is_valid and p.area > 0 for p in pieces)
    assert all(abs(p.convex_hull.area - p.area) < 1e-12 for p in pieces), "MJX collides convex pieces only"
    for i, a in enumerate(pieces):
        for b in pieces[i + 1:]:
            assert a.intersection(b).area < 1e-12, "overlapping pieces double-count contacts"
    geom = shapes.task_geometry(task)
    assert geom.peg_outline.buffer(0.9 * geom.clearance).within(geom.hole_outline)
    walls = unary_union([Polygon(w.polygon) for w in geom.hole_walls])
    assert walls.intersection(geom.hole_outline).area < 1e-10, "a hole wall reaches into the hole"
    assert all(2 * len(p.polygon) <= shapes.MAX_MESH_VERTICES for p in (*geom.peg, *geom.hole_walls))
    # the peg fits the fixture and stays centred on its axis
    x0, y0, x1, y1 = geom.peg_outline.bounds
    assert max(-x0, x1, -y0, y1) < geom.fixture_half_width / 2
    assert peg.insertion_weight > 0 and peg.force_weight > 0


@pytest.mark.parametrize("task", shapes.TASKS)
def test_every_task_builds_a_scene_and_an_env_config(task):
    env_lib.EnvConfig(task=task, observation="state").validate()
    model, info = scene.build_model(scene.SceneConfig(task=task))
    assert model.nv == 7 and info.task.task == task
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "wrist_cam") >= 0


def test_readers_of_the_registry_see_every_task():
    from experiments import presets, run, validate
    assert presets.TASKS == shapes.TASKS == tuple(shapes.PEG_TASKS)
    assert presets.GRIDS["fig_benchmark"][0] == shapes.TASKS
    assert all(validate.task(t) == t for t in shapes.TASKS)
    assert all(t in run.FLAGS["task"][1] for t in shapes.TASKS)      # --help
    with pytest.raises(ValueError, match="unknown task 'hexagon'; allowed: square, "):
        shapes.peg_task("hexagon")
    with pytest.raises(validate.UsageError, match="allowed: " + ", ".join(shapes.TASKS)):
        validate.task("hexagon")
