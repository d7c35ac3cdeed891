"""Agent losses vs a plain-numpy forward pass, and seed-vmap equivalence."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2p_jax import replay as R
from s2p_jax.agents import drqv2, drqv2_core, s2p_drqv2
from s2p_jax.agents.drqv2_core import DrQV2Config

CFG = DrQV2Config(batch_size=5, channels=(4, 8), feature_dim=8, hidden_dims=(16, 12),
                  stddev_clips=(0.3, 0.2))
OBS = (3, 16, 16, 3)


# ------------------------------------------------------------ numpy forward

def np_conv(x, k, b):
    xp = np.pad(x, [(0, 0), (1, 1), (1, 1), (0, 0)])
    ho, wo = x.shape[1] // 2, x.shape[2] // 2
    out = np.zeros((x.shape[0], ho, wo, k.shape[-1]))
    for di in range(3):
        for dj in range(3):
            out += xp[:, di:di + 2 * ho:2, dj:dj + 2 * wo:2, :] @ k[di, dj]
    return out + b


def np_encoder(p, obs):
    b, s, h, w, c = obs.shape
    x = np.moveaxis(obs, 1, 3).reshape(b, h, w, s * c).astype(np.float64) / 255.0 - 0.5
    i = 0
    while f"conv_{i}" in p:
        x = np.maximum(np_conv(x, np.asarray(p[f"conv_{i}"]["kernel"], np.float64),
                               np.asarray(p[f"conv_{i}"]["bias"])), 0.0)
        i += 1
    return x.reshape(b, -1)


def np_dense(p, x):
    return x @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)


def np_trunk(p, h):
    x = np_dense(p["linear"], h)
    m, v = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return np.tanh((x - m) / np.sqrt(v + 1e-5) * np.asarray(p["ln"]["scale"]) + np.asarray(p["ln"]["bias"]))


def np_mlp(p, x):
    i = 0
    while f"hidden_{i}" in p:
        x = np.maximum(np_dense(p[f"hidden_{i}"], x), 0.0)
        i += 1
    return np_dense(p["out"], x)


def np_actor(p, h):
    return np.tanh(np_mlp(p["policy"], np_trunk(p["trunk"], h)))


def np_q(critic, s, k, h, a, a_max):
    """Q_{s,k}(h, a) from stacked critic params."""
    p = jax.tree.map(lambda x: np.asarray(x)[s], critic)
    f = np_trunk(p["trunk"], h)
    a = np.pad(a, [(0, 0), (0, a_max - a.shape[-1])])
    head = jax.tree.map(lambda x: x[k], p["heads"]["mlp"])
    return np_mlp(head, np.concatenate([f, a], -1))[:, 0]


def np_noisy(key, mu, std, clip):
    eps = np.clip(std * np.asarray(jax.random.normal(key, mu.shape), np.float64), -clip, clip)
    return np.clip(mu + eps, -1 + 1e-6, 1 - 1e-6)


# ------------------------------------------------------------ fixtures

def _batch(rng, spec, b):
    f = spec.num_streams
    obs = rng.integers(0, 256, size=(b, f, *spec.obs_shape), dtype=np.uint8)
    nxt = rng.integers(0, 256, size=(b, f, *spec.obs_shape), dtype=np.uint8)
    return R.Batch(obs=obs, action=rng.uniform(-1, 1, (b, spec.action_dim)).astype(np.float32),
                   reward=rng.normal(size=b).astype(np.float32),
                   discount=(0.99 ** 3 * rng.integers(0, 2, b)).astype(np.float32),
                   next_obs=nxt)


@pytest.fixture(params=["s2p", "drqv2"])
def setup(request):
    spec = (s2p_drqv2.make_spec(OBS, config=CFG) if request.param == "s2p"
            else drqv2.make_spec(OBS, 4, config=CFG))
    state = drqv2_core.init(jax.random.key(0), spec)
    other = drqv2_core.init(jax.random.key(1), spec)   # a target critic unlike the online one
    state = state.replace(target_critic=other.params["critic"])
    return spec, state, _batch(np.random.default_rng(0), spec, 5)


def test_encoder_matches_numpy(setup):
    spec, state, batch = setup
    h = np.asarray(drqv2_core.encode(spec, state.params["encoder"], batch.obs))
    want = np.stack([np_encoder(state.params["encoder"], batch.obs[:, s])
                     for s in range(spec.num_streams)], 1)
    np.testing.assert_allclose(h, want, rtol=1e-4, atol=1e-5)


def test_td_target_critic_and_actor_loss_match_numpy(setup):
    spec, state, batch = setup
    f, a_max, std = spec.num_streams, max(spec.action_dims), 0.5
    p = state.params
    h = np.asarray(drqv2_core.encode(spec, p["encoder"], batch.obs), np.float64)
    h_next = np.asarray(drqv2_core.encode(spec, p["encoder"], batch.next_obs), np.float64)
    key = jax.random.key(7)

    # TD target
    y = np.asarray(drqv2_core.td_target(spec, p, state.target_critic, jnp.asarray(h_next, jnp.float32),
                                    batch.reward, batch.discount, key, std))
    keys = jax.random.split(key, f)
    v = 0.0
    for s in range(f):
        mu = np_actor(jax.tree.map(np.asarray, p["actor"][s]), h_next[:, s])
        a = np_noisy(keys[s], mu, std, CFG.stddev_clips[s])
        v = v + np.minimum(*[np_q(state.target_critic, s, k, h_next[:, s], a, a_max) for k in range(2)])
    y_ref = batch.reward + batch.discount * v
    np.testing.assert_allclose(y, y_ref, rtol=1e-4, atol=1e-4)

    # critic loss: sum_k mean (sum_s Q_{s,k} - y)^2
    actions = drqv2_core.split_action(spec, jnp.asarray(batch.action))
    loss, qs = drqv2_core.critic_loss(spec, p["critic"], jnp.asarray(h, jnp.float32), actions, jnp.asarray(y_ref, jnp.float32))
    q_ref = np.array([[np_q(p["critic"], s, k, h[:, s], np.asarray(actions[s]), a_max) for k in range(2)]
                      for s in range(f)])                                          # (F, K, B)
    ref = sum(np.mean((q_ref[:, k].sum(0) - y_ref) ** 2) for k in range(2))
    np.testing.assert_allclose(loss, ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(qs, q_ref, rtol=1e-4, atol=1e-5)
    # the logged Q: the summed Q's mean, and (S2P) each stream's, which the loss does not pin
    m = drqv2_core.q_metrics(qs)
    assert sorted(m) == ["critic_q"] + [f"critic_q_{s}" for s in range(f) if f > 1]
    np.testing.assert_allclose(m["critic_q"], q_ref.sum(0).mean(), rtol=1e-4, atol=1e-5)
    for s in range(f if f > 1 else 0):
        np.testing.assert_allclose(m[f"critic_q_{s}"], q_ref[s].mean(), rtol=1e-4, atol=1e-5)

    # actor loss: -mean sum_s min_k Q_{s,k}(h_s, a~_s)
    key2 = jax.random.key(8)
    l_pi = drqv2_core.actor_loss(spec, p["actor"], p["critic"], jnp.asarray(h, jnp.float32), key2, std)
    keys = jax.random.split(key2, f)
    tot = 0.0
    for s in range(f):
        mu = np_actor(jax.tree.map(np.asarray, p["actor"][s]), h[:, s])
        a = np_noisy(keys[s], mu, std, CFG.stddev_clips[s])
        tot = tot + np.minimum(*[np_q(p["critic"], s, k, h[:, s], a, a_max) for k in range(2)])
    np.testing.assert_allclose(l_pi, -tot.mean(), rtol=1e-4, atol=1e-5)


def test_s2p_has_four_stacked_q_heads():
    spec = s2p_drqv2.make_spec(OBS, config=CFG)
    state = drqv2_core.init(jax.random.key(0), spec)
    k = state.params["critic"]["heads"]["mlp"]["hidden_0"]["kernel"]
    assert k.shape == (2, 2, CFG.feature_dim + 4, CFG.hidden_dims[0])
    assert [a["policy"]["out"]["kernel"].shape[-1] for a in state.params["actor"]] == [4, 1]


def test_act_shapes_and_schedule():
    spec = s2p_drqv2.make_spec(OBS, config=CFG)
    state = drqv2_core.init(jax.random.key(0), spec)
    obs = jnp.zeros((7, *OBS), jnp.uint8)
    act = jax.jit(drqv2_core.act, static_argnums=2)
    for stream, dim in [(0, 4), (1, 1)]:
        a = act(state, obs, stream, jax.random.key(1), 10**6, False)
        b = act(state, obs, stream, jax.random.key(1), 10**6, True)
        assert a.shape == b.shape == (7, dim)
        assert not np.allclose(a, b) and np.all(np.abs(b) <= 1)
    assert float(drqv2_core.linear_schedule((1.0, 0.1, 30000.0), 15000)) == pytest.approx(0.55)
    assert float(drqv2_core.linear_schedule((1.0, 0.1, 30000.0), 10**6)) == pytest.approx(0.1)


def _filled_replay(spec, num_envs=2, cap=16, n=14):
    rng = np.random.default_rng(1)
    rb = R.init(spec.replay_config(num_envs, cap))
    for t in range(n):
        rb = R.add(rb, rng.integers(0, 256, (num_envs, spec.num_streams, *spec.obs_shape[1:]), dtype=np.uint8),
                   rng.uniform(-1, 1, (num_envs, spec.action_dim)), rng.normal(size=num_envs),
                   np.ones(num_envs), np.array([t % 6 == 0] * num_envs), np.array([t % 6 == 5] * num_envs))
    return rb


@pytest.mark.parametrize("make", [lambda: s2p_drqv2.make_spec(OBS, config=CFG),
                                  lambda: drqv2.make_spec(OBS, 4, config=CFG)])
def test_vmapped_two_seed_update_equals_single(make):
    from test_train import vmapped_seeds_match_single
    spec = make()
    out_v, _ = vmapped_seeds_match_single(drqv2_core, spec, _filled_replay(spec), step=100)
    # the update moved the params
    p0 = drqv2_core.init(jax.random.split(jax.random.key(0), 2)[0], spec)
    assert not np.allclose(out_v.params["encoder"]["conv_0"]["kernel"][0],
                           p0.params["encoder"]["conv_0"]["kernel"])


def test_bf16_conv_runs():
    cfg = dataclasses.replace(CFG, conv_dtype="bfloat16")
    spec = s2p_drqv2.make_spec(OBS, config=cfg)
    state = drqv2_core.init(jax.random.key(0), spec)
    rb = _filled_replay(spec)
    out, m = jax.jit(drqv2_core.update_many, static_argnums=4)(state, rb, jax.random.key(1), 0, 2)
    assert np.isfinite(float(m["critic_loss"]))
    assert out.params["encoder"]["conv_0"]["kernel"].dtype == jnp.float32


@pytest.mark.parametrize("impl", ["im2col", "im2col_first"])
def test_conv_impls_equal_xla_conv_and_its_gradient(impl):
    """Every conv_impl is the same function of the same params (value and kernel gradient)."""
    from s2p_jax.networks import Encoder
    x = jnp.asarray(np.random.default_rng(0).integers(0, 256, (3, 2, 3, 17, 16, 3), dtype=np.uint8))
    p = Encoder((4, 8), conv_impl="xla").init(jax.random.key(0), x)
    a = Encoder((4, 8), conv_impl="xla").apply(p, x)
    b = Encoder((4, 8), conv_impl=impl).apply(p, x)
    assert a.shape == (3, 2, 8 * 5 * 4)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    grad = lambda i: jax.grad(lambda q: Encoder((4, 8), conv_impl=i).apply(q, x).sum())(p)
    ga, gb = grad("xla"), grad(impl)
    assert gb["params"]["conv_0"]["kernel"].shape == (3, 3, 9, 4)
    jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-3), ga, gb)



@pytest.mark.parametrize("make", [lambda c: s2p_drqv2.make_spec(OBS, config=c),
                                  lambda c: drqv2.make_spec(OBS, 4, config=c)])
def test_augment_at_gather_is_the_same_update(make):
    """Frames stored padded and shifted by the gather give the same update as
    padding and shifting the sampled batch (same keys, same shifts)."""
    plain = make(dataclasses.replace(CFG, augment_at_gather=False))
    fused = make(dataclasses.replace(CFG, augment_at_gather=True))
    assert fused.replay_config(2, 8).pad == CFG.aug_pad and plain.replay_config(2, 8).pad == 0
    rb_plain, rb_fused = _filled_replay(plain), _filled_replay(fused)
    assert rb_fused.frames.shape[-3:] == (16 + 8, 16 + 8, 3)
    um = jax.jit(drqv2_core.update_many, static_argnums=4)
    a, ma = um(drqv2_core.init(jax.random.key(0), plain), rb_plain, jax.random.key(5), 100, 3)
    b, mb = um(drqv2_core.init(jax.random.key(0), fused), rb_fused, jax.random.key(5), 100, 3)
    assert not np.allclose(a.params["encoder"]["conv_0"]["kernel"],
                           drqv2_core.init(jax.random.key(0), plain).params["encoder"]["conv_0"]["kernel"])
    jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-5, atol=1e-6), a.params, b.params)
    jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-5, atol=1e-6), ma, mb)
    wrong = R.init(dataclasses.replace(plain.replay_config(2, 8), pad=2))
    with pytest.raises(ValueError, match="padded by 2.*aug_pad=4"):
        um(drqv2_core.init(jax.random.key(0), plain), wrong, jax.random.key(5), 100, 1)


@pytest.mark.parametrize("agent", ["s2p_drqv2", "s2p_sac"])   # drqv2 learns by the S2P code path
def test_flat_optimizer_is_the_same_update(agent):
    """`flat_optimizer` (Adam on one raveled vector, optax.flatten) changes the optimiser
    state's layout, not the update: params and metrics after 3 updates agree with per-leaf Adam."""
    from s2p_jax.agents import s2p_sac
    mod = {"s2p_drqv2": s2p_drqv2, "s2p_sac": s2p_sac}[agent]
    base = mod.make_spec(OBS, config=CFG)
    runs = []
    for flat in (False, True):
        spec = dataclasses.replace(base, config=dataclasses.replace(base.config, flat_optimizer=flat))
        state = mod.init(jax.random.key(0), spec)
        runs.append((state, jax.jit(mod.update_many, static_argnums=4)(state, _filled_replay(spec),
                                                                      jax.random.key(5), 100, 3)))
    (s_leaf, (a, ma)), (s_flat, (b, mb)) = runs
    assert len(jax.tree.leaves(s_flat.critic_opt)) < len(jax.tree.leaves(s_leaf.critic_opt))   # one vector
    assert not np.allclose(a.params["encoder"]["conv_0"]["kernel"], s_leaf.params["encoder"]["conv_0"]["kernel"])
    jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-6, atol=1e-7), a.params, b.params)
    jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-6, atol=1e-7), ma, mb)
