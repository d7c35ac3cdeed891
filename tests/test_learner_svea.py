"""S2P-SVEA (s2p_jax/agents/svea.py): the overlay and texture bank, the two-stream
critic loss vs numpy, the reduction to S2P-DrQ-v2, seeds, the train loop and the CLI."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from test_learner_agent import OBS, _batch, _filled_replay, np_actor, np_encoder, np_noisy, np_q
from s2p_jax import augment
from s2p_jax.agents import drqv2_core, s2p_drqv2, svea
from s2p_jax.agents.svea import SVEAConfig

CFG = SVEAConfig(batch_size=5, channels=(4, 8), feature_dim=8, hidden_dims=(16, 12),
                 stddev_clips=(0.3, 0.2), num_overlay_images=6, svea_alpha=0.7, svea_beta=0.3)


def np_overlay(key, obs, images, alpha):
    """(1 - alpha) obs + alpha img, one image per (sample, stream), float64, rounded."""
    idx = np.asarray(jax.random.randint(key, obs.shape[:2], 0, images.shape[0]))
    img = np.asarray(images, np.float64)[idx][:, :, None]
    return np.clip(np.round((1 - alpha) * obs.astype(np.float64) + alpha * img), 0, 255).astype(np.uint8), idx


def test_overlay_matches_numpy_and_keeps_uint8():
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, (4, 2, 3, 8, 8, 3), dtype=np.uint8)
    images = rng.integers(0, 256, (5, 8, 8, 3), dtype=np.uint8)
    key = jax.random.key(3)
    for alpha, atol in [(0.5, 0), (0.3, 1), (0.0, 0), (1.0, 0)]:
        out = np.asarray(jax.jit(augment.random_overlay, static_argnums=3)(key, obs, images, alpha))
        ref, idx = np_overlay(key, obs, images, alpha)
        assert out.dtype == np.uint8 and out.shape == obs.shape
        np.testing.assert_allclose(out.astype(int), ref.astype(int), atol=atol)
    np.testing.assert_array_equal(out, np.broadcast_to(images[idx][:, :, None], obs.shape))  # alpha 1: the image
    assert len(set(idx.ravel())) > 1                          # images differ across (sample, stream)
    # float obs (unscaled 0..255) stay float, unrounded
    f = np.asarray(augment.random_overlay(key, obs.astype(np.float32), images, 0.3))
    assert f.dtype == np.float32
    np.testing.assert_allclose(f, 0.7 * obs + 0.3 * images[idx][:, :, None].astype(np.float64), rtol=1e-6)


def test_texture_bank_is_deterministic_with_the_frame_shape():
    a = np.asarray(augment.texture_bank(jax.random.key(0), 6, 20, 24))
    b = np.asarray(augment.texture_bank(jax.random.key(0), 6, 20, 24))
    c = np.asarray(augment.texture_bank(jax.random.key(1), 6, 20, 24))
    assert a.shape == (6, 20, 24, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert (a.reshape(6, -1).std(axis=1) > 5).all()           # every image has structure
    spec = svea.make_spec((3, 20, 24, 3), config=CFG)
    bank = svea.textures(spec)
    assert bank.shape == (CFG.num_overlay_images, 20, 24, 3) and bank.dtype == np.uint8
    np.testing.assert_array_equal(bank, augment.texture_bank(jax.random.key(CFG.overlay_seed), 6, 20, 24))


def test_make_spec_is_sim2real_and_keeps_the_cli_config():
    spec = svea.make_spec(OBS, config=drqv2_core.DrQV2Config(batch_size=7, lr=3e-4))
    assert isinstance(spec.config, SVEAConfig) and spec.action_dims == (3, 1)
    c = spec.config
    assert (c.batch_size, c.lr, c.svea_alpha, c.svea_beta, c.overlay_alpha, c.num_overlay_images) == \
        (7, 3e-4, 0.5, 0.5, 0.5, 64)


def test_svea_critic_loss_matches_numpy():
    """L = alpha L_Q(weak) + beta L_Q(overlay(weak)) with y from the weak next obs only."""
    spec = svea.make_spec(OBS, 4, 1, config=CFG)
    state = svea.init(jax.random.key(0), spec)
    state = state.replace(target_critic=svea.init(jax.random.key(1), spec).params["critic"])
    batch = _batch(np.random.default_rng(0), spec, 5)       # taken as already shifted (weak)
    k_tgt, k_act, step = jax.random.key(7), jax.random.key(8), 10 ** 6
    _, m = jax.jit(svea.learn)(state, batch, k_tgt, k_act, step)

    p = jax.tree.map(lambda x: np.asarray(x, np.float64), state.params)
    f, a_max, std = 2, 4, 0.1
    enc = lambda o: np.stack([np_encoder(p["encoder"], o[:, s]) for s in range(f)], 1)  # noqa: E731
    h_next = enc(batch.next_obs)
    keys = jax.random.split(k_tgt, f)
    v = 0.0
    for s in range(f):
        a = np_noisy(keys[s], np_actor(p["actor"][s], h_next[:, s]), std, CFG.stddev_clips[s])
        v = v + np.minimum(*[np_q(state.target_critic, s, k, h_next[:, s], a, a_max) for k in range(2)])
    y = batch.reward + batch.discount * v
    strong, _ = np_overlay(jax.random.fold_in(k_tgt, 1), batch.obs, svea.textures(spec), CFG.overlay_alpha)
    actions = [batch.action[:, :4], batch.action[:, 4:]]

    def loss(obs):
        h = enc(obs)
        return sum(np.mean((sum(np_q(p["critic"], s, k, h[:, s], actions[s], a_max) for s in range(f))
                            - y) ** 2) for k in range(2))

    l_w, l_s = loss(batch.obs), loss(strong)
    assert abs(l_w - l_s) > 1e-3                               # the overlay changes the loss
    np.testing.assert_allclose(float(m["critic_target_q"]), y.mean(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(m["critic_loss_weak"]), l_w, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(m["critic_loss_strong"]), l_s, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(m["critic_loss"]), 0.7 * l_w + 0.3 * l_s, rtol=1e-4, atol=1e-5)


def test_beta_zero_is_exactly_s2p_drqv2():
    """svea_alpha = 1, svea_beta = 0: the same params as S2P-DrQ-v2 after an update
    (unpadded batch and the padded buffer's update_many) with the same keys."""
    base = dict(batch_size=5, channels=(4, 8), feature_dim=8, hidden_dims=(16, 12))
    s_spec = svea.make_spec(OBS, 4, 1, config=SVEAConfig(**base, svea_alpha=1.0, svea_beta=0.0))
    d_spec = s2p_drqv2.make_spec(OBS, config=drqv2_core.DrQV2Config(**base))
    s0, d0 = svea.init(jax.random.key(0), s_spec), s2p_drqv2.init(jax.random.key(0), d_spec)
    batch = _batch(np.random.default_rng(0), d_spec, 5)
    eq = lambda a, b: jax.tree.map(np.testing.assert_array_equal, a, b)  # noqa: E731
    s1, _ = jax.jit(svea.update)(s0, batch, jax.random.key(3), 1000)
    d1, _ = jax.jit(s2p_drqv2.update)(d0, batch, jax.random.key(3), 1000)
    eq((s1.params, s1.target_critic, s1.critic_opt), (d1.params, d1.target_critic, d1.critic_opt))
    rb = _filled_replay(d_spec)
    s2, _ = jax.jit(svea.update_many, static_argnums=4)(s0, rb, jax.random.key(4), 1000, 2)
    d2, _ = jax.jit(s2p_drqv2.update_many, static_argnums=4)(d0, rb, jax.random.key(4), 1000, 2)
    eq((s2.params, s2.target_critic), (d2.params, d2.target_critic))
    # and the default SVEA update is not
    s3, _ = jax.jit(svea.update)(svea.init(jax.random.key(0), svea.make_spec(OBS, 4, 1, config=CFG)),
                                 batch, jax.random.key(3), 1000)
    assert not np.allclose(s3.params["encoder"]["conv_0"]["kernel"], d1.params["encoder"]["conv_0"]["kernel"])


def test_vmapped_two_seed_update_equals_single():
    from test_train import vmapped_seeds_match_single
    spec = svea.make_spec(OBS, config=CFG)
    _, met_v = vmapped_seeds_match_single(svea, spec, _filled_replay(spec))
    assert {"critic_loss_weak", "critic_loss_strong"} <= set(met_v)


def test_train_loop_runs_svea_without_host_transfers():
    from test_train import ENV, TINY_AGENT, guarded_chunk
    spec = svea.make_spec(ENV.obs_shape, 4, 1, dataclasses.replace(CFG, **TINY_AGENT))
    _, m, _ = guarded_chunk(ENV, svea, spec)
    assert (m["updates"] > 0).all() and np.isfinite(m["critic_loss_strong"]).all()


def test_cli_builds_svea(tmp_path):
    from experiments import run
    cfg, _ = run.resolve(["--preset=smoke", "--method=svea", f"--logdir={tmp_path}/x"])
    from experiments import training
    scheme = training.make_scheme(cfg)
    spec = training.make_spec(cfg, scheme)
    assert scheme.name == "s2p_sim2real" and spec.action_dims == (3, 1)
    assert isinstance(spec.config, SVEAConfig) and spec.config.batch_size == cfg.batch_size
