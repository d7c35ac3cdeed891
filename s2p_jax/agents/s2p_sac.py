"""S2P-SAC (paper s. "Generalization to SAC", Eq. sac_s2p): the S2P split on SAC.

Stream 0 = location, stream 1 = insertion, as S2P-DrQ-v2; two stochastic
policies with their own temperatures and entropy targets, the four Q heads
and the shared encoder of S2P-DrQ-v2. The equations are `sac`'s F = 2 case.
"""
from __future__ import annotations

from s2p_jax.agents.drqv2_core import AgentSpec, DrQV2Config
from s2p_jax.agents.sac import SACConfig, SACState, act, init, update, update_many  # noqa: F401

LOC, INS = 0, 1


def make_spec(obs_shape=(3, 96, 96, 3), loc_dim: int = 4, ins_dim: int = 1,
              config: DrQV2Config | None = None) -> AgentSpec:
    """Unconstrained S2P dims, a_loc = (a_x, a_y, a_z, a_r), a_ins = (a_z,); a plain
    DrQV2Config (the CLI's) becomes a SACConfig with SAC's defaults."""
    return AgentSpec(obs_shape=tuple(obs_shape), action_dims=(loc_dim, ins_dim),
                     config=SACConfig.of(config))
