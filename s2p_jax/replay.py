"""On-device replay ring buffer with n-step windows and frame stacks by index.

Layout: `num_envs` rings of `capacity_per_env` slots, one slot per env per
*decision* (vector step). A slot holds the NEWEST frame of each of the F
observation streams at that decision (S2P: stream 0 = location obs, stream 1
= insertion obs; DrQ-v2: F = 1), the concatenated action, the reward received
after the action, `discount` (0 when the decision ended the episode by
success, else 1, time limit included), `first` (slot starts an episode) and
`last` (slot holds only an episode's terminal observation; never a start).

Frame stacks are rebuilt by index from single frames (a stored 1e6 stack of
both streams would be 166 GB): the agent-frame timeline of an env is
(t,0),(t,1),..,(t,F-1),(t+1,0),..; stream s's observation at slot t is the
last `stack` timeline frames ending at (t,s), clamped to the episode's first
frame (t_first,0). In a `last` slot every stream's observation is stream 0's.
All functions are pure and jittable; the state is a pytree of jnp arrays with
the static config carried as a non-pytree field.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    """Static shape of the buffer (changing it recompiles)."""

    num_envs: int
    capacity_per_env: int
    action_dim: int                       # A_total, all streams' actions
    frame_shape: tuple = (96, 96, 3)      # one RGB frame
    num_streams: int = 1                  # F
    stack: int = 3                        # frames per observation
    pad: int = 0                          # frames stored edge-padded by this (the aug shift)

    @property
    def stored_frame_shape(self) -> tuple:
        h, w, c = self.frame_shape
        return (h + 2 * self.pad, w + 2 * self.pad, c)


@struct.dataclass
class ReplayState:
    frames: jnp.ndarray     # (E, C, F, H + 2 pad, W + 2 pad, 3) uint8
    action: jnp.ndarray     # (E, C, A) float32
    reward: jnp.ndarray     # (E, C) float32
    discount: jnp.ndarray   # (E, C) float32
    first: jnp.ndarray      # (E, C) bool
    last: jnp.ndarray       # (E, C) bool
    ep_start: jnp.ndarray   # (E, C) int32, absolute decision index of the slot's episode start
    cur_start: jnp.ndarray  # (E,) int32, start of each env's running episode
    pos: jnp.ndarray        # () int32, decisions written per env so far
    cfg: ReplayConfig = struct.field(pytree_node=False)


class Batch(NamedTuple):
    """n-step transitions; obs are (B, F, S, H, W, 3) uint8 frame stacks."""

    obs: jnp.ndarray
    action: jnp.ndarray
    reward: jnp.ndarray     # sum_{i<k} gamma^i r_{t+i}
    discount: jnp.ndarray   # gamma^k prod_{i<k} discount_{t+i}
    next_obs: jnp.ndarray


def init(cfg: ReplayConfig) -> ReplayState:
    e, c, f = cfg.num_envs, cfg.capacity_per_env, cfg.num_streams
    z = lambda *s, dt=jnp.float32: jnp.zeros(s, dt)
    return ReplayState(
        frames=z(e, c, f, *cfg.stored_frame_shape, dt=jnp.uint8),
        action=z(e, c, cfg.action_dim), reward=z(e, c), discount=z(e, c),
        first=z(e, c, dt=bool), last=z(e, c, dt=bool),
        ep_start=z(e, c, dt=jnp.int32), cur_start=z(e, dt=jnp.int32),
        pos=jnp.zeros((), jnp.int32), cfg=cfg)


def add(state: ReplayState, frames, action, reward, discount, first, last) -> ReplayState:
    """Write one decision of every env: frames (E, F, H, W, 3), action (E, A), rest (E,)."""
    slot = state.pos % state.cfg.capacity_per_env
    p = state.cfg.pad
    if p:  # replicate padding once at insert, so a random shift is a plain crop at gather
        frames = jnp.pad(jnp.asarray(frames), [(0, 0), (0, 0), (p, p), (p, p), (0, 0)], mode="edge")
    first = jnp.asarray(first, bool) | (state.pos == 0)
    cur_start = jnp.where(first, state.pos, state.cur_start)
    put = lambda buf, x: buf.at[:, slot].set(jnp.asarray(x, buf.dtype))
    return state.replace(
        frames=put(state.frames, frames), action=put(state.action, action),
        reward=put(state.reward, reward), discount=put(state.discount, discount),
        first=put(state.first, first), last=put(state.last, last),
        ep_start=put(state.ep_start, cur_start), cur_start=cur_start,
        pos=state.pos + 1)


def _oldest(state: ReplayState) -> jnp.ndarray:
    return jnp.maximum(state.pos - state.cfg.capacity_per_env, 0)


def _window(state: ReplayState, e, t, nstep: int):
    """(valid, k) for start slot t (absolute) of env e."""
    cap = state.cfg.capacity_per_env
    back = math.ceil((state.cfg.stack - 1) / state.cfg.num_streams)
    oldest = _oldest(state)
    ks = jnp.arange(1, nstep + 1)
    ends = state.last[e, (t + ks) % cap] & (t + ks < state.pos)
    k = jnp.where(ends.any(), jnp.argmax(ends) + 1, nstep)
    stack_from = jnp.maximum(state.ep_start[e, t % cap], t - back)
    valid = ((t >= oldest) & (t < state.pos) & ~state.last[e, t % cap]
             & (t + k < state.pos) & (stack_from >= oldest))
    return valid, k


def _stack(state: ReplayState, e, t, shift=None) -> jnp.ndarray:
    """Observation of every stream at slot t: (F, S, H, W, 3).

    With `cfg.pad` > 0 the frames are stored padded and each stream's stack
    is cropped at its `shift` (F, 2) offset in [0, 2 pad] (None: the centre,
    i.e. the unshifted frame): one gather of (H, W, 3) windows, which is the
    random shift of `augment.random_shift` without a padded copy of the batch.
    """
    cfg = state.cfg
    f, s = cfg.num_streams, cfg.stack
    slot = t % cfg.capacity_per_env
    streams = jnp.where(state.last[e, slot], 0, jnp.arange(f))           # (F,)
    tau = t * f + streams[:, None] - (s - 1) + jnp.arange(s)[None, :]     # (F, S)
    tau = jnp.maximum(tau, state.ep_start[e, slot] * f)
    rows, cols = (tau // f) % cfg.capacity_per_env, tau % f
    if not cfg.pad:
        return state.frames[e, rows, cols]
    shift = jnp.full((f, 2), cfg.pad, jnp.int32) if shift is None else jnp.asarray(shift, jnp.int32)
    h, w, c = cfg.frame_shape
    crop = lambda r, k, sh: jax.lax.dynamic_slice(
        state.frames, (e, r, k, sh[0], sh[1], 0), (1, 1, 1, h, w, c))[0, 0, 0]
    per_stream = jax.vmap(crop, in_axes=(0, 0, None))                     # over S
    return jax.vmap(per_stream)(rows, cols, shift)                        # over F


def gather(state: ReplayState, e, t, nstep: int, gamma: float, shifts=None) -> Batch:
    """n-step transitions starting at absolute slots t of envs e (both (B,)).

    `shifts` (2, B, F, 2): crop offsets of obs and next obs per stream, for a
    buffer stored with `cfg.pad` (None: unshifted).
    """
    cap = state.cfg.capacity_per_env
    if shifts is None:
        shifts = jnp.full((2, e.shape[0], state.cfg.num_streams, 2), state.cfg.pad, jnp.int32)

    def one(e, t, sh_obs, sh_next):
        _, k = _window(state, e, t, nstep)
        i = jnp.arange(nstep)
        live = i < k
        r = state.reward[e, (t + i) % cap]
        d = state.discount[e, (t + i) % cap]
        ret = jnp.sum(jnp.where(live, gamma ** i * r, 0.0))
        disc = gamma ** k * jnp.prod(jnp.where(live, d, 1.0))
        return Batch(_stack(state, e, t, sh_obs), state.action[e, t % cap], ret, disc,
                     _stack(state, e, t + k, sh_next))

    return jax.vmap(one)(e, t, shifts[0], shifts[1])


def valid_starts(state: ReplayState, nstep: int) -> jnp.ndarray:
    """(E, C) mask of valid start slots, indexed by ring slot (O(E*C); the sampler's CDF)."""
    cfg = state.cfg
    slots = jnp.arange(cfg.capacity_per_env)
    # absolute index held by each ring slot (the latest write to it)
    t = slots + ((state.pos - 1 - slots) // cfg.capacity_per_env) * cfg.capacity_per_env
    es = jnp.arange(cfg.num_envs)
    v, _ = jax.vmap(lambda e: jax.vmap(lambda tt: _window(state, e, tt, nstep))(t))(es)
    return v


def start_cdf(state: ReplayState, nstep: int) -> jnp.ndarray:
    """Running count of valid start slots over the flattened (E, C) ring, int32.

    It depends only on the buffer, so `update_many` computes it once per
    vector step and every update of the UTD scan reuses it.
    """
    return jnp.cumsum(valid_starts(state, nstep).reshape(-1).astype(jnp.int32))


def sample_indices(state: ReplayState, rng: jax.Array, batch_size: int, nstep: int,
                   cdf: jnp.ndarray | None = None):
    """Uniform (env, absolute slot) pairs over valid starts, exactly.

    Inverse CDF over the valid-start mask: draw u uniform in [0, #valid) and
    take the slot where the running count passes u. No rejection loop, so no
    data-dependent while loop (a host round trip per iteration on GPU). The
    caller must make sure some start is valid (train only after the seed
    frames); with none valid every draw is slot 0 of env 0.
    """
    cfg = state.cfg
    cdf = start_cdf(state, nstep) if cdf is None else cdf
    u = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(cdf[-1], 1))
    idx = jnp.minimum(jnp.searchsorted(cdf, u, side="right", method="scan_unrolled"), cdf.size - 1)
    e, slot = idx // cfg.capacity_per_env, idx % cfg.capacity_per_env
    # absolute decision index held by the slot (its latest write)
    t = slot + ((state.pos - 1 - slot) // cfg.capacity_per_env) * cfg.capacity_per_env
    return e.astype(jnp.int32), t.astype(jnp.int32)


def sample(state: ReplayState, rng: jax.Array, batch_size: int, nstep: int,
           gamma: float, cdf: jnp.ndarray | None = None, shifts=None) -> Batch:
    """A batch of n-step transitions, uniform over valid start slots
    (cropped at `shifts`, see `gather`, for a padded buffer)."""
    e, t = sample_indices(state, rng, batch_size, nstep, cdf)
    return gather(state, e, t, nstep, gamma, shifts)


# ----------------------------------------------------------------- sizing

def buffer_bytes(cfg: ReplayConfig) -> int:
    """Device bytes the buffer's arrays take."""
    per_slot = (cfg.num_streams * int(np.prod(cfg.stored_frame_shape))  # uint8 frames
                + 4 * cfg.action_dim + 4 + 4 + 1 + 1 + 4)
    return cfg.num_envs * cfg.capacity_per_env * per_slot + 4 * cfg.num_envs + 4


def default_capacity_per_env(total_frames: int, frames_per_decision: int, num_envs: int,
                             decisions_per_episode: int,
                             max_transitions: int = 1_000_000) -> int:
    """min(1e6 transitions, what the run can fill), per env, with terminal slots."""
    decisions = math.ceil(total_frames / frames_per_decision / num_envs)
    episodes = math.ceil(decisions / decisions_per_episode)
    fill = decisions + episodes + 1
    return max(1, min(fill, math.ceil(max_transitions / num_envs)))


def check_fits(cfg: ReplayConfig, device=None, fraction: float = 0.9,
               available: int | None = None) -> int:
    """Raise MemoryError naming sizes if the buffer cannot fit device memory.

    Uses `device.memory_stats()` (GPU/TPU); where the backend reports nothing
    (CPU) and `available` is not given, the check passes. Returns the bytes.
    """
    need = buffer_bytes(cfg)
    if available is None:
        device = device or jax.devices()[0]
        stats = device.memory_stats() if hasattr(device, "memory_stats") else None
        if stats and "bytes_limit" in stats:
            available = int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    if available is not None and need > fraction * available:
        raise MemoryError(
            f"replay buffer needs {need / 2**30:.2f} GiB "
            f"({cfg.num_envs} envs x {cfg.capacity_per_env} slots x "
            f"{cfg.num_streams} streams x {cfg.stored_frame_shape} uint8 frames) but only "
            f"{available / 2**30:.2f} GiB are free ({fraction:.0%} usable); "
            f"lower capacity_per_env or num_envs")
    return need
