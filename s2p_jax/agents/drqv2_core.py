"""DrQ-v2 on F observation streams (F = 1: DrQ-v2, F = 2: S2P-DrQ-v2); the SAC family reuses its blocks.

The agent is written for F observation streams, each with its own actor and
its own critic (a trunk shared by `num_q` Q heads, as DrQ-v2), and ONE shared
encoder. With F = 1 it is DrQ-v2; with F = 2 it is S2P-DrQ-v2 (SPEC.md s5):

  y   = R_n + disc_n * sum_s min_k Qbar_{s,k}(h'_s, a~'_s)
  L_Q = sum_k mean_B (sum_s Q_{s,k}(h_s, a_s) - y)^2
  L_pi = -mean_B sum_s min_k Q_{s,k}(sg(h_s), a~_s)

The F critics are stacked along a leading stream axis (actions zero-padded
to the widest stream; padded inputs get zero gradient, so this is the same
function as an unpadded head) and evaluated with one jax.vmap: for S2P the
four Q heads are params of shape (2 streams, 2 heads, ...).

`step` everywhere is the global count of AGENT STEPS (decisions summed over
envs), DrQ-v2's `global_step`: the stddev schedule linear(1.0, 0.1, 30000)
and the uniform-exploration phase (`num_expl_steps`) count it. One S2P
decision or one DrQ-v2 AR-2 decision is 2 env frames.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from s2p_jax import augment, replay as replay_lib
from s2p_jax.networks import Actor, Critic, Encoder


@dataclasses.dataclass(frozen=True)
class DrQV2Config:
    """Hyperparameters, paper defaults (appendix table; DrQ-v2 where silent)."""

    gamma: float = 0.99
    nstep: int = 3
    batch_size: int = 256
    lr: float = 1e-4
    tau: float = 0.01                                   # Polyak rate of the target critic
    stddev_schedule: tuple = (1.0, 0.1, 30000.0)        # linear(init, final, agent steps)
    stddev_clips: tuple = (0.3, 0.3)                    # c per stream (c_loc, c_ins)
    num_expl_steps: int = 2000                          # agent steps of uniform actions first (DrQ-v2's)
    aug_pad: int = 4
    channels: tuple = (32, 64, 128, 256)
    feature_dim: int = 64
    hidden_dims: tuple = (1024, 1024)
    num_q: int = 2                                      # Q heads per stream
    conv_dtype: str = "float32"                         # "bfloat16" to measure
    conv_impl: str = "xla"                              # "im2col": fast in lax.scan on CPU
    augment_at_gather: bool = True                      # store frames padded; shift = crop at gather (faster, same function)
    flat_optimizer: bool = False                        # Adam on one raveled vector per optimiser (`adam`)

    @classmethod
    def of(cls, config: "DrQV2Config | None"):
        """A `cls` config with the fields it shares with `config` (e.g. the CLI's plain
        DrQV2Config made into an agent's subclass config, which keeps its defaults)."""
        if isinstance(config, cls):
            return config
        if config is None:
            return cls()
        names = {f.name for f in dataclasses.fields(cls)} & {f.name for f in dataclasses.fields(config)}
        return cls(**{n: getattr(config, n) for n in names})


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """What the agent needs to know about the env, plus its config."""

    obs_shape: tuple            # one stream's frame stack (S, H, W, 3)
    action_dims: tuple          # per stream, e.g. (4, 1) for S2P unconstrained
    config: DrQV2Config = DrQV2Config()

    @property
    def num_streams(self) -> int:
        return len(self.action_dims)

    @property
    def action_dim(self) -> int:
        return sum(self.action_dims)

    def replay_config(self, num_envs: int, capacity_per_env: int) -> replay_lib.ReplayConfig:
        return replay_lib.ReplayConfig(
            num_envs=num_envs, capacity_per_env=capacity_per_env,
            action_dim=self.action_dim, frame_shape=tuple(self.obs_shape[1:]),
            num_streams=self.num_streams, stack=self.obs_shape[0],
            pad=self.config.aug_pad if self.config.augment_at_gather else 0)


@struct.dataclass
class AgentState:
    params: Any            # {'encoder', 'actor': tuple per stream, 'critic': stacked (F, ...)}
    target_critic: Any     # Polyak copy of params['critic']
    critic_opt: Any        # Adam state over {'encoder', 'critic'}
    actor_opt: Any         # Adam state over params['actor']
    spec: AgentSpec = struct.field(pytree_node=False)


# ------------------------------------------------------------------ modules

def modules(spec: AgentSpec):
    c = spec.config
    enc = Encoder(tuple(c.channels), c.conv_dtype, c.conv_impl)
    actors = tuple(Actor(a, c.feature_dim, tuple(c.hidden_dims)) for a in spec.action_dims)
    critic = Critic(c.feature_dim, tuple(c.hidden_dims), c.num_q)
    return enc, actors, critic


def linear_schedule(sched: tuple, step) -> jnp.ndarray:
    """DrQ-v2 `linear(init, final, duration)` evaluated at agent step `step`."""
    init, final, duration = sched
    mix = jnp.clip(jnp.asarray(step, jnp.float32) / duration, 0.0, 1.0)
    return (1.0 - mix) * init + mix * final


def clipped_noise_action(rng, mu, std, clip):
    """DrQ-v2 TruncatedNormal.sample(clip): mu + clip(std*N, -c, c), clamped to
    (-1, 1) with a straight-through gradient."""
    eps = jnp.clip(std * jax.random.normal(rng, mu.shape), -clip, clip)
    x = mu + eps
    clamped = jnp.clip(x, -1.0 + 1e-6, 1.0 - 1e-6)
    return x + jax.lax.stop_gradient(clamped - x)


def pad_action(a, width: int):
    return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])])


def split_action(spec: AgentSpec, action):
    """(..., A_total) -> tuple of per-stream actions."""
    out, i = [], 0
    for d in spec.action_dims:
        out.append(action[..., i:i + d])
        i += d
    return tuple(out)


def encode(spec: AgentSpec, enc_params, obs):
    """obs (..., S, H, W, 3) uint8 -> (..., repr)."""
    return modules(spec)[0].apply({"params": enc_params}, obs)


def critic_q(spec: AgentSpec, critic_params, h, actions):
    """Q of every stream and head: h (B, F, repr), actions per stream -> (F, K, B)."""
    critic = modules(spec)[2]
    a_max = max(spec.action_dims)
    a = jnp.stack([pad_action(x, a_max) for x in actions])          # (F, B, A_max)
    hs = jnp.moveaxis(h, 1, 0)                                        # (F, B, repr)
    return jax.vmap(lambda p, hh, aa: critic.apply({"params": p}, hh, aa))(critic_params, hs, a)


def actor_mu(spec: AgentSpec, actor_params, stream: int, h):
    return modules(spec)[1][stream].apply({"params": actor_params[stream]}, h)


def adam(config: DrQV2Config) -> optax.GradientTransformation:
    """Every agent's optimiser, Adam(lr). `flat_optimizer`: the same per-element arithmetic
    on each optimiser's parameters raveled into one vector (`optax.flatten`), a few
    kernels per update where per-leaf Adam has one or two per leaf (GPU launch overhead)."""
    opt = optax.adam(config.lr)
    return optax.flatten(opt) if config.flat_optimizer else opt


def polyak(target, online, tau: float):
    return jax.tree.map(lambda t, o: t + tau * (o - t), target, online)


# ------------------------------------------------------------------ protocol

def init(rng: jax.Array, spec: AgentSpec) -> AgentState:
    enc, actors, critic = modules(spec)
    k_enc, k_act, k_crit = jax.random.split(rng, 3)
    dummy = jnp.zeros((1, *spec.obs_shape), jnp.uint8)
    enc_params = enc.init(k_enc, dummy)["params"]
    repr_dim = enc.apply({"params": enc_params}, dummy).shape[-1]
    h = jnp.zeros((1, repr_dim))
    actor_params = tuple(a.init(k, h)["params"]
                         for a, k in zip(actors, jax.random.split(k_act, len(actors))))
    a0 = jnp.zeros((1, max(spec.action_dims)))
    critic_params = jax.vmap(lambda k: critic.init(k, h, a0)["params"])(
        jax.random.split(k_crit, spec.num_streams))
    params = {"encoder": enc_params, "actor": actor_params, "critic": critic_params}
    opt = adam(spec.config)
    return AgentState(
        params=params, target_critic=jax.tree.map(jnp.copy, critic_params),  # own buffers: donatable
        critic_opt=opt.init({"encoder": enc_params, "critic": critic_params}),
        actor_opt=opt.init(actor_params), spec=spec)


def act(state: AgentState, obs, stream: int, rng, step, explore):
    """Action of policy `stream` for a batch of one stream's obs (N, S, H, W, 3).

    Exploration as DrQ-v2's act: mean + N(0, sigma(step)^2) unclipped, clamped
    to [-1, 1]; uniform in [-1, 1] while step < num_expl_steps. `explore`
    may be a Python or a traced bool.
    """
    spec, c = state.spec, state.spec.config
    h = encode(spec, state.params["encoder"], obs)
    mu = actor_mu(spec, state.params["actor"], stream, h)
    k_n, k_u = jax.random.split(rng)
    std = linear_schedule(c.stddev_schedule, step)
    noisy = jnp.clip(mu + std * jax.random.normal(k_n, mu.shape), -1.0, 1.0)
    uniform = jax.random.uniform(k_u, mu.shape, minval=-1.0, maxval=1.0)
    noisy = jnp.where(jnp.asarray(step) < c.num_expl_steps, uniform, noisy)
    return jnp.where(jnp.asarray(explore), noisy, mu)


def augment_obs(rng, obs, pad: int):
    """Independent random shift per (sample, stream): obs (B, F, S, H, W, 3)."""
    b, f = obs.shape[:2]
    flat = obs.reshape((b * f, *obs.shape[2:]))
    return augment.random_shift(rng, flat, pad).reshape(obs.shape)


def td_target(spec: AgentSpec, params, target_critic, h_next, reward, discount, rng, std):
    """y = R_n + disc_n * sum_s min_k Qbar_{s,k}(h'_s, a~'_s) (no gradient)."""
    c = spec.config
    keys = jax.random.split(rng, spec.num_streams)
    a_next = tuple(
        clipped_noise_action(keys[s], actor_mu(spec, params["actor"], s, h_next[:, s]),
                             std, c.stddev_clips[s])
        for s in range(spec.num_streams))
    q_next = critic_q(spec, target_critic, h_next, a_next)           # (F, K, B)
    return jax.lax.stop_gradient(reward + discount * q_next.min(axis=1).sum(axis=0))


def critic_loss(spec: AgentSpec, critic_params, h, actions, y):
    """sum_k mean_B (sum_s Q_{s,k}(h_s, a_s) - y)^2, and Q per stream (F, K, B)."""
    qs = critic_q(spec, critic_params, h, actions)                    # (F, K, B)
    return _td_loss(qs.sum(axis=0), y), qs


def q_metrics(qs) -> dict:
    """`critic_q` (the mean summed Q) of Q per stream (F, K, B); with several streams also
    `critic_q_<s>`, each stream's mean: the loss fixes only their sum, so these show the split."""
    out = {"critic_q": qs.sum(axis=0).mean()}
    if qs.shape[0] > 1:
        out.update({f"critic_q_{s}": qs[s].mean() for s in range(qs.shape[0])})
    return out


def _td_loss(q, y):
    """sum_k mean_B (q_k - y)^2 of q (K, ..., B): one loss per middle index."""
    return jnp.sum(jnp.mean((q - y) ** 2, axis=-1), axis=0)


def actor_loss(spec: AgentSpec, actor_params, critic_params, h, rng, std):
    """-mean_B sum_s min_k Q_{s,k}(h_s, a~_s); h is already stop-gradient."""
    c = spec.config
    keys = jax.random.split(rng, spec.num_streams)
    a = tuple(clipped_noise_action(keys[s], actor_mu(spec, actor_params, s, h[:, s]),
                                   std, c.stddev_clips[s])
              for s in range(spec.num_streams))
    q = critic_q(spec, critic_params, h, a)                           # (F, K, B)
    return -jnp.mean(q.min(axis=1).sum(axis=0))


def update(state: AgentState, batch: replay_lib.Batch, rng, step, learn_fn=None):
    """One update: augment -> critic(+encoder) step -> actor step -> Polyak.

    Order and gradient flow follow drqv2.py: the target uses the online
    encoder (no grad) and the current actor; the actor step uses the features
    computed before the critic step (detached) and the updated critic.
    `learn_fn` (default DrQ-v2's `learn`) is the agent's step after augmentation.
    """
    c = state.spec.config
    k_aug, k_aug2, k_tgt, k_act = _update_keys(rng)
    batch = batch._replace(obs=augment_obs(k_aug, batch.obs, c.aug_pad),
                           next_obs=augment_obs(k_aug2, batch.next_obs, c.aug_pad))
    return (learn_fn or learn)(state, batch, k_tgt, k_act, step)


def _update_keys(rng):
    """(obs shift, next-obs shift, target noise, actor noise) keys of one update;
    shared by both augmentation paths so they draw the same shifts."""
    return jax.random.split(rng, 4)


def critic_step(state, obs, actions, y):
    """One Adam step of L_Q on {encoder, critic} (the encoder learns from the critic
    only). Returns the new {encoder, critic}, their Adam state, L_Q, the features
    h of obs (detached, for the actor step) and Q per stream (F, K, B)."""
    return critic_step_views(state, ((obs, 1.0),), actions, y)[:5]


def critic_step_views(state, views, actions, y):
    """`critic_step` on several views of the same transitions (SVEA's weak and strong
    augmentations): L = sum_i w_i L_Q(obs_i) for views ((obs_i, w_i), ...) with one
    target y. The views go through the encoder and critic as one concatenated
    batch (SVEA's code); a view of (static) weight 0 is not computed, so
    ((obs, 1.0), (strong, 0.0)) is exactly `critic_step(obs)`. Returns critic_step's
    outputs (h and Q per stream (F, K, B) of the first view) and the unweighted L_Q of each view."""
    spec = state.spec
    views = tuple((o, w) for o, w in views if w != 0)
    n = len(views)

    def c_loss(p):
        obs = views[0][0] if n == 1 else jnp.concatenate([o for o, _ in views])
        h = encode(spec, p["encoder"], obs)
        if n == 1:
            loss, qs = critic_loss(spec, p["critic"], h, actions, y)
            return views[0][1] * loss, (h, qs, loss[None])
        acts = tuple(jnp.concatenate([a] * n) for a in actions)
        qs = critic_q(spec, p["critic"], h, acts)                     # (F, K, n B)
        qs = qs.reshape(*qs.shape[:2], n, -1)                         # (F, K, n, B)
        losses = _td_loss(qs.sum(axis=0), y)                          # (n,)
        b = y.shape[0]
        return sum(w * losses[i] for i, (_, w) in enumerate(views)), (h[:b], qs[:, :, 0], losses)

    cp = {"encoder": state.params["encoder"], "critic": state.params["critic"]}
    (l_q, (h, q, losses)), g = jax.value_and_grad(c_loss, has_aux=True)(cp)
    upd, critic_opt = adam(spec.config).update(g, state.critic_opt, cp)
    return optax.apply_updates(cp, upd), critic_opt, l_q, jax.lax.stop_gradient(h), q, losses


def learn(state: AgentState, batch: replay_lib.Batch, k_tgt, k_act, step, views=None):
    """`update` after augmentation: batch obs are already shifted.

    `views` (default: the batch obs, weight 1) are the critic's (name, obs, weight)
    views of batch.obs (`critic_step_views`; SVEA's weak and strong streams);
    the actor learns on the first. With several, metrics add critic_loss_<name>.
    """
    spec, c = state.spec, state.spec.config
    opt = adam(c)
    obs, next_obs = batch.obs, batch.next_obs
    std = linear_schedule(c.stddev_schedule, step)
    actions = split_action(spec, batch.action)

    params = state.params
    h_next = jax.lax.stop_gradient(encode(spec, params["encoder"], next_obs))
    y = td_target(spec, params, state.target_critic, h_next, batch.reward,
                  batch.discount, k_tgt, std)

    views = views or (("obs", obs, 1.0),)
    cp, critic_opt, l_q, h, q, losses = critic_step_views(state, [(o, w) for _, o, w in views], actions, y)
    l_pi, ga = jax.value_and_grad(
        lambda ap: actor_loss(spec, ap, cp["critic"], h, k_act, std))(params["actor"])
    upd, actor_opt = opt.update(ga, state.actor_opt, params["actor"])
    actor_params = optax.apply_updates(params["actor"], upd)

    new = state.replace(
        params={"encoder": cp["encoder"], "actor": actor_params, "critic": cp["critic"]},
        target_critic=polyak(state.target_critic, cp["critic"], c.tau),
        critic_opt=critic_opt, actor_opt=actor_opt)
    metrics = {"critic_loss": l_q, "actor_loss": l_pi, **q_metrics(q),
               "critic_target_q": y.mean(), "batch_reward": batch.reward.mean(),
               "stddev": std}
    if len(views) > 1:
        names = [name for name, _, w in views if w != 0]
        metrics.update({f"critic_loss_{name}": losses[i] for i, name in enumerate(names)})
    return new, metrics


def update_many(state: AgentState, replay: replay_lib.ReplayState, rng, step,
                num_updates: int, learn_fn=None):
    """lax.scan of (sample -> update) num_updates times; metrics averaged.

    A buffer stored padded (`augment_at_gather`) gets the random shift as a
    crop inside the replay gather: the same shifts and the same function as
    `update`'s augmentation of an unpadded batch (tested), one pass less.
    `learn_fn` as in `update` (the SAC family passes its own).
    """
    learn_fn = learn_fn or learn
    c = state.spec.config
    cdf = replay_lib.start_cdf(replay, c.nstep)      # the buffer is fixed during the scan
    pad = replay.cfg.pad
    if pad not in (0, c.aug_pad):
        raise ValueError(f"replay frames padded by {pad}; the agent shifts by aug_pad="
                         f"{c.aug_pad}: use a buffer from spec.replay_config (pad 0 or {c.aug_pad})")
    b, f = c.batch_size, state.spec.num_streams

    def body(s, key):
        k_s, k_u = jax.random.split(key)
        if not pad:
            batch = replay_lib.sample(replay, k_s, b, c.nstep, c.gamma, cdf)
            return update(s, batch, k_u, step, learn_fn)
        # the same keys and draws as `update`'s augment_obs, applied as crops at gather
        k_aug, k_aug2, k_tgt, k_act = _update_keys(k_u)
        shifts = jnp.stack([augment.shifts_for(k, b * f, pad).reshape(b, f, 2)
                            for k in (k_aug, k_aug2)])
        batch = replay_lib.sample(replay, k_s, b, c.nstep, c.gamma, cdf, shifts)
        return learn_fn(s, batch, k_tgt, k_act, step)

    state, metrics = jax.lax.scan(body, state, jax.random.split(rng, num_updates))
    return state, jax.tree.map(jnp.mean, metrics)
