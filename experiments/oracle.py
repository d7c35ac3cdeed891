"""Success rate of the scripted privileged policy.

    python -m experiments.oracle --tasks trapezoid x_shape --episodes=100 --num_envs=100
    python -m experiments.oracle --tasks all
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (sets XLA flags before jax)

import time

from experiments import validate

# mjx_envs.wrappers.SCHEME_NAMES, here so the flags are checked before MuJoCo and jax import
SCHEME_NAMES = ("s2p", "s2p_force", "s2p_sim2real", "drqv2", "drqv2_planned", "maple", "maple_force",
                "single")


def evaluate(task: str, episodes: int, num_envs: int, scheme_name: str = "s2p", seed: int = 0,
             env_config: env_lib.EnvConfig | None = None) -> dict:
    """Runs ceil(episodes / num_envs) rounds of full episodes; returns success and length."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from mjx_envs import env as env_lib, scripted, wrappers
    cfg = env_config or env_lib.EnvConfig(task=task, observation="state")
    env = env_lib.PegInHole(cfg)
    scheme = wrappers.make_scheme(scheme_name)
    senv = wrappers.SchemeEnv(env, scheme)
    policy = scripted.scripted_policy(env, scheme)

    def episode(rng):
        state = senv.reset(rng)

        def decision(carry, _):
            state, success, length = carry
            state = senv.step(state, policy)
            success = success | state.env.metrics["success"]
            return (state, success, length), state.env.metrics["blowup"]

        (state, success, _), blowups = jax.lax.scan(
            decision, (state, jnp.zeros((), bool), jnp.zeros((), jnp.int32)), None,
            length=senv.decisions_per_episode)
        return success, state.frames, jnp.any(blowups)

    run = jax.jit(jax.vmap(episode))
    rounds = -(-episodes // num_envs)
    successes, lengths, blowups = [], [], []
    key = jax.random.PRNGKey(seed)
    for _ in range(rounds):
        key, sub = jax.random.split(key)
        s, n, b = jax.device_get(run(jax.random.split(sub, num_envs)))
        successes.append(s), lengths.append(n), blowups.append(b)
    successes = np.concatenate(successes)[:episodes]
    lengths = np.concatenate(lengths)[:episodes]
    blowups = np.concatenate(blowups)[:episodes]
    return {"task": task, "episodes": int(episodes), "success_rate": float(successes.mean()),
            "mean_length": float(lengths.mean()), "blowups": int(blowups.sum())}


def build_parser():
    p = validate.Parser(prog="python -m experiments.oracle", description=__doc__)
    validate.tasks_flag(p, ["trapezoid"], extra=("all",))
    p.add_argument("--episodes", type=int, default=100, help="episodes per task")
    p.add_argument("--num_envs", type=int, default=100, help="parallel envs (episodes run in rounds of this many)")
    p.add_argument("--scheme", default="s2p", help=f"one of {', '.join(SCHEME_NAMES)}")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the resets")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    tasks = validate.expand_tasks(args.tasks)
    validate.positive_int("episodes", args.episodes)
    validate.num_envs(args.num_envs)
    validate.choice("scheme", args.scheme, SCHEME_NAMES)
    validate.seed(args.seed)
    print(f"{'task':<12} {'success':>8} {'mean len':>9} {'blowups':>8} {'seconds':>8}")
    for task in tasks:
        t0 = time.time()
        r = evaluate(task, args.episodes, args.num_envs, args.scheme, args.seed)
        print(f"{task:<12} {r['success_rate']:>8.2%} {r['mean_length']:>9.1f} {r['blowups']:>8d} "
              f"{time.time() - t0:>8.1f}", flush=True)


if __name__ == "__main__":
    main()
