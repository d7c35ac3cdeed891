"""Curriculum domain randomisation (mjx_envs/randomize.py) in the env, the train loop and the CLI.

CPU, tiny: 16-pixel frames, a handful of envs. The MJX rollouts compile one
program without randomisation and one with it (the persistent compilation
cache of conftest.py makes re-runs fast); the train-loop plumbing is tested on
the toy env of test_train.py, the MJX run end to end in the slow test at the end.
"""
from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from mjx_envs import env as env_lib, randomize, render

DR = randomize.DomainRandomization()


@functools.lru_cache(maxsize=None)
def _env(dr: bool = True) -> env_lib.PegInHole:
    return env_lib.PegInHole(env_lib.EnvConfig(task="square", image_size=16, max_episode_steps=20,
                                               domain_randomization=DR if dr else None))


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


@functools.lru_cache(maxsize=None)
def _sampler():
    env = _env()
    return jax.jit(jax.vmap(env.sample_randomization, in_axes=(0, None)))


def _samples(n: int, strength: float, seed: int = 0):
    return _sampler()(jax.random.split(jax.random.PRNGKey(seed), n), jnp.float32(strength))


# ------------------------------------------------------------------ curriculum

def test_curriculum_ramp_values():
    f = jax.jit(lambda x: randomize.curriculum_strength(x, 1000, 4000))
    got = [float(f(x)) for x in (0, 999, 1000, 2000, 3000, 5000, 10**7)]
    assert got == [0.0, 0.0, 0.0, 0.25, 0.5, 1.0, 1.0]
    step = [float(randomize.curriculum_strength(x, 500, 0)) for x in (0, 499, 500, 501)]
    assert step == [0.0, 0.0, 1.0, 1.0]                                      # ramp 0: a step
    assert float(randomize.curriculum_strength(10, 0, 0)) == 1.0
    assert randomize.curriculum_strength(np.int32(7), 0, 14).dtype == jnp.float32


def test_bad_ranges_are_rejected():
    with pytest.raises(ValueError, match="friction"):
        randomize.DomainRandomization(friction=(1.2, 1.5)).validate()          # must contain the default
    with pytest.raises(ValueError, match="joint_damping"):
        env_lib.EnvConfig(domain_randomization=randomize.DomainRandomization(joint_damping=-1.0)).validate()
    with pytest.raises(ValueError, match="no domain randomisation ranges"):
        _env(dr=False).sample_randomization(jax.random.PRNGKey(0), 0.5)


# ------------------------------------------------------------------ sampling

def test_strength_zero_samples_are_exactly_the_defaults():
    env = _env()
    params, dyn = _samples(8, 0.0)
    want_p = render.default_render_params(env.render_tables)
    want_d = randomize.default_dynamics(env.mjx_model, env.config.osc)
    for i in range(8):
        assert _leaves_equal(jax.tree.map(lambda x: x[i], params), want_p)
        assert _leaves_equal(jax.tree.map(lambda x: x[i], dyn), want_d)
    np.testing.assert_array_equal(want_d.pair_friction, env.mj_model.pair_friction.astype(np.float32))
    np.testing.assert_array_equal(want_d.osc_kp, [400.0, 400.0])


def _check_within(sample, lo, hi, atol=1e-6):
    s, lo, hi = (np.asarray(x, np.float64) for x in (sample, lo, hi))
    assert np.all(s >= lo - atol) and np.all(s <= hi + atol), (s.min(), s.max(), lo.min(), hi.max())


@pytest.mark.parametrize("strength", [1.0, 0.5])
def test_samples_lie_in_their_ranges_and_differ_across_envs(strength):
    env = _env()
    n = 64
    params, dyn = _samples(n, strength)
    rng = randomize.ranges(env.render_tables, env.mj_model, env.config.osc, env.joint_inertia, DR, strength)
    p0 = render.default_render_params(env.render_tables)
    d0 = randomize.default_dynamics(env.mjx_model, env.config.osc)
    for name in ("light_diffuse", "ambient", "head_diffuse", "rgb", "cam_pos", "cam_rot", "fovy"):
        _check_within(getattr(params, name), *rng[name])
    for name in ("pair_friction", "dof_damping", "osc_kp", "action_gain"):
        _check_within(getattr(dyn, name), *rng[name])
    L = np.asarray(params.light_dir) / np.linalg.norm(np.asarray(params.light_dir), axis=-1, keepdims=True)
    tilt = np.arccos(np.clip(L @ np.asarray(p0.light_dir), -1, 1))
    assert tilt.max() <= rng["light_tilt_rad"][1] + 1e-5 and tilt.max() > 0.5 * rng["light_tilt_rad"][1]
    # every randomised quantity differs between envs and moves off its default in every env
    for tree, default in ((params, p0), (dyn, d0)):
        for name in [f.name for f in dataclasses.fields(tree)]:
            x, x0 = np.asarray(getattr(tree, name)), np.asarray(getattr(default, name))
            if name == "pair_friction":                      # only the sliding columns vary
                x, x0 = x[..., :2], x0[..., :2]
            if name == "head_diffuse":                        # grey: one value per env
                x, x0 = x[..., :1], x0[..., :1]
            assert np.all(np.std(x.reshape(n, -1), axis=0) > 0), name
            assert np.all(np.any((x != x0).reshape(n, -1), axis=1)), name
    # one friction factor per env (one material pair), spin / roll columns untouched
    fr = np.asarray(dyn.pair_friction)
    np.testing.assert_allclose(fr[:, :, 0], fr[:, :1, 0].repeat(fr.shape[1], 1), rtol=1e-6)
    np.testing.assert_array_equal(fr[:, :, 2:], np.broadcast_to(np.asarray(d0.pair_friction)[:, 2:], fr[:, :, 2:].shape))
    # one colour draw per material: geoms of one default colour (the four hole walls) stay alike
    walls = [i for i, g in enumerate(env.render_tables.geom_ids)
             if env.mj_model.geom(int(g)).name.startswith("hole_wall_")]
    rgb = np.asarray(params.rgb)
    assert len(walls) == 4 and np.all(rgb[:, walls] == rgb[:, walls[:1]])


def test_strength_scales_the_offsets_linearly():
    """The same keys at strength 0.5 land half-way between the default and the strength-1 draw."""
    env = _env()
    p0 = render.default_render_params(env.render_tables)
    d0 = randomize.default_dynamics(env.mjx_model, env.config.osc)
    (p1, d1), (ph, dh) = _samples(16, 1.0, seed=3), _samples(16, 0.5, seed=3)
    for full, half, default, skip in ((p1, ph, p0, {"rgb", "light_dir"}), (d1, dh, d0, set())):
        for f in dataclasses.fields(full):
            if f.name in skip:
                continue
            a, h, o = (np.asarray(getattr(t, f.name), np.float64) for t in (full, half, default))
            np.testing.assert_allclose(h, o + 0.5 * (a - o), rtol=1e-6, atol=1e-6, err_msg=f.name)
    # light: the tilt's tangent halves (the offset is added in the tangent plane)
    off1 = np.asarray(p1.light_dir) - np.asarray(p0.light_dir)
    offh = np.asarray(ph.light_dir) - np.asarray(p0.light_dir)
    np.testing.assert_allclose(offh, 0.5 * off1, atol=1e-6)


# ------------------------------------------------------------------ env

ACTIONS = jnp.tile(jnp.array([1.0, 0.3, -1.0, 0.5]), (6, 1))   # slide over the fixture top, pressing down
BATCH = 5                                                       # one batch size: one compile per program


@functools.lru_cache(maxsize=None)
def _rollout(dr: bool):
    """jit(vmap(reset-state -> 6 steps)); one compile per DR structure, reused for every state."""
    env = _env()

    def roll(state):
        def body(st, a):
            st = env.step(st, a)
            return st, (st.obs, st.reward, st.data.qpos, st.metrics["contact_force"])
        return jax.lax.scan(body, state, ACTIONS)[1]
    return jax.jit(jax.vmap(roll))


def _stack(states):
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


def _close_frames(a, b, max_fraction=0.01):
    """uint8 frames that differ in at most `max_fraction` of their values (1-ulp pose changes
    can move an edge pixel); strength 1 changes far more (see below)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype == np.uint8
    assert np.mean(a != b) <= max_fraction, np.mean(a != b)


def test_strength_zero_env_equals_no_randomisation():
    """Strength 0 samples exactly the defaults (test above); the env built on them matches the
    env without randomisation to float rounding. Not bit for bit: the two are different XLA
    programs, and XLA orders even the reset's IK (which randomisation does not touch)
    differently, measured 1-2 ulp in qpos (see randomize's module doc)."""
    env = _env()
    keys = jax.random.split(jax.random.PRNGKey(5), BATCH)
    plain = jax.jit(jax.vmap(env.reset))(keys)
    dr_reset = jax.jit(jax.vmap(lambda k, s: env.reset(k, dr_strength=s), in_axes=(0, None)))
    zero, full = dr_reset(keys, jnp.float32(0.0)), dr_reset(keys, jnp.float32(1.0))   # one compile
    assert not any(k.startswith("dr_") for k in plain.info)               # off: no new info keys
    assert set(randomize.Dynamics.INFO_KEYS) <= set(zero.info)
    assert _leaves_equal(plain.info["render_params"], zero.info["render_params"])
    _close_frames(plain.obs, zero.obs)
    for a, b in zip(jax.tree.leaves((plain.data.qpos, plain.reward, plain.metrics)),
                    jax.tree.leaves((zero.data.qpos, zero.reward, zero.metrics)), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=0, atol=1e-5)
    # full strength: same start pose (the DR key is folded off the reset key), other pixels
    np.testing.assert_allclose(plain.data.qpos, full.data.qpos, rtol=0, atol=1e-5)
    assert np.mean(np.asarray(plain.obs) != np.asarray(full.obs)) > 0.3
    # stepping (pressing down and sliding) from the same start
    obs_a, rew_a, q_a, f_a = _rollout(False)(plain)
    obs_b, rew_b, q_b, f_b = _rollout(True)(zero)
    _close_frames(obs_a, obs_b)
    np.testing.assert_allclose(q_a, q_b, rtol=0, atol=1e-5)
    np.testing.assert_allclose(rew_a, rew_b, rtol=0, atol=1e-4)
    np.testing.assert_allclose(f_a, f_b, rtol=1e-3, atol=1e-3)
    assert float(np.abs(np.asarray(q_a[:, -1]) - np.asarray(q_a[:, 0])).max()) > 1e-3   # it moved


def test_each_dynamics_field_reaches_the_physics_per_env():
    """One batch, one compiled program: env 0 default, envs 1-4 each with one field at its range's edge."""
    env = _env()
    d0 = randomize.default_dynamics(env.mjx_model, env.config.osc)
    hi = {k: v[1] for k, v in randomize.ranges(None, env.mj_model, env.config.osc, env.joint_inertia, DR).items()}
    variants = [d0, d0.replace(pair_friction=jnp.asarray(hi["pair_friction"], jnp.float32)),   # the ranges' edges
                d0.replace(dof_damping=jnp.asarray(hi["dof_damping"], jnp.float32)),
                d0.replace(osc_kp=d0.osc_kp * DR.osc_kp[0]),
                d0.replace(action_gain=d0.action_gain * DR.action_gain[0])]
    # peg tip 1 mm above the fixture top, 30 mm off the hole: the actions press and slide it
    start = jax.jit(lambda dyn: env.state_at(jnp.array([0.03, 0.0, 0.001]), jnp.float32(0.0), dynamics=dyn))
    states = _stack([start(v) for v in variants])
    _, _, qpos, force = (np.asarray(x) for x in _rollout(True)(states))
    assert force[0].max() > 1.0, "the default peg touches the fixture top"
    for i, name in enumerate(["friction", "damping", "kp", "action gain"], start=1):
        assert np.abs(qpos[i] - qpos[0]).max() > 1e-3, name        # > 1 mrad in 6 steps (measured 3-7)
    # each env keeps its own model (Playground-style): env 0 of the mixed batch steps as
    # in a batch of default envs
    plain = _stack([start(d0)] * BATCH)
    np.testing.assert_array_equal(qpos[0], np.asarray(_rollout(True)(plain)[2])[BATCH - 1])


# ------------------------------------------------------------------ train loop (toy env)

@struct.dataclass
class CurriculumToy:
    """test_train's toy env with curriculum resets: it records the frames each reset was given."""

    toy: object
    reset_frames: jax.Array

    obs = property(lambda self: self.toy.obs)
    reward = property(lambda self: self.toy.reward)
    done = property(lambda self: self.toy.done)
    first = property(lambda self: self.toy.first)
    frames = property(lambda self: self.toy.frames)


def _toy_env():
    import test_train as tt

    def reset(rng, frames):
        return CurriculumToy(tt.toy_reset(rng), jnp.asarray(frames, jnp.int32))

    def auto_reset(state, frames):
        fresh = reset(state.toy.rng, frames)
        return jax.tree.map(lambda a, b: jnp.where(state.done, a, b), fresh, state)

    env = dataclasses.replace(
        tt.ENV, reset=reset, auto_reset=auto_reset,
        step_stream=lambda s, stream, a: s.replace(toy=tt.toy_step_stream(s.toy, stream, a)),
        success=lambda s: s.toy.succ, reset_takes_frames=True,
        eval_reset=lambda rng: CurriculumToy(tt.toy_reset(rng), jnp.int32(-1)),
        diagnostics=lambda s: {"reset_frames": s.reset_frames.astype(jnp.float32)})
    return tt, env


def test_train_loop_resets_at_the_nominal_frames_and_evaluates_with_eval_reset():
    tt, env = _toy_env()
    from s2p_jax import train
    from s2p_jax.agents import s2p_drqv2
    st, m, ev = tt.guarded_chunk(env, s2p_drqv2, tt.SPEC)            # 3 chunks, the last one guarded
    per_iter = tt.TCFG.num_envs * env.frames_per_decision
    iters = int(st.iteration)
    got = np.asarray(st.seeds.env.reset_frames)                     # (seeds, envs)
    assert iters == 3 * tt.TCFG.chunk_iters and (m["updates"] > 0).all()
    # every episode started at a vector step's nominal frame count; all envs have been reset
    assert np.all(got % per_iter == 0) and np.all(got > 0) and np.all(got <= iters * per_iter)
    assert np.asarray(ev["eval_reset_frames"]).tolist() == [-1.0] * tt.TCFG.num_seeds
    # init resets at frames 0
    init, _, _ = train.make_train(env, s2p_drqv2, tt.SPEC, tt.TCFG)
    st0 = jax.jit(init)(train.seed_keys(0, tt.TCFG.num_seeds))
    assert np.all(np.asarray(st0.seeds.env.reset_frames) == 0)


# ------------------------------------------------------------------ CLI

def _tiny():
    from test_train_run import TINY      # the smoke preset shrunk (16 px, 2 envs, 160 frames)
    return list(TINY)


@pytest.mark.parametrize("flags, message", [
    # errors name the flag by its dotted name, also when the bare alias was typed
    (["--domain_randomization=true", "--dr_ramp_frames=-1"], "--env.dr_ramp_frames=-1 must be a non-negative integer"),
    (["--domain_randomization=true", "--env.dr_start_frames=-5"], "--env.dr_start_frames=-5 must be a non-negative integer"),
    (["--dr_start_frames=100"], "--env.dr_start_frames=100 sets the randomisation curriculum; it needs "
                                "--env.domain_randomization (now false)"),
    (["--env.no_domain_randomization", "--dr_ramp_frames=5"], "it needs --env.domain_randomization (now false)"),
])
def test_bad_dr_flags_one_line(flags, message, tmp_path):
    from experiments import run, validate
    with pytest.raises(validate.UsageError) as e:
        run.resolve(_tiny() + flags + [f"--logdir={tmp_path}/x"])
    assert message in str(e.value) and "\n" not in str(e.value)


def test_bad_dr_bool_is_a_one_line_error(tmp_path):
    from experiments import run, validate
    with pytest.raises(validate.UsageError) as e:
        run.resolve(_tiny() + ["--domain_randomization=maybe", f"--logdir={tmp_path}/x"])
    msg = str(e.value.code)
    assert "--domain_randomization='maybe' is not a boolean; allowed: true, false" in msg and "\n" not in msg


def test_dr_flags_resolve_presets_and_resume_config(tmp_path):
    from experiments import config, presets, run, validate
    cfg, _ = run.resolve(_tiny() + [f"--logdir={tmp_path}/a"])
    assert (cfg.domain_randomization, cfg.eval_domain_randomization) == (False, False)
    assert run.domain_randomization(cfg) is None
    cfg, _ = run.resolve(_tiny() + ["--domain_randomization", f"--logdir={tmp_path}/b"])
    assert cfg.domain_randomization and (cfg.dr_start_frames, cfg.dr_ramp_frames) == (0, 2_000)
    assert run.domain_randomization(cfg) == DR
    assert float(run.dr_strength(cfg, 500)) == 0.25
    s2r, _ = run.resolve(["--preset=sim2real", f"--logdir={tmp_path}/c"])
    assert (s2r.method, s2r.domain_randomization, s2r.dr_ramp_frames) == ("svea", True, 30_000)
    assert all("--method=svea" in c for c in presets.commands("sim2real"))
    # --resume: the saved run's flags rule; a run saved before the flags existed has DR off
    d = tmp_path / "old"
    d.mkdir()
    flat = config.flat_view(config.to_json(cfg))     # config.json's "run" as older runs wrote it
    saved = {k: v for k, v in flat.items() if not k.startswith(("dr_", "domain_", "eval_dom"))}
    (d / "config.json").write_text(json.dumps({"run": saved}))
    old, _ = run.resolve(["--resume", f"--logdir={d}"])
    assert not old.domain_randomization
    (d / "config.json").write_text(json.dumps({"run": config.to_json(cfg)}))
    new, _ = run.resolve(["--resume", f"--logdir={d}"])
    assert new.domain_randomization and new.dr_ramp_frames == 2_000
    with pytest.raises(validate.UsageError, match="--env.domain_randomization=False differs"):
        run.resolve(["--resume", f"--logdir={d}", "--domain_randomization=false"])


def test_cli_wires_the_curriculum_into_training_resets_and_keeps_eval_clean(tmp_path):
    """run.build with --domain_randomization: training resets take the frames and carry
    per-env dynamics; eval resets are the default scene unless --eval_domain_randomization.
    (Abstract evaluation only: the loop's use of reset_takes_frames is tested above, the
    strength formula and config resolution in the tests before; a full DR run was 3 min of CI.)"""
    from experiments import run
    flags = _tiny() + ["--method=svea", "--domain_randomization=true", "--dr_ramp_frames=120",
                       "--dr_start_frames=40"]
    key = jax.random.PRNGKey(0)

    def info_keys(fn, *args):
        return {k for k in jax.eval_shape(fn, *args).env.info if k.startswith("dr_")}
    cfg, _ = run.resolve(flags + [f"--logdir={tmp_path}/a"])
    fns = run.build(cfg).env_fns
    assert fns.reset_takes_frames
    assert info_keys(fns.reset, key, jnp.int32(100)) == {"dr_pair_friction", "dr_dof_damping",
                                                          "dr_osc_kp", "dr_action_gain"}
    assert info_keys(fns.eval_reset, key) == set()
    assert float(run.dr_strength(cfg, 100)) == 0.5 and float(run.dr_strength(cfg, 400)) == 1.0
    cfg, _ = run.resolve(flags + ["--eval_domain_randomization=true", f"--logdir={tmp_path}/b"])
    assert len(info_keys(run.build(cfg).env_fns.eval_reset, key)) == 4
    cfg, _ = run.resolve(_tiny() + ["--method=svea", f"--logdir={tmp_path}/c"])
    fns = run.build(cfg).env_fns
    assert not fns.reset_takes_frames and fns.eval_reset is None
    assert info_keys(fns.reset, key) == set()
