"""Tests of the pure-JAX renderer (CPU, small images)."""
import os

import mjx_envs  # noqa: E402,F401  (XLA flags before jax)

import dataclasses  # noqa: E402
import functools  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from experiments.probes import render_check as rc  # noqa: E402
from mjx_envs import render as R  # noqa: E402

SIZE = 48


@functools.lru_cache(maxsize=None)
def _scene(shadows=True, size=SIZE):
    model = rc.test_scene_model()
    tables = R.build_render_tables(model, "wrist_cam", size, size, shadows=shadows)
    return model, tables


def _inputs(model, qpos=None):
    d = mujoco.MjData(model)
    if qpos is not None:
        d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    return R.render_inputs(d)


def _geom(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


@functools.lru_cache(maxsize=None)
def _jitted(tables):
    return jax.jit(lambda p, x: R.render_with_segmentation(tables, p, x))


def _require_osmesa():
    """MuJoCo's renderer is the reference: CI (tools/test.sh installs OSMesa) must have it."""
    ok, why = _osmesa_ok()
    if not ok:
        if os.environ.get("CI"):
            pytest.fail(f"MuJoCo's reference renderer is unavailable in CI: {why}")
        pytest.skip(why)


def _osmesa_ok():
    try:
        r = mujoco.Renderer(rc.test_scene_model(), 8, 8)
        r.close()
        return True, ""
    except Exception as e:  # noqa: BLE001
        return False, f"MuJoCo OpenGL renderer unavailable ({e!r}); apt-get install libosmesa6"


def test_tables_skip_invisible_geoms():
    model, tables = _scene()
    ids = set(tables.geom_ids.tolist())
    assert _geom(model, "collision_only") not in ids
    assert _geom(model, "invisible") not in ids
    assert _geom(model, "table") in ids
    assert tables.quad_geom.size == 5  # capsule (3 entries) + cylinder + sphere


def test_segmentation_matches_mujoco():
    _require_osmesa()
    model, tables = _scene()
    datas = rc.random_states(model, 6, seed=0)
    _, ours = rc.our_frames(model, datas, "wrist_cam", SIZE, SIZE)
    _, theirs = rc.mujoco_frames(model, datas, "wrist_cam", SIZE, SIZE)
    agree = [rc.agreement(a, b) for a, b in zip(ours, theirs)]
    assert min(agree) >= 0.97, agree
    assert np.mean(agree) >= 0.99, agree  # measured 99.9%: edges only
    assert len(np.unique(ours)) >= 8  # the frames actually show the scene


@pytest.mark.parametrize("overview", [False, True])
def test_lead_scene_matches_mujoco(overview):
    _require_osmesa()
    model, cam = rc.load_task("x_shape", overview)
    datas = rc.random_states(model, 2, seed=0)
    _, ours = rc.our_frames(model, datas, cam, SIZE, SIZE)
    _, theirs = rc.mujoco_frames(model, datas, cam, SIZE, SIZE)
    for a, b in zip(ours, theirs):
        assert rc.agreement(a, b) >= 0.97


def _two_boxes():
    xml = """
    <mujoco><worldbody>
      <geom name="near" type="box" pos="0 0 0.3" size="0.05 0.05 0.01" rgba="1 0 0 1"/>
      <geom name="far" type="box" pos="0 0 0.1" size="0.08 0.08 0.01" rgba="0 0 1 1"/>
      <camera name="c" pos="0 0 1" fovy="30"/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    return model, R.build_render_tables(model, "c", 32, 32)


def test_depth_order():
    model, tables = _two_boxes()
    x = _inputs(model)
    params = R.default_render_params(tables)
    img, seg = _jitted(tables)(params, x)
    near, far = _geom(model, "near"), _geom(model, "far")
    assert seg[16, 16] == near and img[16, 16, 0] > img[16, 16, 2]
    assert far in np.asarray(seg)  # visible around the near box
    # Swap heights: the far box now hides the near one entirely.
    pos = np.asarray(x.geom_xpos).copy()
    pos[near, 2], pos[far, 2] = 0.1, 0.3
    img, seg = _jitted(tables)(params, dataclasses.replace(x, geom_xpos=pos))
    assert near not in np.asarray(seg)
    assert img[16, 16, 2] > img[16, 16, 0]


def test_hole_interior_darker_than_fixture_top():
    model, tables = _scene(shadows=True, size=64)
    x = _inputs(model)
    img, seg = _jitted(tables)(R.default_render_params(tables), x)
    img, seg = np.asarray(img).astype(float).sum(-1), np.asarray(seg)
    base = seg == _geom(model, "base")
    walls = np.isin(seg, [_geom(model, n) for n in ("wall_n", "wall_s", "wall_e", "wall_w")])
    # Wall-top pixels: wall pixels whose 4 neighbours are walls too.
    top = walls.copy()
    top[1:-1, 1:-1] &= walls[:-2, 1:-1] & walls[2:, 1:-1] & walls[1:-1, :-2] & walls[1:-1, 2:]
    hole = base & (np.abs(np.arange(64) - 32)[:, None] < 10) & (np.abs(np.arange(64) - 32) < 10)
    assert hole.sum() > 20 and top.sum() > 100
    assert img[hole].mean() < 0.8 * np.median(img[top])


def test_frame_changes_when_object_moves_5mm():
    model, tables = _scene()
    x = _inputs(model)
    params = R.default_render_params(tables)
    img0, _ = _jitted(tables)(params, x)
    pos = np.asarray(x.geom_xpos).copy()
    pos[_geom(model, "finger")] += np.array([0.005, 0.0, 0.0])
    img1, _ = _jitted(tables)(params, dataclasses.replace(x, geom_xpos=pos))
    assert np.any(np.asarray(img0) != np.asarray(img1))


def test_params_change_frame_without_recompiling():
    model, tables = _scene()
    x = _inputs(model)
    fn = jax.jit(lambda p, x: R.render(tables, p, x))
    p0 = R.default_render_params(tables)
    f0 = np.asarray(fn(p0, x))
    variants = [
        dataclasses.replace(p0, rgb=p0.rgb[::-1]),
        dataclasses.replace(p0, cam_pos=jnp.array([0.01, 0.0, 0.0])),
        dataclasses.replace(p0, cam_rot=jnp.array([0.0, 0.0, 0.2])),
        dataclasses.replace(p0, fovy=p0.fovy + 5.0),
        dataclasses.replace(p0, light_dir=jnp.array([-0.5, 0.3, -1.0])),
        dataclasses.replace(p0, ambient=p0.ambient + 0.2),
    ]
    for p in variants:
        assert np.any(np.asarray(fn(p, x)) != f0)
    assert fn._cache_size() == 1


def test_vmap_equals_per_env_render():
    model, tables = _scene()
    datas = rc.random_states(model, 3, seed=2)
    xs = [R.render_inputs(d) for d in datas]
    p0 = R.default_render_params(tables)
    ps = [p0, dataclasses.replace(p0, cam_pos=jnp.array([0.0, 0.01, 0.0])),
          dataclasses.replace(p0, rgb=p0.rgb * 0.5)]
    stack = lambda t: jax.tree.map(lambda *a: jnp.stack(a), *t)  # noqa: E731
    batched = jax.jit(jax.vmap(lambda p, x: R.render(tables, p, x)))(stack(ps), stack(xs))
    one = jax.jit(lambda p, x: R.render(tables, p, x))
    for i in range(3):
        np.testing.assert_array_equal(np.asarray(batched[i]), np.asarray(one(ps[i], xs[i])))


def test_reads_mjx_data():
    from mujoco import mjx
    model, tables = _two_boxes()  # mjx can't collide the test scene's cylinder
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    dx = mjx.put_data(model, d)
    p0 = R.default_render_params(tables)
    a = jax.jit(lambda p, x: R.render(tables, p, x))(p0, dx)
    b = jax.jit(lambda p, x: R.render(tables, p, x))(p0, R.render_inputs(d))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_random_params_vmap_per_env():
    model, tables = _scene(shadows=False)
    x = _inputs(model)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    params = jax.vmap(lambda k: R.random_render_params(k, tables))(keys)
    xs = jax.tree.map(lambda a: jnp.stack([a] * 4), x)
    imgs = np.asarray(jax.jit(jax.vmap(lambda p, x: R.render(tables, p, x)))(params, xs))
    assert imgs.shape == (4, SIZE, SIZE, 3) and imgs.dtype == np.uint8
    assert all(np.any(imgs[0] != imgs[i]) for i in range(1, 4))


def test_render_inside_scan_and_bench_smoke():
    from experiments.bench import render as bench_render
    model, tables = _scene(shadows=True)
    x = _inputs(model)
    p0 = R.default_render_params(tables)

    def body(carry, dx):
        moved = dataclasses.replace(x, geom_xpos=x.geom_xpos + dx)
        return carry + R.render(tables, p0, moved).astype(jnp.int32).sum(), None

    dxs = jnp.zeros((2,) + x.geom_xpos.shape)
    total, _ = jax.jit(lambda d: jax.lax.scan(body, jnp.int32(0), d))(dxs)
    assert int(total) > 0
    rows = bench_render.main(["--num_envs", "2", "4", "--reps", "1", "--size", "16", "--chunk", "2"])
    assert len(rows) == 2 and all(r[3] > 0 for r in rows)
