"""The method registry: a run's `method` name -> its agent module and primitive schemes.

Agents are imported here, statically, so a reader (or a tool) finds every user of
an agent module; experiments.training builds from it and experiments.config lists
its names in --help.
"""
from __future__ import annotations

import dataclasses

from s2p_jax.agents import drqv2, maple, s2p_drqv2, s2p_sac, svea
from s2p_jax.agents.base import AgentModule


@dataclasses.dataclass(frozen=True)
class Method:
    """How a method maps onto an agent module and a primitive scheme."""

    agent: AgentModule    # the agent's module (s2p_jax.agents.base.AgentModule)
    scheme: str           # mjx_envs.wrappers scheme, unconstrained tasks
    force_scheme: str     # scheme under the force penalty (SPEC.md s3, s6)

    def make_spec(self, obs_shape, action_dims, agent_config):
        """The agent module's make_spec(obs_shape, *per-stream dims, config=...)."""
        return self.agent.make_spec(tuple(obs_shape), *action_dims, config=agent_config)


# Method names as runs store them (config.json "method").
METHODS = {
    "s2p_drqv2": Method(s2p_drqv2, "s2p", "s2p_force"),
    "drqv2": Method(drqv2, "drqv2", "drqv2_planned"),
    "s2p_sac": Method(s2p_sac, "s2p", "s2p_force"),
    "maple": Method(maple, "maple", "maple_force"),
    "svea": Method(svea, "s2p_sim2real", "s2p_sim2real"),
}
PLANNED_METHODS: tuple = ()   # SPEC.md s6: every method has landed; a planned one errors "not implemented yet"
