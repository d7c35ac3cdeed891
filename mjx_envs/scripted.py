"""A scripted privileged policy: locate above the hole, align yaw, descend.

It reads the privileged state observation (`PegInHole.state_obs`), so it
checks the env, the controller and the contact model, not the learner.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from mjx_envs.env import PegInHole
from mjx_envs.wrappers import Scheme


@dataclasses.dataclass(frozen=True)
class ScriptedConfig:
    hover_height: float = 0.005    # m above the surface while not yet aligned
    lateral_tol: float = 0.0008    # m: aligned enough to descend
    yaw_tol: float = 0.02          # rad


def scripted_command(env: PegInHole, state_obs: jnp.ndarray, cfg: ScriptedConfig = ScriptedConfig()) -> jnp.ndarray:
    """The full 4-vector command (a_x, a_y, a_z, a_r) in [-1, 1]."""
    rel, yaw = state_obs[:3], state_obs[3]
    pos_scale, yaw_scale = env.config.pos_action_scale, env.config.yaw_action_scale
    a_xy = -rel[:2] / pos_scale
    a_r = -yaw / yaw_scale
    inside = rel[2] < 0.0
    aligned = (jnp.linalg.norm(rel[:2]) < cfg.lateral_tol) & (jnp.abs(yaw) < cfg.yaw_tol)
    a_z = jnp.where(aligned | inside, -1.0, (cfg.hover_height - rel[2]) / pos_scale)
    return jnp.clip(jnp.array([a_xy[0], a_xy[1], a_z, a_r]), -1.0, 1.0)


def scripted_policy(env: PegInHole, scheme: Scheme, cfg: ScriptedConfig = ScriptedConfig()):
    """policy_fn(stream, obs_stack, state) for `SchemeEnv.step`; reads the privileged state."""
    def policy(stream, obs_stack, state):
        del obs_stack
        cmd = scripted_command(env, env.state_obs(state.env.data), cfg)
        return cmd[jnp.asarray(scheme.streams[stream].dims)]
    return policy
