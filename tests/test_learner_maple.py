"""MAPLE (s2p_jax/agents/maple.py): target, policy and temperature losses vs numpy,
the temperatures' direction, acting, seeds, the train loop, the CLI and learning the toy task."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import toy_pixel_env as T
from test_learner_agent import OBS, _batch, _filled_replay, np_mlp, np_q, np_trunk
from test_learner_sac import np_policy
from s2p_jax.agents import drqv2_core, maple
from s2p_jax.agents.maple import MAPLEConfig

CFG = MAPLEConfig(batch_size=8, channels=(4, 8), feature_dim=8, hidden_dims=(16, 12))
K, P = 2, 4
# jitted (spec static): compiled once and kept in the persistent cache, where op-by-op
# eager calls compile every small op again in each process (~10 s for one init)
init = jax.jit(maple.init, static_argnums=1)
encode = jax.jit(drqv2_core.encode, static_argnums=0)


def np_logits(task, h):
    return np.clip(np_mlp(task["policy"], np_trunk(task["trunk"], h)), -10.0, 10.0)


def np_log_softmax(x):
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


def np_all_params(actor, h, eps):
    """Every primitive's tanh-Gaussian sample and log-prob: (K, B, P), (K, B)."""
    out = [np_policy(jax.tree.map(lambda x: np.asarray(x)[k], actor["param"]), h, eps[k]) for k in range(K)]
    return np.stack([a for a, _ in out]), np.stack([lp for _, lp in out])


def np_qmin(critic, h, action):
    return np.minimum(*[np_q(critic, 0, j, h, action, K + P) for j in range(2)])


@pytest.fixture
def setup():
    spec = maple.make_spec(OBS, K + P, CFG)
    state = init(jax.random.key(0), spec)
    other = init(jax.random.key(1), spec)
    # a target unlike the online critic, temperatures unlike each other and not the init
    state = state.replace(target_critic=other.params["critic"],
                          params={**state.params, "log_alpha": jnp.log(jnp.array([0.3, 0.05]))})
    return spec, state, _batch(np.random.default_rng(0), spec, CFG.batch_size)


def test_make_spec_initial_temperatures_and_entropy_targets():
    spec = maple.make_spec(OBS, 6, drqv2_core.DrQV2Config(batch_size=7, lr=3e-4, channels=(4, 8), feature_dim=8,
                                                      hidden_dims=(16, 12)))
    assert isinstance(spec.config, MAPLEConfig) and spec.action_dims == (6,) and spec.num_streams == 1
    assert (spec.config.batch_size, spec.config.lr, spec.config.one_hot_factor) == (7, 3e-4, 0.5)
    state = init(jax.random.key(0), spec)
    np.testing.assert_allclose(np.exp(state.params["log_alpha"]), [0.1, 0.1], rtol=1e-6)
    np.testing.assert_allclose(maple.target_entropy(spec), [0.5 * math.log(2), -4.0], rtol=1e-6)
    np.testing.assert_allclose(maple.target_entropy(maple.make_spec(OBS, 5)), [0.5 * math.log(2), -3.0])
    assert jax.tree.leaves(state.params["actor"]["param"])[0].shape[0] == 2      # one network per primitive
    with pytest.raises(ValueError, match="no params"):
        maple.make_spec(OBS, 2)


def test_td_target_policy_and_temperature_losses_match_numpy(setup):
    spec, state, batch = setup
    b = CFG.batch_size
    p = state.params
    alpha_s, alpha_p = np.exp(np.asarray(p["log_alpha"], np.float64))
    actor = jax.tree.map(np.asarray, p["actor"])
    h = np.asarray(encode(spec, p["encoder"], batch.obs), np.float64)[:, 0]
    h_next = np.asarray(encode(spec, p["encoder"], batch.next_obs), np.float64)[:, 0]
    rows = np.arange(b)

    # y = R + disc (min_j Qbar_j(h', k', a') - alpha_p log pi_p(a') - alpha_s log pi_s(k'))
    key = jax.random.key(7)
    y = jax.jit(maple.td_target, static_argnums=0)(spec, p, state.target_critic, jnp.asarray(h_next[:, None], jnp.float32),
                        batch.reward, batch.discount, key)
    k_s, k_p = jax.random.split(key)
    logits = np_logits(actor["task"], h_next)
    k = np.argmax(logits + np.asarray(jax.random.gumbel(k_s, (b, K)), np.float64), -1)
    assert 0 < k.sum() < b, "both primitives drawn: the test covers both"
    a, logp = np_all_params(actor, h_next, np.asarray(jax.random.normal(k_p, (K, b, P)), np.float64))
    act = np.concatenate([np.eye(K)[k], a[k, rows]], -1)
    v = (np_qmin(state.target_critic, h_next, act) - alpha_p * logp[k, rows]
         - alpha_s * np_log_softmax(logits)[rows, k])
    np.testing.assert_allclose(y, batch.reward + batch.discount * v, rtol=1e-4, atol=1e-4)

    # L_pi = mean_B sum_k pi_s(k) (alpha_p log pi_p(a_k) + alpha_s log pi_s(k) - min_j Q_j(h, k, a_k))
    key = jax.random.key(8)
    (l_pi, aux), g = jax.jit(jax.value_and_grad(maple.actor_loss, argnums=1, has_aux=True), static_argnums=0)(
        spec, p["actor"], p["critic"], p["log_alpha"], jnp.asarray(h[:, None], jnp.float32), key)
    log_pi_s = np_log_softmax(np_logits(actor["task"], h))
    a, logp = np_all_params(actor, h, np.asarray(jax.random.normal(key, (K, b, P)), np.float64))
    q = np.stack([np_qmin(p["critic"], h, np.concatenate([np.tile(np.eye(K)[i], (b, 1)), a[i]], -1))
                  for i in range(K)], 1)                                              # (B, K)
    per = alpha_p * logp.T + alpha_s * log_pi_s - q
    np.testing.assert_allclose(l_pi, (np.exp(log_pi_s) * per).sum(1).mean(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(aux[0], log_pi_s, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(aux[1], logp.T, rtol=1e-4, atol=1e-3)
    # the task policy learns through the pi_s weights, every parameter network through its Q
    assert all(np.abs(x).max() > 0 for x in jax.tree.leaves(g["task"]["policy"]["out"]))
    assert (np.abs(np.asarray(g["param"]["policy"]["out"]["kernel"])).reshape(K, -1).max(1) > 0).all()

    # L_alpha = -log alpha_s sg(E_k[log pi_s + Hs]) - log alpha_p sg(E_k[log pi_p + Hp]), and its gradient
    target = np.array([0.5 * math.log(2), -4.0])
    la, g = jax.jit(jax.value_and_grad(maple.alpha_loss))(p["log_alpha"], aux, jnp.asarray(target, jnp.float32))
    pi = np.exp(log_pi_s)
    gap = np.array([(pi * (log_pi_s + target[0])).sum(1).mean(), (pi * (logp.T + target[1])).sum(1).mean()])
    np.testing.assert_allclose(la, -(np.log([0.3, 0.05]) * gap).sum(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(g, -gap, rtol=1e-4, atol=1e-4)


def test_temperatures_follow_their_entropy_targets():
    """alpha rises while the entropy is below its target and falls above it; with the
    default targets each moves by the sign of (target - entropy)."""
    spec = maple.make_spec(OBS, K + P, CFG)
    rb = _filled_replay(spec)
    um = jax.jit(maple.update_many, static_argnums=4)
    for target, sign in [((10.0, 50.0), 1.0), ((-10.0, -50.0), -1.0), ((), None)]:
        s = dataclasses.replace(spec, config=dataclasses.replace(CFG, target_entropy=target))
        st = init(jax.random.key(0), s)
        out, m = um(st, rb, jax.random.key(1), 10_000, 3)
        moved = np.asarray(out.params["log_alpha"] - st.params["log_alpha"])
        if sign is None:
            gap = np.asarray(maple.target_entropy(s)) - np.array([m["entropy_s"], m["entropy_p"]])
            sign = np.sign(gap)
        assert (np.sign(moved) == sign).all(), (target, moved)
        assert 0 <= float(m["entropy_s"]) <= math.log(2) + 1e-6
        assert 0 <= float(m["ins_prob"]) <= 1 and 0 <= float(m["batch_ins_frac"]) <= 1
        assert all(np.isfinite(float(v)) for v in m.values())


def test_act_argmax_and_tanh_mean_in_eval_samples_while_exploring_uniform_at_first():
    spec = maple.make_spec(OBS, K + P, CFG)
    st = init(jax.random.key(0), spec)
    n = 64
    obs = jnp.asarray(np.random.default_rng(0).integers(0, 256, (n, *OBS), dtype=np.uint8))
    act = jax.jit(maple.act, static_argnums=2)
    h = encode(spec, st.params["encoder"], obs)
    logits, mu, _ = jax.jit(maple.heads, static_argnums=0)(spec, st.params["actor"], h)
    best = np.argmax(logits, -1)
    assert 0 < best.sum() < n, "the initial task policy prefers different primitives on different obs"
    ev = np.asarray(act(st, obs, 0, jax.random.key(1), 10**6, False))
    np.testing.assert_array_equal(ev[:, :K], np.eye(K)[best])
    np.testing.assert_allclose(ev[:, K:], np.tanh(np.asarray(mu))[best, np.arange(n)], rtol=1e-5, atol=1e-6)

    ex = np.asarray(act(st, obs, 0, jax.random.key(1), 10**6, True))
    k = np.argmax(ex[:, :K], -1)
    np.testing.assert_array_equal(ex[:, :K], np.eye(K)[k])
    assert (k != best).any() and (np.abs(ex[:, K:]) <= 1).all() and not np.allclose(ex[:, K:], ev[:, K:])
    # params come from the chosen primitive's network: with log_std at its lower bound
    # (std e^-10) a sample is tanh(mean) of the network of the sampled k
    out = st.params["actor"]["param"]["policy"]["out"]
    narrow = {"kernel": out["kernel"].at[..., P:].set(0.0), "bias": out["bias"].at[..., P:].set(-30.0)}
    st_n = st.replace(params={**st.params, "actor": {**st.params["actor"], "param": {
        **st.params["actor"]["param"], "policy": {**st.params["actor"]["param"]["policy"], "out": narrow}}}})
    ex = np.asarray(act(st_n, obs, 0, jax.random.key(1), 10**6, True))
    k = np.argmax(ex[:, :K], -1)
    assert (k != best).any()
    np.testing.assert_allclose(ex[:, K:], np.tanh(np.asarray(mu))[k, np.arange(n)], atol=1e-3)

    uni = np.asarray(act(st, obs, 0, jax.random.key(1), 0, True))                 # uniform phase
    ku = np.argmax(uni[:, :K], -1)
    np.testing.assert_array_equal(uni[:, :K], np.eye(K)[ku])
    assert 0.25 < ku.mean() < 0.75 and np.abs(uni[:, K:]).max() <= 1 and np.std(uni[:, K:]) > 0.4


def test_vmapped_two_seed_update_equals_single():
    from test_train import vmapped_seeds_match_single
    spec = maple.make_spec(OBS, K + P, dataclasses.replace(CFG, batch_size=5))
    vmapped_seeds_match_single(maple, spec, _filled_replay(spec))


def test_train_loop_runs_maple_without_host_transfers():
    """The compiled loop on test_train's toy env driven by one MAPLE decision: the chosen
    option's move, then a null insertion step that ends the decision (2 frames)."""
    from test_train import ENV, TINY_AGENT, guarded_chunk, toy_step_stream

    def maple_step(state, stream, action):
        return toy_step_stream(toy_step_stream(state, 0, T.maple_dxyz(action)), 1, jnp.zeros(1))

    env = dataclasses.replace(ENV, step_stream=maple_step, action_dims=(K + P,))
    spec = maple.make_spec(ENV.obs_shape, K + P, dataclasses.replace(CFG, **TINY_AGENT))
    st, m, _ = guarded_chunk(env, maple, spec)
    assert (m["updates"] > 0).all() and (m["alpha_s"] > 0).all() and (m["alpha_p"] > 0).all()
    assert not np.allclose(m["alpha_s"], 0.1, rtol=0, atol=1e-9)
    rb = st.seeds.replay
    written = np.asarray(rb.action)[:, :, :int(np.asarray(rb.pos).reshape(-1)[0])]
    live = written[~np.asarray(rb.last)[:, :, :written.shape[2]]]
    assert np.isin(live[:, :K], [0.0, 1.0]).all() and (live[:, :K].sum(-1) == 1).all()   # one-hot stored


@pytest.mark.parametrize("force, dims, steps, target_p", [(False, (6,), 2, -4.0), (True, (5,), 1, -3.0)])
def test_cli_builds_maple(tmp_path, force, dims, steps, target_p):
    from experiments import run
    cfg, _ = run.resolve(["--preset=smoke", "--method=maple", f"--force_penalty={force}",
                          f"--logdir={tmp_path}/x"])
    from experiments import training
    scheme = training.make_scheme(cfg)
    assert scheme.name == ("maple_force" if force else "maple") and scheme.action_dims == dims
    assert scheme.env_steps_per_decision == steps                  # AR 2, or 1 under the force penalty
    spec = training.make_spec(cfg, scheme)
    assert isinstance(spec.config, MAPLEConfig) and spec.config.batch_size == cfg.batch_size
    np.testing.assert_allclose(maple.target_entropy(spec), [0.5 * math.log(2), target_p], rtol=1e-6)


def test_maple_learns_toy_insertion():
    """The toy task of test_learner_learning (same budget, widths and threshold: >= 75%
    deterministic success within 26K frames), one decision = loc or ins, AR 2.
    Measured on this 2-core CPU: seed 0 reaches 0.91 at 18.2K frames (~55 s of
    training, ~70 s with the compile), seed 1 0.86 at 13.7K frames."""
    import test_learner_learning as L
    history = L._learn("maple", agent=MAPLEConfig.of(L.AGENT))
    assert max(h[1] for h in history) >= L.THRESHOLD, history
