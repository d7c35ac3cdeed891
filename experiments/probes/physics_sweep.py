"""Choose timestep / substeps / solver iterations by measurement.

    python -m experiments.probes.physics_sweep --tasks x_shape rj45 --episodes 128

For each physics setting (same 40 ms control period): scripted-policy success
and mean episode length, the deepest contact penetration and any blow-ups
over those episodes, and control steps/s at `--num_envs` (no rendering).
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import datetime

import jax
import jax.numpy as jnp
import numpy as np

from experiments import validate
from experiments.bench import env as bench_env
from mjx_envs import env as env_lib, scripted, wrappers

SETTINGS = (  # (timestep, substeps, iterations, ls_iterations)
    (0.005, 8, 10, 10),
    (0.005, 8, 4, 4),
    (0.002, 20, 10, 10),
    (0.010, 4, 10, 10),
    (0.005, 8, 20, 20),
)


def scripted_stats(task, episodes, timestep, substeps, iters, ls_iters, seed=0):
    cfg = env_lib.EnvConfig(task=task, observation="state", timestep=timestep, substeps=substeps,
                            solver_iterations=iters, ls_iterations=ls_iters)
    env = env_lib.PegInHole(cfg)
    scheme = wrappers.make_scheme("s2p")
    senv = wrappers.SchemeEnv(env, scheme)
    policy = scripted.scripted_policy(env, scheme)

    def episode(rng):
        def decision(carry, _):
            state, success, pen = carry
            state = senv.step(state, policy)
            return (state, success | state.env.metrics["success"],
                    jnp.maximum(pen, state.env.metrics["penetration"])), state.env.metrics["blowup"]
        (state, success, pen), blow = jax.lax.scan(
            decision, (senv.reset(rng), jnp.zeros((), bool), jnp.zeros(())), None,
            length=senv.decisions_per_episode)
        return success, state.frames, pen, jnp.any(blow)

    s, n, pen, blow = jax.device_get(jax.jit(jax.vmap(episode))(
        jax.random.split(jax.random.PRNGKey(seed), episodes)))
    return float(np.mean(s)), float(np.mean(n)), float(np.max(pen)), int(np.sum(blow))


GPU_EPISODES, CPU_EPISODES = 128, 16
GPU_NUM_ENVS, CPU_NUM_ENVS = 4096, 64


def build_parser():
    p = validate.Parser(prog="python -m experiments.probes.physics_sweep", description=__doc__)
    validate.tasks_flag(p, ["x_shape", "rj45"])
    validate.backend_sized(p, "episodes", GPU_EPISODES, CPU_EPISODES, "scripted episodes per task and setting",
                           type=int)
    validate.backend_sized(p, "num_envs", GPU_NUM_ENVS, CPU_NUM_ENVS, "envs of the speed measurement", type=int)
    p.add_argument("--settings", type=int, nargs="*", default=None, choices=range(len(SETTINGS)), metavar="I",
                   help="indices into SETTINGS (timestep, substeps, iterations, ls_iterations): "
                        + ", ".join(f"{i}: {s}" for i, s in enumerate(SETTINGS)) + " [default: all]")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    args.episodes = validate.positive_int("episodes", validate.by_backend(args.episodes, GPU_EPISODES, CPU_EPISODES,
                                                                          "episodes"))
    args.num_envs = validate.num_envs(validate.by_backend(args.num_envs, GPU_NUM_ENVS, CPU_NUM_ENVS, "num_envs"))
    print(f"# physics sweep {datetime.date.today()} device={jax.devices()[0].device_kind}")
    print(f"{'dt':>6} {'sub':>4} {'iters':>6} {'task':>8} {'success':>8} {'len':>6} {'max pen mm':>10} "
          f"{'blowups':>8} {'ctrl steps/s':>13}")
    settings = SETTINGS if args.settings is None else [SETTINGS[i] for i in args.settings]
    for dt, sub, it, ls in settings:
        speed = bench_env.bench(args.tasks[0], args.num_envs, 10, timestep=dt, substeps=sub,
                                solver_iterations=it, ls_iterations=ls)["steps_per_s"]
        for task in args.tasks:
            s, n, pen, blow = scripted_stats(task, args.episodes, dt, sub, it, ls)
            print(f"{dt:>6} {sub:>4} {it:>3}/{ls:<2} {task:>8} {s:>8.1%} {n:>6.1f} {pen * 1e3:>10.3f} "
                  f"{blow:>8d} {speed:>13.0f}", flush=True)


if __name__ == "__main__":
    main()
