"""How much does the yaw matter? Privileged straight-down policies, three yaw rules.

    python tools/yaw_probe.py [--task trapezoid] [--episodes 32]

Each policy moves the peg tip over the hole centre, descends once within 2 mm
laterally, and treats the yaw in one of three ways:
- `none`: never turns (keeps the reset yaw, uniform in +-0.3 rad);
- `noise`: yaw action N(0, 0.3^2), an unshaped random walk;
- `fix`: turns to the hole's yaw (what the scripted policy does).
Printed per rule: episodes by the highest reward stage reached (0 reaching,
1 alignment, 2 insertion, 3 completion) and the final yaw errors. This is
evidence for docs/learning.md: how often a learner that ignores the yaw could
still succeed, and that turning the yaw is what the rest needs.
"""
from __future__ import annotations


import mjx_envs  # noqa: F401  (XLA CPU flag before jax)

import jax
import jax.numpy as jnp
import numpy as np

from experiments import validate
from mjx_envs.env import EnvConfig, PegInHole

YAW_RULES = ("none", "noise", "fix")


def straight_down(env: PegInHole, state, key, yaw_rule: str) -> jax.Array:
    obs = env.state_obs(state.data)
    rel, yaw = obs[:3], obs[3]
    scale = env.config.pos_action_scale
    a_xy = -rel[:2] / scale
    a_z = jnp.where(jnp.linalg.norm(rel[:2]) < 0.002, -1.0, (0.003 - rel[2]) / scale)
    a_r = {"none": jnp.zeros(()), "noise": 0.3 * jax.random.normal(key),
           "fix": -yaw / env.config.yaw_action_scale}[yaw_rule]
    return jnp.clip(jnp.array([a_xy[0], a_xy[1], a_z, a_r]), -1.0, 1.0)


def probe(env: PegInHole, yaw_rule: str, episodes: int, seed: int = 0):
    """(highest stage per episode, final yaw error in rad per episode)."""
    def episode(key):
        s = env.reset(key)

        def body(carry, k):
            s, top = carry
            s2 = env.step(s, straight_down(env, s, k, yaw_rule))
            s2 = jax.tree.map(lambda old, new: jnp.where(s.done, old, new), s, s2)  # hold after done
            return (s2, jnp.maximum(top, s2.metrics["stage"])), None

        (s, top), _ = jax.lax.scan(body, (s, jnp.zeros((), jnp.int32)),
                                   jax.random.split(key, env.config.max_episode_steps))
        return top, s.metrics["orientation_error"]

    return jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(seed), episodes))


def build_parser():
    p = validate.Parser(prog="python tools/yaw_probe.py", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="trapezoid", type=validate.task, help="peg/hole task")
    p.add_argument("--episodes", type=int, default=32, help="episodes per yaw rule")
    return p


def main(argv=None):
    a = build_parser().parse_args(argv)
    env = PegInHole(EnvConfig(task=a.task, observation="state"))
    print(f"task {a.task}, {a.episodes} episodes of {env.config.max_episode_steps} env steps, seed 0")
    for rule in YAW_RULES:
        top, err = (np.asarray(x) for x in probe(env, rule, a.episodes))
        hist = np.bincount(top, minlength=4)
        print(f"yaw {rule:5s}: episodes by highest stage (reach, align, insert, complete) {hist.tolist()}; "
              f"success {hist[3] / a.episodes:.0%}; final yaw error deg median "
              f"{np.degrees(np.median(err)):.1f}, max {np.degrees(err.max()):.1f}")


if __name__ == "__main__":
    main()
