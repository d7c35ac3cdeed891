"""The task registry (mjx_envs.shapes.PEG_TASKS): every entry's geometry, and every reader of it.

Parametrised over the registry, so a new peg shape is tested by adding its entry.
"""
import mujoco
import numpy as np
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


@pytest.mark.parametrize("task", [t for t in shapes.TASKS
                                  if any(p.as_box() is None for p in shapes.task_geometry(t).hole_walls)])
def test_congruent_pieces_share_a_mesh_and_each_sits_where_its_prism_is(task):
    """MJX compiles one collision function per distinct mesh, so congruent pieces share one;
    each geom's world-frame hull must still be its own prism's vertices."""
    geom = shapes.task_geometry(task)
    model, _ = scene.build_model(scene.SceneConfig(task=task))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    pieces = {f"hole_wall_{i}": (w, "fixture") for i, w in enumerate(geom.hole_walls)}
    pieces |= {f"peg_{i}": (p, "peg") for i, p in enumerate(geom.peg)}
    meshes = set()
    for name, (prism, body) in pieces.items():
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        m = model.geom_dataid[g]
        meshes.add(int(m))
        local = model.mesh_vert[model.mesh_vertadr[m]:model.mesh_vertadr[m] + model.mesh_vertnum[m]]
        world = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        want = data.xpos[b] + prism.vertices() @ data.xmat[b].reshape(3, 3).T
        assert len(world) == len(want), name
        gap = np.abs(world[:, None] - want[None]).max(-1)
        # 10 nm: MuJoCo keeps mesh vertices in float32 (about 4 nm at 8 cm), shared or not
        assert gap.min(1).max() < 1e-8 and gap.min(0).max() < 1e-8, f"{task} {name} is {gap.min(1).max():.2e} m off"
    # congruence classes of the non-box pieces: X's walls are 4 cut-corner bars, 2 triangles
    # and 2 pentagons (8 meshes unshared); a mirror image counts as congruent
    assert len(meshes) == {"triangle": 2, "trapezoid": 2, "rhombus": 2, "x_shape": 3, "v_shape": 4}[task]


def test_placement_takes_a_mirror_image_and_rejects_another_shape():
    right_trapezoid = shapes.Prism(((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (1.0, 1.0)), 0.0, 0.5)
    mirrored = shapes.Prism(((0.0, 0.0), (-1.0, 1.0), (-2.0, 1.0), (-2.0, 0.0)), 0.0, 0.5)
    # the same outline rotated a quarter turn about z and moved
    turned = shapes.Prism(tuple((5.0 - y, 3.0 + x) for x, y in right_trapezoid.polygon), 1.0, 1.5)
    mesh = shapes.centred(right_trapezoid)
    for target in (right_trapezoid, mirrored, turned):
        pos, quat = shapes.placement(mesh, target)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        got = pos + mesh.vertices() @ rot.reshape(3, 3).T
        gap = np.abs(got[:, None] - target.vertices()[None]).max(-1)
        assert gap.min(1).max() < 1e-12
    square = shapes.Prism(((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)), 0.0, 0.5)
    taller = shapes.Prism(right_trapezoid.polygon, 0.0, 0.6)
    assert shapes.placement(mesh, square) is None and shapes.placement(mesh, taller) is None
