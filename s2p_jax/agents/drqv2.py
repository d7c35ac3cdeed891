"""DrQ-v2 baseline (Yarats et al. 2022): one actor, two Q heads, one stream.

The update is the F = 1 case of `drqv2_core`; this module fixes the spec.
"""
from __future__ import annotations

import dataclasses

from s2p_jax.agents.drqv2_core import (AgentSpec, AgentState, DrQV2Config, act, init,  # noqa: F401
                                   update, update_many)


def make_spec(obs_shape=(3, 96, 96, 3), action_dim: int = 4,
              config: DrQV2Config | None = None) -> AgentSpec:
    """Spec for a single-stream DrQ-v2 agent (a = (a_x, a_y, a_z, a_r))."""
    config = config or DrQV2Config()
    config = dataclasses.replace(config, stddev_clips=tuple(config.stddev_clips[:1]))
    return AgentSpec(obs_shape=tuple(obs_shape), action_dims=(action_dim,), config=config)
