"""S2P-SAC (the SAC family, s2p_jax/agents/sac.py): losses vs numpy, the
temperature's direction, seeds, the train loop, the CLI and learning the toy task."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import toy_pixel_env as T
from test_learner_agent import OBS, _batch, _filled_replay, np_mlp, np_q, np_trunk
from s2p_jax.agents import drqv2_core, s2p_sac, sac
from s2p_jax.agents.sac import SACConfig

CFG = SACConfig(batch_size=5, channels=(4, 8), feature_dim=8, hidden_dims=(16, 12))


def np_policy(p, h, eps, bounds=(-10.0, 2.0)):
    """tanh-Gaussian sample and log-prob by the change of variables, in float64."""
    out = np_mlp(p["policy"], np_trunk(p["trunk"], h))
    d = out.shape[-1] // 2
    mu, log_std = out[:, :d], np.tanh(out[:, d:])
    log_std = bounds[0] + 0.5 * (bounds[1] - bounds[0]) * (log_std + 1)
    u = mu + np.exp(log_std) * eps
    logp = (-0.5 * ((u - mu) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
            - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    return np.tanh(u), logp


@pytest.fixture
def setup():
    spec = s2p_sac.make_spec(OBS, config=CFG)
    state = s2p_sac.init(jax.random.key(0), spec)
    other = s2p_sac.init(jax.random.key(1), spec)
    # a target unlike the online critic, temperatures unlike each other and not the init
    state = state.replace(target_critic=other.params["critic"],
                          params={**state.params, "log_alpha": jnp.log(jnp.array([0.3, 0.05]))})
    return spec, state, _batch(np.random.default_rng(0), spec, 5)


def _eps(key, spec, b):
    keys = jax.random.split(key, spec.num_streams)
    return [np.asarray(jax.random.normal(keys[s], (b, d)), np.float64)
            for s, d in enumerate(spec.action_dims)]


def test_make_spec_keeps_the_cli_config_and_adds_sac_defaults():
    spec = s2p_sac.make_spec(OBS, config=drqv2_core.DrQV2Config(batch_size=7, lr=3e-4))
    assert isinstance(spec.config, SACConfig) and spec.action_dims == (4, 1)
    assert (spec.config.batch_size, spec.config.lr, spec.config.init_temperature) == (7, 3e-4, 0.1)
    state = s2p_sac.init(jax.random.key(0), spec)
    np.testing.assert_allclose(np.exp(state.params["log_alpha"]), [0.1, 0.1], rtol=1e-6)
    np.testing.assert_array_equal(sac.target_entropy(spec), [-4.0, -1.0])
    bad = dataclasses.replace(spec, config=dataclasses.replace(spec.config, target_entropy=(-1.0,)))
    with pytest.raises(ValueError, match="one value per stream"):
        sac.target_entropy(bad)


def test_squashed_sample_log_prob_matches_change_of_variables():
    rng = np.random.default_rng(3)
    mu, log_std, eps = rng.normal(size=(3, 6, 2))
    a, logp = sac.squashed_sample(jnp.asarray(mu, jnp.float32), jnp.asarray(log_std, jnp.float32),
                                  jnp.asarray(eps, jnp.float32))
    u = mu + np.exp(log_std) * eps
    ref = (-0.5 * eps ** 2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    np.testing.assert_allclose(a, np.tanh(u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(logp, ref, rtol=1e-4, atol=1e-4)


def test_td_target_actor_and_temperature_losses_match_numpy(setup):
    spec, state, batch = setup
    f, a_max, b = spec.num_streams, max(spec.action_dims), 5
    p = state.params
    alpha = np.exp(np.asarray(p["log_alpha"], np.float64))
    actor = [jax.tree.map(np.asarray, p["actor"][s]) for s in range(f)]
    h = np.asarray(drqv2_core.encode(spec, p["encoder"], batch.obs), np.float64)
    h_next = np.asarray(drqv2_core.encode(spec, p["encoder"], batch.next_obs), np.float64)

    # y = R + disc * sum_s (min_k Qbar - alpha_s log pi_s)
    key = jax.random.key(7)
    y = sac.td_target(spec, p, state.target_critic, jnp.asarray(h_next, jnp.float32),
                      batch.reward, batch.discount, key)
    v = 0.0
    for s, eps in enumerate(_eps(key, spec, b)):
        a, logp = np_policy(actor[s], h_next[:, s], eps)
        q = np.minimum(*[np_q(state.target_critic, s, k, h_next[:, s], a, a_max) for k in range(2)])
        v = v + q - alpha[s] * logp
    np.testing.assert_allclose(y, batch.reward + batch.discount * v, rtol=1e-4, atol=1e-4)

    # L_pi = mean_B sum_s (alpha_s log pi_s - min_k Q_{s,k})
    key = jax.random.key(8)
    l_pi, logp_j = sac.actor_loss(spec, p["actor"], p["critic"], p["log_alpha"],
                                  jnp.asarray(h, jnp.float32), key)
    tot, logps = 0.0, []
    for s, eps in enumerate(_eps(key, spec, b)):
        a, logp = np_policy(actor[s], h[:, s], eps)
        q = np.minimum(*[np_q(p["critic"], s, k, h[:, s], a, a_max) for k in range(2)])
        tot, logps = tot + alpha[s] * logp - q, logps + [logp]
    np.testing.assert_allclose(l_pi, tot.mean(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(logp_j, np.stack(logps), rtol=1e-4, atol=1e-3)

    # L_alpha = sum_s mean_B -alpha_s (log pi_s + Hbar_s), and its gradient in log alpha
    target = np.array([-4.0, -1.0])
    la, g = jax.value_and_grad(sac.alpha_loss)(p["log_alpha"], logp_j, jnp.asarray(target, jnp.float32))
    gap = np.stack(logps) + target[:, None]
    np.testing.assert_allclose(la, (-alpha[:, None] * gap).mean(1).sum(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(g, -alpha * gap.mean(1), rtol=1e-4, atol=1e-4)


def test_temperature_follows_the_entropy_target():
    """An entropy below its target raises alpha; above it, alpha falls."""
    spec = s2p_sac.make_spec(OBS, config=CFG)
    rb = _filled_replay(spec)
    um = jax.jit(s2p_sac.update_many, static_argnums=4)
    for target, sign in [((50.0, 50.0), 1.0), ((-50.0, -50.0), -1.0)]:
        s = dataclasses.replace(spec, config=dataclasses.replace(CFG, target_entropy=target))
        st = s2p_sac.init(jax.random.key(0), s)
        out, m = um(st, rb, jax.random.key(1), 10_000, 3)
        moved = np.asarray(out.params["log_alpha"] - st.params["log_alpha"])
        assert (np.sign(moved) == sign).all(), (target, moved)
        assert all(np.isfinite(float(m[k])) for k in ("critic_loss", "actor_loss", "alpha_loss",
                                                      "entropy_0", "entropy_1"))


def test_vmapped_two_seed_update_equals_single():
    from test_train import vmapped_seeds_match_single
    spec = s2p_sac.make_spec(OBS, config=CFG)
    vmapped_seeds_match_single(s2p_sac, spec, _filled_replay(spec))


def test_act_samples_while_exploring_and_is_tanh_mean_in_eval():
    spec = s2p_sac.make_spec(OBS, config=CFG)
    st = s2p_sac.init(jax.random.key(0), spec)
    st = st.replace(params={**st.params, "actor": jax.tree.map(lambda x: x + 0.3, st.params["actor"])})
    obs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (6, *OBS), dtype=np.uint8))
    act = jax.jit(s2p_sac.act, static_argnums=2)
    h = drqv2_core.encode(spec, st.params["encoder"], obs)
    mu, _ = sac.actors(spec)[1].apply({"params": st.params["actor"][1]}, h)
    ev = act(st, obs, 1, jax.random.key(1), 10**6, False)
    np.testing.assert_allclose(ev, jnp.tanh(mu), rtol=1e-6)
    ex = act(st, obs, 1, jax.random.key(1), 10**6, True)
    assert ex.shape == (6, 1) and not np.allclose(ex, ev) and (np.abs(ex) <= 1).all()
    uni = act(st, obs, 0, jax.random.key(1), 0, True)                   # uniform phase
    assert uni.shape == (6, 4) and np.abs(uni).max() <= 1 and np.std(uni) > 0.3


def test_train_loop_runs_s2p_sac_without_host_transfers():
    from test_train import ENV, TINY_AGENT, guarded_chunk
    spec = s2p_sac.make_spec(ENV.obs_shape, 4, 1, dataclasses.replace(CFG, **TINY_AGENT))
    _, m, _ = guarded_chunk(ENV, s2p_sac, spec)
    assert (m["updates"] > 0).all() and (m["alpha_0"] > 0).all() and (m["alpha_1"] > 0).all()
    assert not np.allclose(m["alpha_0"], math.exp(math.log(0.1)), rtol=0, atol=1e-9)


def test_cli_builds_s2p_sac(tmp_path):
    from experiments import run
    cfg, _ = run.resolve(["--preset=smoke", "--method=s2p_sac", f"--logdir={tmp_path}/x"])
    from experiments import training
    scheme = training.make_scheme(cfg)
    spec = training.make_spec(cfg, scheme)
    assert isinstance(spec.config, SACConfig) and spec.num_streams == 2
    assert spec.config.batch_size == cfg.agent.batch_size and spec.config.lr == cfg.agent.lr
    assert not hasattr(spec.config, "utd")     # one UTD: TrainConfig's (the run's agent.utd)


def test_s2p_sac_learns_toy_insertion():
    """The toy task of test_learner_learning (same budget and threshold), S2P-SAC."""
    import test_learner_learning as L
    history = L._learn("s2p", agent=SACConfig.of(L.AGENT))
    assert max(h[1] for h in history) >= L.THRESHOLD, history
