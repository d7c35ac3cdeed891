"""S2P-SVEA (paper s. "Real-world Experiments"; SVEA, Hansen, Su, Wang 2021): S2P-DrQ-v2
trained on two data streams, for sim2real.

  weak(o)   = random shift (DrQ-v2's; at gather for a padded buffer)
  strong(o) = overlay(weak(o)) = (1 - overlay_alpha) weak(o) + overlay_alpha img
  y         = S2P-DrQ-v2's joint target from weak(o') only
  L_Q       = svea_alpha L_Q(weak(o)) + svea_beta L_Q(strong(o))   (drqv2_core.critic_loss each)

as nicklashansen/dmcontrol-generalization's algorithms/svea.py: both views
go through the shared encoder and the four Q heads as one concatenated batch,
the encoder learns from L_Q, the actors from the weak view only. One overlay
image per (sample, stream), the same for every frame of its stack, from a
fixed bank of `num_overlay_images` procedural textures (`augment.texture_bank`;
SVEA's Places365 images are not available offline). The bank is a constant of
the spec (generated once, at trace time), not part of the agent state: seeds
vmap and checkpoints are those of S2P-DrQ-v2. Stream 0 = location
(a_x, a_y, a_z), stream 1 = insertion (a_z): the `s2p_sim2real` scheme.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from s2p_jax import augment, replay as replay_lib
from s2p_jax.agents import drqv2_core
from s2p_jax.agents.drqv2_core import AgentSpec, AgentState, DrQV2Config, act, init  # noqa: F401

LOC, INS = 0, 1


@dataclasses.dataclass(frozen=True)
class SVEAConfig(DrQV2Config):
    """S2P-DrQ-v2's config plus SVEA's (its DMControl config's values)."""

    svea_alpha: float = 0.5          # weight of the weak (shift) stream in L_Q
    svea_beta: float = 0.5           # weight of the strong (shift + overlay) stream
    overlay_alpha: float = 0.5       # overlay blend: (1 - a) x + a img
    num_overlay_images: int = 64     # size of the procedural texture bank
    overlay_seed: int = 0            # the bank's key


def make_spec(obs_shape=(3, 96, 96, 3), loc_dim: int = 3, ins_dim: int = 1,
              config: DrQV2Config | None = None) -> AgentSpec:
    """The sim2real dims a_loc = (a_x, a_y, a_z), a_ins = (a_z,); a plain DrQV2Config
    (the CLI's) becomes an SVEAConfig with SVEA's defaults."""
    config = SVEAConfig.of(config)
    assert len(config.stddev_clips) >= 2, "S2P needs (c_loc, c_ins)"
    return AgentSpec(obs_shape=tuple(obs_shape), action_dims=(loc_dim, ins_dim), config=config)


def textures(spec: AgentSpec) -> np.ndarray:
    """The overlay bank (N, H, W, 3) uint8 of this spec's frame size (cached)."""
    c = spec.config
    return _bank(c.overlay_seed, c.num_overlay_images, *spec.obs_shape[1:3])


@functools.lru_cache(maxsize=8)
def _bank(seed: int, num: int, h: int, w: int) -> np.ndarray:
    with jax.ensure_compile_time_eval():           # a constant even when first asked inside a trace
        bank = jax.jit(augment.texture_bank, static_argnums=(1, 2, 3))(jax.random.key(seed), num, h, w)
        return np.asarray(bank)


def strong_obs(spec: AgentSpec, rng, obs):
    """overlay(obs) of already shifted obs (B, F, S, H, W, 3)."""
    return augment.random_overlay(rng, obs, textures(spec), spec.config.overlay_alpha)


def learn(state: AgentState, batch: replay_lib.Batch, k_tgt, k_act, step):
    """`drqv2_core.update`'s step after augmentation with SVEA's critic views; the
    overlay key is derived, so k_tgt / k_act draw what S2P-DrQ-v2's do."""
    c = state.spec.config
    strong = strong_obs(state.spec, jax.random.fold_in(k_tgt, 1), batch.obs)
    return drqv2_core.learn(state, batch, k_tgt, k_act, step,
                        views=(("weak", batch.obs, c.svea_alpha), ("strong", strong, c.svea_beta)))


def update(state: AgentState, batch: replay_lib.Batch, rng, step):
    return drqv2_core.update(state, batch, rng, step, learn)


def update_many(state: AgentState, replay: replay_lib.ReplayState, rng, step, num_updates: int):
    return drqv2_core.update_many(state, replay, rng, step, num_updates, learn)
