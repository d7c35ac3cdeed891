"""Primitive schemes, frame stacks of both S2P streams, delayed auto-reset, errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_envs import env as env_lib, wrappers

from test_env import make_env


def test_scheme_shapes():
    s2p = wrappers.make_scheme("s2p")
    assert s2p.action_dims == (4, 1) and s2p.env_steps_per_decision == 2
    assert wrappers.make_scheme("s2p_force").action_dims == (3, 1)
    assert wrappers.make_scheme("s2p_sim2real").action_dims == (3, 1)
    assert wrappers.make_scheme("drqv2").env_steps_per_decision == 2
    assert wrappers.make_scheme("drqv2_planned").env_steps_per_decision == 2
    assert wrappers.make_scheme("s2p", action_repeat=2).env_steps_per_decision == 4
    assert wrappers.make_scheme("maple").action_dims == (2 + 4,)        # (one-hot loc / ins, params)
    assert wrappers.make_scheme("maple").env_steps_per_decision == 2    # AR 2
    assert wrappers.make_scheme("maple_force").action_dims == (2 + 3,)
    assert wrappers.make_scheme("maple_force").env_steps_per_decision == 1
    with pytest.raises(ValueError, match="unknown scheme 'ppo'; allowed: s2p"):
        wrappers.make_scheme("ppo")
    with pytest.raises(ValueError, match="outside dims"):
        wrappers.Primitive(wrappers.XY_R, options=(wrappers.ALL, wrappers.Z))


def test_commands_mask_the_primitive_components():
    env = make_env()
    senv = wrappers.SchemeEnv(env, wrappers.make_scheme("s2p_force"))
    np.testing.assert_allclose(senv.command(0, jnp.array([0.1, 0.2, 0.3]), (0, 1, 3)), [0.1, 0.2, 0, 0.3])
    np.testing.assert_allclose(senv.command(1, jnp.array([-0.5]), (2,)), [0, 0, -0.5, 0])
    planned = wrappers.SchemeEnv(env, wrappers.make_scheme("drqv2_planned"))
    a = jnp.array([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(planned.command(0, a, (0, 1, 3)), [0.1, 0.2, 0, 0.4])
    np.testing.assert_allclose(planned.command(0, a, (2,)), [0, 0, 0.3, 0])


def test_maple_commands_execute_the_chosen_option():
    """(one-hot, params): location commands (x, y, z, r) (force: (x, y, 0, r)) from the
    params, insertion (0, 0, z, 0) from the first param; the argmax of the one-hot picks."""
    env = make_env()
    maple = wrappers.SchemeEnv(env, wrappers.make_scheme("maple"))
    sub = maple.scheme.streams[0].sub_steps[0]
    p = [0.1, -0.2, 0.3, -0.4]
    np.testing.assert_allclose(maple.command(0, jnp.array([1.0, 0.0, *p]), sub), p)
    np.testing.assert_allclose(maple.command(0, jnp.array([0.0, 1.0, *p]), sub), [0, 0, 0.1, 0])
    force = wrappers.SchemeEnv(env, wrappers.make_scheme("maple_force"))
    sub = force.scheme.streams[0].sub_steps[0]
    np.testing.assert_allclose(force.command(0, jnp.array([1.0, 0.0, 0.1, -0.2, 0.3]), sub), [0.1, -0.2, 0, 0.3])
    np.testing.assert_allclose(force.command(0, jnp.array([0.0, 1.0, 0.1, -0.2, 0.3]), sub), [0, 0, 0.1, 0])


def test_maple_steps_execute_the_chosen_command():
    """A MAPLE decision runs the chosen option's command for AR 2 steps: its (2, 4)
    commands are DrQ-v2's AR-2 commands of (x, y, z, r) or (0, 0, z, 0), and the physics
    (step_any, one compile) of insertion(z, junk) equals location (0, 0, z, 0)."""
    env = make_env()
    maple = wrappers.SchemeEnv(env, wrappers.make_scheme("maple"))
    drq = wrappers.SchemeEnv(env, wrappers.make_scheme("drqv2"))
    p = [0.6, -0.5, -0.7, 0.4]
    for one_hot, cmd in (([1.0, 0.0], p), ([0.0, 1.0], [0.0, 0.0, p[0], 0.0])):
        np.testing.assert_allclose(maple._commands(0, jnp.array(one_hot + p)), drq._commands(0, jnp.array(cmd)))
    s0 = maple.reset(jax.random.PRNGKey(3))
    step = jax.jit(lambda s, a: maple.step_any(s, jnp.int32(0), a))
    ins = step(s0, jnp.array([0.0, 1.0, -0.7, 0.9, -0.9, 0.9]))
    loc = step(s0, jnp.array([1.0, 0.0, 0.0, 0.0, -0.7, 0.0]))
    moved = step(s0, jnp.array([1.0, 0.0, 0.9, -0.9, -0.7, 0.9]))
    assert int(ins.frames) == 2
    np.testing.assert_allclose(np.asarray(ins.env.data.qpos), np.asarray(loc.env.data.qpos), atol=1e-6)
    assert np.abs(np.asarray(moved.env.data.qpos) - np.asarray(ins.env.data.qpos)).max() > 1e-3


def test_s2p_streams_share_one_frame_timeline_and_reset_fills_stack():
    env = make_env("square", observation="pixels", image_size=24)
    senv = wrappers.SchemeEnv(env, wrappers.make_scheme("s2p"))
    state = jax.jit(senv.reset)(jax.random.PRNGKey(0))
    stack0 = np.asarray(state.obs)
    assert stack0.shape == (3, 24, 24, 3) and stack0.dtype == np.uint8
    assert np.all(stack0 == stack0[:1]), "reset fills the stack with the first frame"
    loc = jax.jit(lambda s: senv.step_stream(s, 0, jnp.array([1.0, 0.0, -1.0, 0.0])))(state)
    o_ins = np.asarray(loc.obs)
    np.testing.assert_array_equal(o_ins[:2], stack0[1:])       # shifted window
    assert np.abs(o_ins[2].astype(int) - o_ins[1]).sum() > 0    # the peg moved: new frame
    ins = jax.jit(lambda s: senv.step_stream(s, 1, jnp.array([-1.0])))(loc)
    np.testing.assert_array_equal(np.asarray(ins.obs)[:2], o_ins[1:])
    assert int(ins.frames) == 2 and not bool(ins.first)
    # step_any (traced stream, padded action; one physics copy) is the same step;
    # the padding of the 1-D insertion action is ignored.
    step_any = jax.jit(senv.step_any)
    loc2 = step_any(state, jnp.int32(0), jnp.array([1.0, 0.0, -1.0, 0.0]))
    ins2 = step_any(loc2, jnp.int32(1), jnp.array([-1.0, 0.9, 0.9, 0.9]))
    for a, b in ((loc, loc2), (ins, ins2)):
        np.testing.assert_allclose(np.asarray(b.env.data.qpos), np.asarray(a.env.data.qpos), atol=1e-5)
        assert np.abs(np.asarray(b.obs, float) - np.asarray(a.obs, float)).mean() < 0.5
        assert int(b.frames) == int(a.frames)


def test_step_any_needs_primitives_of_equal_length():
    env = make_env()
    uneven = wrappers.Scheme("uneven", (wrappers.Primitive(wrappers.ALL, repeat=3),
                                        wrappers.Primitive(wrappers.Z)))
    senv = wrappers.SchemeEnv(env, uneven)
    assert not senv.uniform and wrappers.SchemeEnv(env, wrappers.make_scheme("s2p")).uniform
    with pytest.raises(ValueError, match="different numbers of env steps"):
        senv.step_any(senv.reset(jax.random.PRNGKey(0)), jnp.int32(0), jnp.zeros(4))


def test_done_episode_is_frozen_until_auto_reset():
    env = make_env()
    senv = wrappers.SchemeEnv(env, wrappers.make_scheme("s2p"))
    state = senv.reset(jax.random.PRNGKey(1))
    state = state.replace(done=jnp.ones((), bool), reward=jnp.float32(10.0))
    after = jax.jit(lambda s: senv.step_stream(s, 0, jnp.ones(4)))(state)
    np.testing.assert_array_equal(np.asarray(after.env.data.qpos), np.asarray(state.env.data.qpos))
    assert float(after.reward) == 10.0 and int(after.frames) == 0  # reward of the ending primitive kept
    fresh = jax.jit(senv.auto_reset)(after)
    assert bool(fresh.first) and not bool(fresh.done)
    assert not np.allclose(np.asarray(fresh.env.data.qpos), np.asarray(state.env.data.qpos))


def test_bad_configs_name_allowed_values():
    with pytest.raises(ValueError, match="unknown task 'hexagon'; allowed: square"):
        env_lib.EnvConfig(task="hexagon").validate()
    with pytest.raises(ValueError, match="clearance 0.02 m out of range"):
        env_lib.EnvConfig(clearance=0.02).validate()
    with pytest.raises(ValueError, match="not a multiple"):
        wrappers.SchemeEnv(make_env(max_episode_steps=201), wrappers.make_scheme("s2p"))


def test_cli_errors_are_one_line(capsys):
    from experiments import oracle
    for argv, msg in [(["--task=hexagon"], "unknown task 'hexagon'; allowed: square"),
                      (["--num_envs=0"], "--num_envs=0 must be an integer in [1, 65536]")]:
        with pytest.raises(SystemExit) as e:
            oracle.main(argv)
        assert msg in str(e.value) and "\n" not in str(e.value)


def test_action_repeat_runs_the_primitive_n_times_and_sums_reward():
    env = make_env()
    single = wrappers.SchemeEnv(env, wrappers.make_scheme("single"))
    repeated = wrappers.SchemeEnv(env, wrappers.make_scheme("drqv2"))  # AR 2
    a = jnp.array([0.5, -0.3, -0.8, 0.2])
    s0 = single.reset(jax.random.PRNGKey(4))
    one = jax.jit(lambda s: single.step_stream(s, 0, a))
    s1 = one(s0)
    s2 = one(s1)
    r = jax.jit(lambda s: repeated.step_stream(s, 0, a))(s0)
    assert int(r.frames) == 2
    np.testing.assert_allclose(np.asarray(r.env.data.qpos), np.asarray(s2.env.data.qpos), atol=1e-5)
    np.testing.assert_allclose(float(r.reward), float(s1.reward) + float(s2.reward), rtol=1e-5)
    # the stack is pushed once per primitive, not per repeat
    np.testing.assert_array_equal(np.asarray(r.obs)[:2], np.asarray(s0.obs)[1:])


def test_oracle_checks_the_scheme_names_before_importing_mujoco():
    from experiments import oracle
    assert oracle.SCHEME_NAMES == wrappers.SCHEME_NAMES      # its copy, for a flag check without MuJoCo
