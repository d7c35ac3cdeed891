"""Replay ring vs a brute-force reference over random episode streams.

The reference never does index arithmetic: it plays the env side (a frame
stack deque per stream, reset fills it with the first frame) and records the
observation the agent actually saw at every decision, as (slot, stream) ids.
A transition is valid iff its start is not terminal, its n-step window is
written, and every frame of both its stacks is still in the ring.
"""
from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2p_jax import replay as R

GAMMA = 0.9


def _stream(rng, num_envs, num_decisions, num_streams, max_len=6):
    """Per env, per decision: dicts with first/last/reward/discount/action."""
    out = []
    for _ in range(num_envs):
        rows, t_in_ep, ep_len, done_prev = [], 0, None, True
        while len(rows) < num_decisions:
            if done_prev:
                ep_len, t_in_ep, done_prev = int(rng.integers(1, max_len + 1)), 0, False
                success = bool(rng.integers(0, 2))
            if t_in_ep == ep_len:  # terminal observation slot
                rows.append(dict(first=t_in_ep == 0, last=True, reward=-7.0,
                                 discount=-7.0, action=rng.normal(size=3)))
                done_prev = True
                continue
            final = t_in_ep == ep_len - 1
            rows.append(dict(first=t_in_ep == 0, last=False, reward=float(rng.normal()),
                             discount=0.0 if (final and success) else 1.0,
                             action=rng.normal(size=3)))
            t_in_ep += 1
        out.append(rows)
    return out


def _reference_obs(rows, num_streams, stack):
    """obs[t][s] = list of (slot, stream) the env's frame stack held."""
    obs, dq = [], None
    for t, row in enumerate(rows):
        if row["first"]:
            dq = collections.deque([(t, 0)] * stack, maxlen=stack)
        else:
            dq.append((t, 0))
        per = [list(dq)]
        if row["last"]:
            per = per * num_streams   # no insertion obs after the final decision
        else:
            for s in range(1, num_streams):
                dq.append((t, s))
                per.append(list(dq))
        obs.append(per)
    return obs


def _frame(e, t, s):
    f = np.zeros((2, 2, 3), np.uint8)
    f[0, 0] = (t % 256, s, e)
    return f


@pytest.mark.parametrize("num_streams,stack,capacity,pad",
                         [(2, 3, 9, 0), (1, 3, 7, 0), (2, 3, 64, 0), (3, 4, 11, 0), (2, 3, 9, 1)])
def test_windows_boundaries_wrap_stacks(num_streams, stack, capacity, pad):
    """pad > 0: frames stored edge-padded; the gather's crops equal np.pad + crop."""
    rng = np.random.default_rng(num_streams * 100 + capacity)
    num_envs, nstep = 2, 3
    cfg = R.ReplayConfig(num_envs=num_envs, capacity_per_env=capacity, action_dim=3,
                         frame_shape=(2, 2, 3), num_streams=num_streams, stack=stack, pad=pad)
    total = 40
    rows = _stream(rng, num_envs, total, num_streams)
    refs = [_reference_obs(r, num_streams, stack) for r in rows]
    state = R.init(cfg)
    add = jax.jit(R.add)
    valid_fn = jax.jit(R.valid_starts, static_argnums=1)
    gather = jax.jit(R.gather, static_argnums=(3, 4))
    for t in range(total):
        frames = np.stack([np.stack([_frame(e, t, s) for s in range(num_streams)])
                           for e in range(num_envs)])
        col = lambda k: np.array([rows[e][t][k] for e in range(num_envs)])
        state = add(state, frames, col("action"), col("reward"), col("discount"),
                    col("first"), col("last"))
        pos = t + 1
        if t < 3 or t % 3:
            continue
        oldest = max(0, pos - capacity)
        mask = np.asarray(valid_fn(state, nstep))
        starts = []
        for e in range(num_envs):
            for u in range(oldest, pos):
                # brute force: end of the n-step window
                k = None
                if not rows[e][u]["last"]:
                    for i in range(1, nstep + 1):
                        if u + i >= pos:
                            break
                        if rows[e][u + i]["last"] or i == nstep:
                            k = i
                            break
                ok = k is not None
                if ok:
                    used = [x for s in range(num_streams) for x in refs[e][u][s] + refs[e][u + k][s]]
                    ok = all(slot >= oldest for slot, _ in used)
                assert bool(mask[e, u % capacity]) == ok, (e, u, pos)
                if ok:
                    starts.append((e, u, k))
        if not starts:
            continue
        es = jnp.array([s[0] for s in starts])
        ts = jnp.array([s[1] for s in starts])
        b = jax.device_get(gather(state, es, ts, nstep, GAMMA))
        if pad:
            shifts = rng.integers(0, 2 * pad + 1, (2, len(starts), num_streams, 2))
            bs = jax.device_get(gather(state, es, ts, nstep, GAMMA, jnp.asarray(shifts)))
            crop = lambda x, sh: np.pad(x, [(0, 0), (pad, pad), (pad, pad), (0, 0)], mode="edge")[
                :, sh[0]:sh[0] + 2, sh[1]:sh[1] + 2]
            for j in range(len(starts)):
                for s in range(num_streams):
                    np.testing.assert_array_equal(bs.obs[j, s], crop(b.obs[j, s], shifts[0, j, s]))
                    np.testing.assert_array_equal(bs.next_obs[j, s], crop(b.next_obs[j, s], shifts[1, j, s]))
        for j, (e, u, k) in enumerate(starts):
            ret = sum(GAMMA ** i * rows[e][u + i]["reward"] for i in range(k))
            disc = GAMMA ** k * np.prod([rows[e][u + i]["discount"] for i in range(k)])
            np.testing.assert_allclose(b.reward[j], ret, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(b.discount[j], disc, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(b.action[j], rows[e][u]["action"], rtol=1e-6)
            for s in range(num_streams):
                want = np.stack([_frame(e, sl, st) for sl, st in refs[e][u][s]])
                np.testing.assert_array_equal(b.obs[j, s], want)
                want = np.stack([_frame(e, sl, st) for sl, st in refs[e][u + k][s]])
                np.testing.assert_array_equal(b.next_obs[j, s], want)


def test_sample_uniform_over_valid():
    rng = np.random.default_rng(0)
    cfg = R.ReplayConfig(num_envs=3, capacity_per_env=10, action_dim=3, frame_shape=(2, 2, 3),
                         num_streams=2, stack=3)
    rows = _stream(rng, 3, 23, 2)
    state = R.init(cfg)
    for t in range(23):
        col = lambda k: np.array([rows[e][t][k] for e in range(3)])
        state = R.add(state, np.zeros((3, 2, 2, 2, 3), np.uint8), col("action"), col("reward"),
                      col("discount"), col("first"), col("last"))
    mask = np.asarray(R.valid_starts(state, 3))
    n = 20000
    e, t = jax.jit(R.sample_indices, static_argnums=(2, 3))(state, jax.random.key(1), n, 3)
    e, t = np.asarray(e), np.asarray(t)
    assert mask[e, t % 10].all()
    assert ((t >= 13) & (t < 23)).all()
    counts = np.zeros_like(mask, dtype=int)
    np.add.at(counts, (e, t % 10), 1)
    expect = n / mask.sum()
    assert (counts[mask] > 0.8 * expect).all() and (counts[mask] < 1.2 * expect).all()


def test_sizing_and_fit_check():
    cfg = R.ReplayConfig(num_envs=8, capacity_per_env=125_000, action_dim=5, num_streams=2)
    need = R.buffer_bytes(cfg)
    assert need > 8 * 125_000 * 2 * 96 * 96 * 3
    assert R.check_fits(cfg, available=10 * need) == need
    with pytest.raises(MemoryError, match="GiB"):
        R.check_fits(cfg, available=need)
    # 60K frames, S2P (2 frames/decision), 100 decisions/episode, 16 envs
    cap = R.default_capacity_per_env(60_000, 2, 16, 100)
    assert cap == 1875 + 19 + 1
    assert R.default_capacity_per_env(10**9, 2, 10, 100) == 100_000
