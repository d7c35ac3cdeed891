"""S2P-DrQ-v2 (SPEC.md s5): shared encoder, actor_loc / actor_ins, four Q heads.

Stream 0 = location (o_loc -> a_loc), stream 1 = insertion (o_ins -> a_ins).
Q_phi1,2 on (h_loc, a_loc) and Q_varphi1,2 on (h_ins, a_ins) are the critic
params stacked (2 streams, 2 heads); the losses are `drqv2_core`'s F = 2 case.
"""
from __future__ import annotations

from s2p_jax.agents.drqv2_core import (AgentSpec, AgentState, DrQV2Config, act, init,  # noqa: F401
                                   update, update_many)

LOC, INS = 0, 1


def make_spec(obs_shape=(3, 96, 96, 3), loc_dim: int = 4, ins_dim: int = 1,
              config: DrQV2Config | None = None) -> AgentSpec:
    """Unconstrained S2P: a_loc = (a_x, a_y, a_z, a_r), a_ins = (a_z,).

    Force-constrained / sim2real schemes change only the dims (the env maps
    them to the 4-DOF command).
    """
    config = config or DrQV2Config()
    assert len(config.stddev_clips) >= 2, "S2P needs (c_loc, c_ins)"
    return AgentSpec(obs_shape=tuple(obs_shape), action_dims=(loc_dim, ins_dim), config=config)
