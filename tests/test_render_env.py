"""The wrist camera of the real scene: peg over the hole, occlusion, motion, stacks."""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs import render

from test_env import make_env, place


@functools.lru_cache(maxsize=None)
def _env():
    return make_env("square", observation="pixels", image_size=48)


def _frame(env, data):
    fn = jax.jit(lambda d: render.render_with_segmentation(
        env.render_tables, env.default_render_params(), d))
    img, seg = fn(data)
    return np.asarray(img).astype(float), np.asarray(seg)


def _ids(env, prefix):
    m = env.mj_model
    return [g for g in range(m.ngeom) if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g).startswith(prefix)]


def test_aligned_peg_tip_over_visible_darker_hole():
    env = _env()
    img, seg = _frame(env, place(env, (0.0, 0.0, 0.010)))
    peg, floor, walls = _ids(env, "peg_"), _ids(env, "fixture_floor"), _ids(env, "hole_wall_")
    assert np.isin(seg, peg).sum() > 50, "the peg is in view"
    hole = np.isin(seg, floor)
    assert hole.sum() > 20, "the hole interior is in view below the aligned peg"
    top = np.isin(seg, walls)
    assert img[hole].sum(-1).mean() < 0.8 * img[top].sum(-1).mean(), "the hole reads darker"
    # The peg is nearer than the hole: inserting it hides the hole interior.
    _, seg_in = _frame(env, place(env, (0.0, 0.0, -0.010)))
    assert np.isin(seg_in, floor).sum() < hole.sum()


def test_frame_changes_when_peg_moves_5mm():
    env = _env()
    img0, _ = _frame(env, place(env, (0.0, 0.0, 0.02)))
    img1, _ = _frame(env, place(env, (0.005, 0.0, 0.02)))
    changed = np.any(img0 != img1, axis=-1).mean()
    assert changed > 0.01, f"only {changed:.2%} of pixels changed"


def test_env_observation_is_the_rendered_frame():
    env = _env()
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert state.obs.shape == (48, 48, 3) and state.obs.dtype == jnp.uint8
    img, _ = _frame(env, state.data)
    np.testing.assert_array_equal(np.asarray(state.obs), img.astype(np.uint8))
