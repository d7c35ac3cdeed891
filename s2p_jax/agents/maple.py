"""MAPLE (Nasiriany et al. 2022) on pixels, the paper's hierarchical baseline.

One stream (one frame stack, one decision = one chosen primitive). The action
the env gets and the replay stores is a = (one_hot(k), params), dim K + P:
K primitives (location, insertion: the scheme's options), P = the widest
primitive's parameters (a primitive with fewer uses the first ones).

  task policy   pi_s(k | h): categorical, `networks.CategoricalActor` (logits clamped to +-10)
  param policy  pi_p(a | h, k): K tanh-Gaussian networks (`networks.GaussianActor`), P outputs each
  Q_j(h, (one_hot(k), a)), j = 1, 2, with Polyak targets: DrQ-v2's critic, F = 1

  y       = R_n + disc_n * (min_j Qbar_j(h', k', a') - alpha_p log pi_p(a'|h',k') - alpha_s log pi_s(k'|h'))
  L_Q     = drqv2_core.critic_loss
  L_pi    = mean_B sum_k pi_s(k|h) (alpha_p log pi_p(a_k|h,k) + alpha_s log pi_s(k|h) - min_j Q_j(h, k, a_k))
  L_alpha = -log alpha_s sg(mean_B sum_k pi_s(k) (log pi_s(k) + Hbar_s))
            -log alpha_p sg(mean_B sum_k pi_s(k) (log pi_p(a_k) + Hbar_p))

with k' ~ pi_s(h'), a' ~ pi_p(h', k'), a_k ~ pi_p(h, k) reparameterised. L_pi
and L_alpha take the exact expectation over the K choices (MAPLE's default
"one_hot" mode, sac_hybrid.py); L_alpha multiplies log alpha, as MAPLE does.
Targets Hbar_s = log(K) * one_hot_factor (0.5, the paper's table) and
Hbar_p = -P; both temperatures start at 0.1 (the paper's table; MAPLE: 1).

Everything else is S2P-SAC's (`sac.learn_step`): the encoder, the critic
(+encoder) step, the replay, the augmentation, the UTD scan and the order of
the steps. Acting: k and params sampled while exploring (uniform during the
first `num_expl_steps`), argmax k and tanh(mean) of its network in
evaluation. docs/learner.md lists every reading.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

from s2p_jax import replay as replay_lib
from s2p_jax.agents import drqv2_core, sac
from s2p_jax.agents.drqv2_core import AgentSpec, DrQV2Config
from s2p_jax.agents.sac import SACConfig, SACState, squashed_sample
from s2p_jax.networks import CategoricalActor, GaussianActor

LOC, INS = 0, 1       # the schemes' option order


@dataclasses.dataclass(frozen=True)
class MAPLEConfig(SACConfig):
    """S2P-SAC's config plus MAPLE's; `target_entropy` = () gives (log(K) * one_hot_factor, -P),
    else it is (Hbar_s, Hbar_p)."""

    num_primitives: int = 2        # K: location, insertion
    one_hot_factor: float = 0.5    # paper table


def make_spec(obs_shape=(3, 96, 96, 3), action_dim: int = 6,
              config: DrQV2Config | None = None) -> AgentSpec:
    """One stream whose action is (K one-hot, P params); the unconstrained scheme has
    K = 2, P = 4 (location (a_x, a_y, a_z, a_r); insertion a_z = the first param)."""
    config = MAPLEConfig.of(config)
    if action_dim <= config.num_primitives:
        raise ValueError(f"action_dim {action_dim} leaves no params after {config.num_primitives} choices")
    return AgentSpec(obs_shape=tuple(obs_shape), action_dims=(action_dim,), config=config)


def num_params(spec: AgentSpec) -> int:
    return spec.action_dim - spec.config.num_primitives


def target_entropy(spec: AgentSpec) -> jnp.ndarray:
    """(Hbar_s, Hbar_p)."""
    c = spec.config
    t = c.target_entropy or (math.log(c.num_primitives) * c.one_hot_factor, -float(num_params(spec)))
    if len(t) != 2:
        raise ValueError(f"target_entropy {t}: give (task, params)")
    return jnp.asarray(t, jnp.float32)


def _task_actor(spec: AgentSpec) -> CategoricalActor:
    c = spec.config
    return CategoricalActor(c.num_primitives, c.feature_dim, tuple(c.hidden_dims))


def _param_actor(spec: AgentSpec) -> GaussianActor:
    c = spec.config
    return GaussianActor(num_params(spec), c.feature_dim, tuple(c.hidden_dims), tuple(c.log_std_bounds))


def init(rng: jax.Array, spec: AgentSpec) -> SACState:
    """S2P-SAC's state with actor {'task', 'param': K networks stacked} and
    log_alpha = (log alpha_s, log alpha_p)."""
    def init_actor(key, h):
        k_task, k_param = jax.random.split(key)
        param = jax.vmap(lambda k: _param_actor(spec).init(k, h)["params"])(
            jax.random.split(k_param, spec.config.num_primitives))
        return {"task": _task_actor(spec).init(k_task, h)["params"], "param": param}
    return sac.new_state(rng, spec, init_actor, 2)


def heads(spec: AgentSpec, actor_params, h):
    """h (B, repr) -> logits (B, K) and every primitive's (mean, log_std), each (K, B, P)."""
    logits = _task_actor(spec).apply({"params": actor_params["task"]}, h)
    mu, log_std = jax.vmap(lambda p: _param_actor(spec).apply({"params": p}, h))(actor_params["param"])
    return logits, mu, log_std


def _pick(x, k):
    """x (K, B, ...) -> x[k_b, b] (B, ...)."""
    return jnp.take_along_axis(x, k.reshape(1, -1, *([1] * (x.ndim - 2))), axis=0)[0]


def _sample_choice(rng, logits):
    """k ~ softmax(logits) by Gumbel-max (the same draw as a numpy reference can make)."""
    return jnp.argmax(logits + jax.random.gumbel(rng, logits.shape), axis=-1)


def env_action(spec: AgentSpec, k, params):
    """(one_hot(k), params): what the env executes and the replay stores."""
    return jnp.concatenate([jax.nn.one_hot(k, spec.config.num_primitives), params], -1)


def _q_min(spec: AgentSpec, critic_params, h, action):
    """min_j Q_j(h, action) for h (B, repr), action (B, K + P)."""
    return drqv2_core.critic_q(spec, critic_params, h[:, None], (action,))[0].min(axis=0)


def act(state: SACState, obs, stream: int, rng, step, explore):
    """(N, K + P) env actions for (N, S, H, W, 3) obs (`stream` is 0): k ~ pi_s and
    params ~ pi_p(k) while exploring (uniform k and params during the first
    num_expl_steps); argmax k and tanh(mean) of its network otherwise."""
    spec, c = state.spec, state.spec.config
    h = drqv2_core.encode(spec, state.params["encoder"], obs)
    logits, mu, log_std = heads(spec, state.params["actor"], h)
    k_c, k_n, k_uc, k_up = jax.random.split(rng, 4)
    k = _sample_choice(k_c, logits)
    a, _ = squashed_sample(mu, log_std, jax.random.normal(k_n, mu.shape))
    sample = env_action(spec, k, _pick(a, k))
    n, p = logits.shape[0], num_params(spec)
    uniform = env_action(spec, jax.random.randint(k_uc, (n,), 0, c.num_primitives),
                         jax.random.uniform(k_up, (n, p), minval=-1.0, maxval=1.0))
    sample = jnp.where(jnp.asarray(step) < c.num_expl_steps, uniform, sample)
    k_eval = jnp.argmax(logits, axis=-1)
    greedy = env_action(spec, k_eval, _pick(jnp.tanh(mu), k_eval))
    return jnp.where(jnp.asarray(explore), sample, greedy)


def td_target(spec: AgentSpec, params, target_critic, h_next, reward, discount, rng):
    """y = R_n + disc_n * (min_j Qbar_j(h', k', a') - alpha_p log pi_p(a') - alpha_s log pi_s(k'))
    with k' ~ pi_s(h') (Gumbel-max), a' ~ pi_p(h', k') (no gradient). h_next (B, 1, repr)."""
    h_next = h_next[:, 0]
    k_s, k_p = jax.random.split(rng)
    logits, mu, log_std = heads(spec, params["actor"], h_next)
    k = _sample_choice(k_s, logits)
    a, logp_p = squashed_sample(mu, log_std, jax.random.normal(k_p, mu.shape))   # every primitive's
    logp_s = jnp.take_along_axis(jax.nn.log_softmax(logits), k[:, None], axis=1)[:, 0]
    q = _q_min(spec, target_critic, h_next, env_action(spec, k, _pick(a, k)))
    alpha_s, alpha_p = jnp.exp(params["log_alpha"])
    return jax.lax.stop_gradient(reward + discount * (q - alpha_p * _pick(logp_p, k) - alpha_s * logp_s))


def actor_loss(spec: AgentSpec, actor_params, critic_params, log_alpha, h, rng):
    """mean_B sum_k pi_s(k) (alpha_p log pi_p(a_k) + alpha_s log pi_s(k) - min_j Q_j(h, k, a_k)),
    a_k ~ pi_p(h, k) reparameterised; h (B, 1, repr) and alpha detached.
    Returns (loss, (log pi_s (B, K), log pi_p(a_k) (B, K)))."""
    h = h[:, 0]
    n_k = spec.config.num_primitives
    logits, mu, log_std = heads(spec, actor_params, h)
    logp_s = jax.nn.log_softmax(logits)                                               # (B, K)
    a, logp_p = squashed_sample(mu, log_std, jax.random.normal(rng, mu.shape))      # (K, B, P), (K, B)
    q = jax.vmap(lambda k, ak: _q_min(spec, critic_params, h, env_action(spec, jnp.full(h.shape[:1], k), ak)))(
        jnp.arange(n_k), a)                                                           # (K, B)
    alpha_s, alpha_p = jax.lax.stop_gradient(jnp.exp(log_alpha))
    per_choice = alpha_p * logp_p.T + alpha_s * logp_s - q.T                          # (B, K)
    return jnp.mean(jnp.sum(jnp.exp(logp_s) * per_choice, axis=1)), (logp_s, logp_p.T)


def _expected(logp_s, x):
    """mean_B sum_k pi_s(k) x_k, detached (MAPLE's reduce_tensor in one_hot mode)."""
    return jax.lax.stop_gradient(jnp.mean(jnp.sum(jnp.exp(logp_s) * x, axis=1)))


def alpha_loss(log_alpha, aux, target_ent):
    """-log alpha_s sg(E[log pi_s + Hbar_s]) - log alpha_p sg(E[log pi_p + Hbar_p]) (MAPLE's form)."""
    logp_s, logp_p = aux
    gap = jnp.stack([_expected(logp_s, logp_s + target_ent[0]), _expected(logp_s, logp_p + target_ent[1])])
    return -jnp.sum(log_alpha * gap)


def _metrics(spec: AgentSpec, log_alpha, aux, batch):
    """Temperatures, the task policy's exact entropy, the param policy's (pi_s-weighted)
    entropy estimate, pi_s(insertion) on the batch and the batch's share of insertions."""
    logp_s, logp_p = aux
    n_k = spec.config.num_primitives
    return {"alpha_s": jnp.exp(log_alpha[0]), "alpha_p": jnp.exp(log_alpha[1]),
            "entropy_s": -_expected(logp_s, logp_s), "entropy_p": -_expected(logp_s, logp_p),
            "ins_prob": jnp.mean(jnp.exp(logp_s[:, INS])),
            "batch_ins_frac": jnp.mean(jnp.argmax(batch.action[:, :n_k], axis=-1) == INS)}


LOSSES = sac.Losses(td_target=td_target, actor_loss=actor_loss, alpha_loss=alpha_loss,
                    target_entropy=target_entropy, metrics=_metrics)
learn = functools.partial(sac.learn_step, LOSSES)


def update(state: SACState, batch: replay_lib.Batch, rng, step):
    return drqv2_core.update(state, batch, rng, step, learn)


def update_many(state: SACState, replay: replay_lib.ReplayState, rng, step, num_updates: int):
    return drqv2_core.update_many(state, replay, rng, step, num_updates, learn)
