"""Learning test: S2P-DrQ-v2 (CI) and DrQ-v2 (slow) solve the toy pixel insertion.

Random / initial policies succeed on ~0-10% of evaluation episodes; we ask
for >= 75% deterministic success within a frame budget (stop early once
reached). About 1.5 minutes on a loaded 2-core CPU for S2P.
"""
from __future__ import annotations

import time

import jax
import pytest

import toy_pixel_env as T
from s2p_jax.agents.drqv2_core import DrQV2Config

AGENT = DrQV2Config(batch_size=64, channels=(16, 32, 32), feature_dim=50, hidden_dims=(128, 128),
                    conv_impl="im2col", lr=3e-4, stddev_schedule=(1.0, 0.1, 8000.0),
                    num_expl_steps=1000, aug_pad=2)   # the toy loop passes env frames as `step`
NUM_ENVS, CHUNK, UPDATES_PER_STEP, SEED_FRAMES = 8, 25, 8, 1000
THRESHOLD, MAX_FRAMES = 0.75, 26_000


def _learn(scheme: str, seed: int = 0, agent=None):
    cfg = T.ToyConfig(scheme=scheme)
    spec = T.toy_spec(cfg, agent or AGENT)
    carry = T.init_carry(cfg, spec, NUM_ENVS, 2000, jax.random.key(seed))
    train = T.make_train_chunk(cfg, NUM_ENVS, CHUNK, UPDATES_PER_STEP, SEED_FRAMES)
    evaluate = T.make_eval(cfg, 64)
    history, t0, i = [], time.time(), 0
    while int(carry.frames) < MAX_FRAMES:
        carry, metrics = train(carry)
        i += 1
        if i % 4 == 0:
            sr = float(evaluate(carry.agent, jax.random.key(1000 + i)))
            history.append((int(carry.frames), sr, float(metrics["critic_loss"].mean())))
            print(f"{scheme} {time.time() - t0:6.1f}s frames {history[-1][0]} eval {sr:.2f}", flush=True)
            if sr >= THRESHOLD:
                break
    return history


def test_s2p_drqv2_learns_toy_insertion():
    history = _learn("s2p")
    assert max(h[1] for h in history) >= THRESHOLD, history


@pytest.mark.slow
def test_drqv2_learns_toy_insertion():
    history = _learn("drqv2")
    assert max(h[1] for h in history) >= THRESHOLD, history
