"""A tiny pure-JAX pixel peg-in-hole task and the jitted collect+update loop.

Task: a point (x, y) over a plane must reach a target hole, then descend in z
("insert") below the surface; z can drop under the surface only when aligned
over the hole, and the point cannot leave the hole while inserted. Rendered
to an (R, R, 3) uint8 image: green channel = target blob, red = point blob
with brightness falling with depth, blue = point blob whose size shrinks with
height. Reward is staged like the paper's (reach / align / insert / success),
then shifted to [-1, 0] so completing beats hovering (see reward_fn).

The loop is the shape of the eventual train loop: one compiled chunk is a
lax.scan over vector steps (collect one decision from every env -> write one
replay slot per env -> UTD updates via update_many), with the train state
donated. Terminal slots follow s2p_jax.replay: after the final decision the
next vector step stores the terminal observation (last=True) and resets.
"""
from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from s2p_jax import replay as R
from s2p_jax.agents import drqv2_core, maple, sac


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    res: int = 16
    stack: int = 3
    scheme: str = "s2p"          # "s2p": loc then ins step; "drqv2": one 4-D action, AR 2;
                                 # "maple": one (one-hot, 4 params) action picks loc or ins, AR 2
    decisions: int = 25          # per episode
    move: float = 0.15           # action -> offset per env step
    eps_align: float = 0.2
    surface: float = 0.5
    depth_success: float = 0.35
    w_ins: float = 10.0


@struct.dataclass
class ToyState:
    xy: jnp.ndarray
    z: jnp.ndarray
    target: jnp.ndarray
    stack: jnp.ndarray       # (S, R, R, 3) uint8: the env-side frame stack
    t: jnp.ndarray           # decisions taken in this episode
    pending: jnp.ndarray     # the previous decision ended the episode
    success: jnp.ndarray     # the episode that just ended was a success
    first: jnp.ndarray       # the next decision starts an episode


def render(cfg: ToyConfig, xy, z, target) -> jnp.ndarray:
    g = (jnp.arange(cfg.res) + 0.5) / cfg.res * 2.0 - 1.0
    yy, xx = jnp.meshgrid(g, g, indexing="ij")
    px = 2.0 / cfg.res
    blob = lambda c, s: jnp.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * s ** 2))
    green = blob(target, 1.5 * px)
    red = blob(xy, 1.2 * px) * (0.3 + 0.7 * z)
    blue = blob(xy, (0.6 + 1.5 * z) * px)
    img = jnp.stack([red, green, blue], -1)
    return jnp.clip(img * 255.0, 0, 255).astype(jnp.uint8)


def reset(cfg: ToyConfig, rng) -> ToyState:
    k1, k2, k3 = jax.random.split(rng, 3)
    xy = jax.random.uniform(k1, (2,), minval=-0.7, maxval=0.7)
    target = jax.random.uniform(k2, (2,), minval=-0.5, maxval=0.5)
    z = jax.random.uniform(k3, (), minval=0.7, maxval=1.0)
    f = render(cfg, xy, z, target)
    return ToyState(xy=xy, z=z, target=target, stack=jnp.stack([f] * cfg.stack),
                    t=jnp.int32(0), pending=jnp.bool_(False), success=jnp.bool_(False),
                    first=jnp.bool_(True))


def _physics(cfg: ToyConfig, s: ToyState, dxyz) -> ToyState:
    xy = jnp.clip(s.xy + cfg.move * dxyz[:2], -1.0, 1.0)
    inside = s.z < cfg.surface
    d_new = jnp.linalg.norm(xy - s.target)
    xy = jnp.where(inside & (d_new > cfg.eps_align), s.xy, xy)     # hole walls
    aligned = jnp.linalg.norm(xy - s.target) <= cfg.eps_align
    z = jnp.clip(s.z + cfg.move * dxyz[2], 0.0, 1.0)
    z = jnp.where(aligned, z, jnp.maximum(z, cfg.surface))          # surface blocks
    f = render(cfg, xy, z, s.target)
    return s.replace(xy=xy, z=z, stack=jnp.concatenate([s.stack[1:], f[None]]))


def reward_fn(cfg: ToyConfig, s: ToyState):
    d = jnp.linalg.norm(s.xy - s.target)
    ds1 = jnp.sqrt(d ** 2 + (s.z - cfg.surface) ** 2)
    aligned = (d <= cfg.eps_align) & (s.z <= cfg.surface + 0.05)
    depth = cfg.surface - s.z
    r = 1.0 - jnp.tanh(3.0 * ds1)
    r = jnp.where(aligned, jnp.maximum(r, 3.0 + (1.0 - d / cfg.eps_align)), r)
    r = jnp.where(aligned & (depth > 0), 4.0 + cfg.w_ins * depth, r)
    success = aligned & (depth >= cfg.depth_success)
    r = jnp.where(success, 10.0, r)
    # Shifted to (r - 10) / 10 in [-1, 0]: with positive stage rewards and
    # bootstrapped time limits, hovering inserted (~7.5 per step forever)
    # is worth more than completing (10 once, then discount 0).
    return (r - 10.0) / 10.0, success


def maple_dxyz(action):
    """A MAPLE action (one-hot loc / ins, params): location moves (x, y, z) by params[:3]
    (the 4th, yaw, is ignored as in the loc primitive), insertion z by params[0]."""
    p = action[2:]
    return jnp.where(jnp.argmax(action[:2]) == 1, jnp.array([0.0, 0.0, 1.0]) * p[0], p[:3])


def _step_push(cfg, s, dxyz, push):
    """One env step; the frame joins the stack only if `push` (AR keeps one)."""
    n = _physics(cfg, s, dxyz)
    return n if push else n.replace(stack=s.stack)


# ------------------------------------------------------------------ loop

@struct.dataclass
class Carry:
    agent: Any
    replay: Any
    env: Any
    rng: jax.Array
    frames: jnp.ndarray      # global env-frame count: the agents' `step`
    ep_return: jnp.ndarray   # running, per env
    done_count: jnp.ndarray
    done_success: jnp.ndarray


def collect(cfg: ToyConfig, agent, env: ToyState, rng, frames, explore=True):
    """One decision from every env. Returns (new env, slot data, n frames)."""
    k_loc, k_ins, k_reset = jax.random.split(rng, 3)
    o_loc = env.stack
    if cfg.scheme == "s2p":
        a_loc = _algo(agent).act(agent, o_loc, 0, k_loc, frames, explore)           # (N, 4)
        e1 = jax.vmap(lambda s, a: _physics(cfg, s, a[:3]))(env, a_loc)
        a_ins = _algo(agent).act(agent, e1.stack, 1, k_ins, frames, explore)        # (N, 1)
        z = jnp.zeros_like(a_ins)
        e2 = jax.vmap(lambda s, a: _physics(cfg, s, a))(e1, jnp.concatenate([z, z, a_ins], -1))
        action = jnp.concatenate([a_loc, a_ins], -1)
        newest = jnp.stack([o_loc[:, -1], e1.stack[:, -1]], 1)               # (N, 2, R, R, 3)
    else:
        action = _algo(agent).act(agent, o_loc, 0, k_loc, frames, explore)
        dxyz = jax.vmap(maple_dxyz)(action) if cfg.scheme == "maple" else action[:, :3]
        e1 = jax.vmap(lambda s, a: _step_push(cfg, s, a, False))(env, dxyz)
        e2 = jax.vmap(lambda s, a: _step_push(cfg, s, a, True))(e1, dxyz)
        newest = o_loc[:, -1:]
    reward, success = jax.vmap(lambda s: reward_fn(cfg, s))(e2)
    t = env.t + 1
    ended = success | (t >= cfg.decisions)
    e2 = e2.replace(t=t, pending=ended, success=success, first=jnp.zeros_like(ended))
    # terminal slot for envs whose previous decision ended the episode
    pend = env.pending
    fresh = jax.vmap(lambda k: reset(cfg, k))(jax.random.split(k_reset, pend.shape[0]))
    sel = lambda a, b: jax.vmap(lambda p, x, y: jnp.where(p, x, y))(pend, a, b)
    new_env = jax.tree.map(sel, fresh, e2)
    terminal_frames = jnp.repeat(o_loc[:, -1:], newest.shape[1], axis=1)
    slot = dict(frames=sel(terminal_frames, newest), action=sel(jnp.zeros_like(action), action),
                reward=jnp.where(pend, 0.0, reward),
                discount=jnp.where(pend, 1.0, jnp.where(success, 0.0, 1.0)),
                first=env.first & ~pend, last=pend)
    n_frames = 2 * jnp.sum(~pend)
    return new_env, slot, n_frames, (reward, ended & ~pend, success & ~pend)


def make_train_chunk(cfg: ToyConfig, num_envs: int, chunk: int, updates_per_step: int,
                     seed_frames: int):
    """jit(carry -> carry, metrics): `chunk` vector steps of collect + UTD updates."""

    def vstep(c: Carry, _):
        rng, k_col, k_upd = jax.random.split(c.rng, 3)
        env, slot, n, (rew, ended, succ) = collect(cfg, c.agent, c.env, k_col, c.frames)
        rb = R.add(c.replay, **slot)
        frames = c.frames + n
        agent, m = jax.lax.cond(
            frames >= seed_frames,
            lambda a: _algo(a).update_many(a, rb, k_upd, frames, updates_per_step),
            lambda a: (a, _zero_metrics(a, rb, k_upd, frames)), c.agent)
        ep_ret = jnp.where(slot["last"], 0.0, c.ep_return + rew)
        c = c.replace(agent=agent, replay=rb, env=env, rng=rng, frames=frames, ep_return=ep_ret,
                      done_count=c.done_count + ended.sum(),
                      done_success=c.done_success + succ.sum())
        return c, m

    @partial(jax.jit, donate_argnums=0)
    def train_chunk(c: Carry):
        return jax.lax.scan(vstep, c, None, length=chunk)

    return train_chunk


def _module(spec):
    """The agent module of a spec by its config: MAPLE, the SAC family or `drqv2_core` (DrQ-v2, S2P-DrQ-v2)."""
    if isinstance(spec.config, maple.MAPLEConfig):
        return maple
    return sac if isinstance(spec.config, sac.SACConfig) else drqv2_core


def _algo(agent_state):
    return _module(agent_state.spec)


def _zero_metrics(agent_state, rb, key, frames):
    shapes = jax.eval_shape(lambda a: _algo(a).update_many(a, rb, key, frames, 1)[1], agent_state)
    return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)


def init_carry(cfg: ToyConfig, spec, num_envs: int, capacity_per_env: int, rng) -> Carry:
    k_a, k_e, k_r = jax.random.split(rng, 3)
    agent = _module(spec).init(k_a, spec)
    env = jax.vmap(lambda k: reset(cfg, k))(jax.random.split(k_e, num_envs))
    rb = R.init(spec.replay_config(num_envs, capacity_per_env))
    z = lambda: jnp.zeros((), jnp.int32)
    return Carry(agent=agent, replay=rb, env=env, rng=k_r, frames=z(),
                 ep_return=jnp.zeros(num_envs), done_count=z(), done_success=z())


def make_eval(cfg: ToyConfig, num_envs: int):
    """Deterministic rollouts of one episode per env; returns the success rate."""

    @jax.jit
    def evaluate(agent, rng):
        env = jax.vmap(lambda k: reset(cfg, k))(jax.random.split(rng, num_envs))

        def body(carry, k):
            env, done, succ = carry
            new_env, _, _, (_, ended, s) = collect(cfg, agent, env, k, 10**9, explore=False)
            succ = succ | (s & ~done)
            return (new_env, done | ended, succ), None

        (_, _, succ), _ = jax.lax.scan(body, (env, jnp.zeros(num_envs, bool), jnp.zeros(num_envs, bool)),
                                       jax.random.split(rng, cfg.decisions))
        return succ.mean()

    return evaluate


def toy_spec(cfg: ToyConfig, agent_cfg: drqv2_core.DrQV2Config):
    """S2P-DrQ-v2 / DrQ-v2 / MAPLE by scheme; a SACConfig gives S2P-SAC (s2p scheme)."""
    from s2p_jax.agents import drqv2, s2p_drqv2, s2p_sac
    obs = (cfg.stack, cfg.res, cfg.res, 3)
    if cfg.scheme == "maple":
        return maple.make_spec(obs, 2 + 4, agent_cfg)
    if cfg.scheme == "s2p":
        make = s2p_sac.make_spec if isinstance(agent_cfg, sac.SACConfig) else s2p_drqv2.make_spec
        return make(obs, 4, 1, agent_cfg)
    return drqv2.make_spec(obs, 4, agent_cfg)
