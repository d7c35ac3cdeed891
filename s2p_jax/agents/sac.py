"""The SAC family on the shared DrQ-v2 blocks: S2P-SAC (paper Eq. sac_s2p), F streams.

  y       = R_n + disc_n * sum_s (min_k Qbar_{s,k}(h'_s, a'_s) - alpha_s log pi_s(a'_s | h'_s))
  L_Q     = drqv2_core.critic_loss (the paper: "can also be obtained via Eq. new_drqv2_critic_loss")
  L_pi    = mean_B sum_s (alpha_s log pi_s(a~_s | h_s) - min_k Q_{s,k}(sg(h_s), a~_s))
  L_alpha = sum_s mean_B -alpha_s (log pi_s(a~_s | h_s) + Hbar_s)       (log pi detached)

with a'_s ~ pi_s(h'_s), a~_s ~ pi_s(h_s). pi_s is a tanh-squashed Gaussian
(DrQ's SAC actor, `networks.GaussianActor`); alpha_s = exp(log_alpha_s), one
temperature per primitive, learned from `init_temperature` = 0.1 (the paper's
table). The paper names entropy targets per primitive but gives no values: we
use SAC's -dim(a_s) unless `target_entropy` says otherwise (docs/learner.md).

Encoder, critics, replay, augmentation and the UTD scan are DrQ-v2's
(`drqv2_core`); the order is DrQ (SAC)'s and drqv2.py's: critic (+encoder) step,
then the actor and temperature steps on the detached features with the
updated critic, then Polyak. Acting: a sample of pi while exploring (uniform
during the first `num_expl_steps`), tanh(mean) in evaluation.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from s2p_jax import replay as replay_lib
from s2p_jax.agents import drqv2_core
from s2p_jax.agents.drqv2_core import AgentSpec, DrQV2Config
from s2p_jax.networks import GaussianActor


@dataclasses.dataclass(frozen=True)
class SACConfig(DrQV2Config):
    """DrQ-v2's config plus SAC's; stddev_schedule / stddev_clips are unused by SAC."""

    init_temperature: float = 0.1              # paper table: temperature coefficients 0.1
    target_entropy: tuple = ()                 # per stream; () = -dim(a_s) (SAC's heuristic)
    log_std_bounds: tuple = (-10.0, 2.0)       # DrQ (SAC) / pytorch_sac


@struct.dataclass
class SACState:
    params: Any            # {'encoder', 'actor': tuple per stream, 'critic': stacked (F, ...), 'log_alpha': (F,)}
    target_critic: Any
    critic_opt: Any        # Adam over {'encoder', 'critic'}
    actor_opt: Any         # Adam over params['actor']
    alpha_opt: Any         # Adam over params['log_alpha']
    spec: AgentSpec = struct.field(pytree_node=False)


def actors(spec: AgentSpec) -> tuple:
    c = spec.config
    return tuple(GaussianActor(a, c.feature_dim, tuple(c.hidden_dims), tuple(c.log_std_bounds))
                 for a in spec.action_dims)


def target_entropy(spec: AgentSpec) -> jnp.ndarray:
    t = spec.config.target_entropy or tuple(-float(d) for d in spec.action_dims)
    if len(t) != spec.num_streams:
        raise ValueError(f"target_entropy {t}: give one value per stream ({spec.num_streams})")
    return jnp.asarray(t, jnp.float32)


def new_state(rng: jax.Array, spec: AgentSpec, init_actor, num_alpha: int) -> SACState:
    """DrQ-v2's encoder, critic, target and Adam (`drqv2_core.init`), the actor params of
    init_actor(rng, h) for features h (1, repr), and `num_alpha` temperatures at
    `init_temperature`, each with its Adam state."""
    k_base, k_act = jax.random.split(rng)
    base = drqv2_core.init(k_base, spec)
    dummy = jnp.zeros((1, *spec.obs_shape), jnp.uint8)
    h = jnp.zeros_like(drqv2_core.encode(spec, base.params["encoder"], dummy))
    actor_params = init_actor(k_act, h)
    log_alpha = jnp.full((num_alpha,), math.log(spec.config.init_temperature), jnp.float32)
    opt = drqv2_core.adam(spec.config)
    return SACState(params={**base.params, "actor": actor_params, "log_alpha": log_alpha},
                    target_critic=base.target_critic, critic_opt=base.critic_opt,
                    actor_opt=opt.init(actor_params), alpha_opt=opt.init(log_alpha), spec=spec)


def init(rng: jax.Array, spec: AgentSpec) -> SACState:
    def init_actors(key, h):
        return tuple(a.init(k, h)["params"]
                     for a, k in zip(actors(spec), jax.random.split(key, spec.num_streams)))
    return new_state(rng, spec, init_actors, spec.num_streams)


def squashed_sample(mu, log_std, eps):
    """a = tanh(mu + std eps) and log pi(a) (sum over action dims), with the tanh
    Jacobian log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) (stable form)."""
    u = mu + jnp.exp(log_std) * eps
    log_normal = -0.5 * eps ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(log_normal - log_det, axis=-1)


def policy(spec: AgentSpec, actor_params, stream: int, h, rng):
    """A sample of pi_stream(. | h) and its log-probability."""
    mu, log_std = actors(spec)[stream].apply({"params": actor_params[stream]}, h)
    return squashed_sample(mu, log_std, jax.random.normal(rng, mu.shape))


def act(state: SACState, obs, stream: int, rng, step, explore):
    """Action of policy `stream` for (N, S, H, W, 3) obs: a sample while exploring
    (uniform during the first num_expl_steps), tanh(mean) otherwise."""
    spec, c = state.spec, state.spec.config
    h = drqv2_core.encode(spec, state.params["encoder"], obs)
    mu, log_std = actors(spec)[stream].apply({"params": state.params["actor"][stream]}, h)
    k_n, k_u = jax.random.split(rng)
    sample, _ = squashed_sample(mu, log_std, jax.random.normal(k_n, mu.shape))
    uniform = jax.random.uniform(k_u, mu.shape, minval=-1.0, maxval=1.0)
    sample = jnp.where(jnp.asarray(step) < c.num_expl_steps, uniform, sample)
    return jnp.where(jnp.asarray(explore), sample, jnp.tanh(mu))


def td_target(spec: AgentSpec, params, target_critic, h_next, reward, discount, rng):
    """y = R_n + disc_n * sum_s (min_k Qbar_{s,k}(h'_s, a'_s) - alpha_s log pi_s(a'_s)) (no gradient)."""
    keys = jax.random.split(rng, spec.num_streams)
    a_next, logp = zip(*(policy(spec, params["actor"], s, h_next[:, s], keys[s])
                         for s in range(spec.num_streams)))
    q_next = drqv2_core.critic_q(spec, target_critic, h_next, a_next).min(axis=1)      # (F, B)
    alpha = jnp.exp(params["log_alpha"])[:, None]
    v = (q_next - alpha * jnp.stack(logp)).sum(axis=0)
    return jax.lax.stop_gradient(reward + discount * v)


def actor_loss(spec: AgentSpec, actor_params, critic_params, log_alpha, h, rng):
    """mean_B sum_s (alpha_s log pi_s(a~_s) - min_k Q_{s,k}(h_s, a~_s)); h and alpha detached.
    Returns (loss, log pi (F, B))."""
    keys = jax.random.split(rng, spec.num_streams)
    a, logp = zip(*(policy(spec, actor_params, s, h[:, s], keys[s]) for s in range(spec.num_streams)))
    logp = jnp.stack(logp)                                                           # (F, B)
    q = drqv2_core.critic_q(spec, critic_params, h, a).min(axis=1)                      # (F, B)
    alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))[:, None]
    return jnp.mean(jnp.sum(alpha * logp - q, axis=0)), logp


def alpha_loss(log_alpha, logp, target_ent):
    """sum_s mean_B -alpha_s (log pi_s + Hbar_s), log pi detached (pytorch_sac's form)."""
    gap = jax.lax.stop_gradient(logp + target_ent[:, None])                         # (F, B)
    return jnp.sum(jnp.mean(-jnp.exp(log_alpha)[:, None] * gap, axis=1))


@dataclasses.dataclass(frozen=True)
class Losses:
    """What a member of the SAC family defines; `learn_step` does the rest.

    td_target(spec, params, target_critic, h_next, reward, discount, rng) -> y
    actor_loss(spec, actor_params, critic_params, log_alpha, h, rng) -> (loss, aux)
    alpha_loss(log_alpha, aux, target_entropy) -> loss
    target_entropy(spec) -> array like log_alpha
    metrics(spec, log_alpha, aux, batch) -> {name: scalar}
    (h, h_next: (B, F, repr) features, detached)
    """

    td_target: Callable
    actor_loss: Callable
    alpha_loss: Callable
    target_entropy: Callable
    metrics: Callable


def learn_step(losses: Losses, state: SACState, batch: replay_lib.Batch, k_tgt, k_act, step):
    """`drqv2_core.update`'s step after augmentation for a SAC-family agent: target, critic
    (+encoder) step, then the actor and temperature steps on the detached features and
    the updated critic, then Polyak."""
    spec, c = state.spec, state.spec.config
    opt = drqv2_core.adam(c)
    actions = drqv2_core.split_action(spec, batch.action)
    params = state.params
    h_next = jax.lax.stop_gradient(drqv2_core.encode(spec, params["encoder"], batch.next_obs))
    y = losses.td_target(spec, params, state.target_critic, h_next, batch.reward, batch.discount, k_tgt)

    cp, critic_opt, l_q, h, q = drqv2_core.critic_step(state, batch.obs, actions, y)
    (l_pi, aux), ga = jax.value_and_grad(
        lambda ap: losses.actor_loss(spec, ap, cp["critic"], params["log_alpha"], h, k_act),
        has_aux=True)(params["actor"])
    upd, actor_opt = opt.update(ga, state.actor_opt, params["actor"])
    actor_params = optax.apply_updates(params["actor"], upd)

    l_a, g_alpha = jax.value_and_grad(losses.alpha_loss)(params["log_alpha"], aux, losses.target_entropy(spec))
    upd, alpha_opt = opt.update(g_alpha, state.alpha_opt, params["log_alpha"])
    log_alpha = optax.apply_updates(params["log_alpha"], upd)

    new = state.replace(
        params={"encoder": cp["encoder"], "actor": actor_params, "critic": cp["critic"],
                "log_alpha": log_alpha},
        target_critic=drqv2_core.polyak(state.target_critic, cp["critic"], c.tau),
        critic_opt=critic_opt, actor_opt=actor_opt, alpha_opt=alpha_opt)
    metrics = {"critic_loss": l_q, "actor_loss": l_pi, "alpha_loss": l_a, **drqv2_core.q_metrics(q),
               "critic_target_q": y.mean(), "batch_reward": batch.reward.mean(),
               **losses.metrics(spec, log_alpha, aux, batch)}
    return new, metrics


def _metrics(spec: AgentSpec, log_alpha, logp, batch):
    return {**{f"alpha_{s}": jnp.exp(log_alpha[s]) for s in range(spec.num_streams)},
            **{f"entropy_{s}": -logp[s].mean() for s in range(spec.num_streams)}}


LOSSES = Losses(td_target=td_target, actor_loss=actor_loss, alpha_loss=alpha_loss,
                target_entropy=target_entropy, metrics=_metrics)


def learn(state: SACState, batch: replay_lib.Batch, k_tgt, k_act, step):
    """S2P-SAC's step after augmentation (`learn_step` with this module's losses)."""
    return learn_step(LOSSES, state, batch, k_tgt, k_act, step)


def update(state: SACState, batch: replay_lib.Batch, rng, step):
    return drqv2_core.update(state, batch, rng, step, learn)


def update_many(state: SACState, replay: replay_lib.ReplayState, rng, step, num_updates: int):
    return drqv2_core.update_many(state, replay, rng, step, num_updates, learn)
