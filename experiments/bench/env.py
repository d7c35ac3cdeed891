"""Control steps/s of the batched env (OSC substeps included, no rendering).

    python -m experiments.bench env --num_envs 64 1024 4096 [--task=trapezoid]
        [--substeps=8] [--timestep=0.005] [--iterations=10] [--steps=20]

Times jit(scan(vmap(step))) over `--steps` control steps with random actions,
block_until_ready, excluding compile. One control step = `substeps` physics
steps with the OSC evaluated at each.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import datetime
import time

import jax
import jax.numpy as jnp

from experiments import validate
from mjx_envs import env as env_lib


def bench(task: str, num_envs: int, steps: int, **env_overrides) -> dict:
    env = env_lib.PegInHole(env_lib.EnvConfig(task=task, observation="state", **env_overrides))
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))

    @jax.jit
    def rollout(states, key):
        def one(states, key):
            actions = jax.random.uniform(key, (num_envs, 4), minval=-1.0, maxval=1.0)
            actions = actions.at[:, 2].set(-0.5)  # drift down so contacts happen
            states = jax.vmap(env.step)(states, actions)
            return states, states.metrics["blowup"]
        return jax.lax.scan(one, states, jax.random.split(key, steps))

    t0 = time.perf_counter()
    out, _ = rollout(states, jax.random.PRNGKey(1))
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out, blowups = rollout(out, jax.random.PRNGKey(2))
    jax.block_until_ready(out)
    dt = time.perf_counter() - t0
    return {"task": task, "num_envs": num_envs, "steps_per_s": num_envs * steps / dt,
            "ms_per_step": 1e3 * dt / steps, "compile_s": compile_s,
            "blowups": int(blowups.sum()), "contact_steps": int((out.metrics["contact_force"] > 0).sum())}


GPU_NUM_ENVS, CPU_NUM_ENVS = [64, 1024, 4096], [16, 64]


def build_parser():
    p = validate.Parser(prog="python -m experiments.bench env", description=__doc__)
    validate.backend_sized(p, "num_envs", GPU_NUM_ENVS, CPU_NUM_ENVS, "batch sizes timed, space-separated",
                           type=int, nargs="+")
    p.add_argument("--task", default="trapezoid", help="peg/hole task")
    p.add_argument("--steps", type=int, default=20, help="control steps per timed rollout")
    p.add_argument("--substeps", type=int, default=env_lib.EnvConfig.substeps, help="physics steps per control step")
    p.add_argument("--timestep", type=float, default=env_lib.EnvConfig.timestep, help="physics timestep in s")
    p.add_argument("--iterations", type=int, default=env_lib.EnvConfig.solver_iterations, help="solver iterations")
    p.add_argument("--ls_iterations", type=int, default=env_lib.EnvConfig.ls_iterations,
                   help="line-search iterations")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    validate.task(args.task)
    args.num_envs = validate.by_backend(args.num_envs, GPU_NUM_ENVS, CPU_NUM_ENVS, "num_envs")
    print(f"# bench env  {datetime.date.today()}  device={jax.devices()[0].device_kind}  task={args.task} "
          f"timestep={args.timestep} substeps={args.substeps} iterations={args.iterations}/{args.ls_iterations}")
    print(f"{'num_envs':>8} {'ctrl steps/s':>13} {'ms/step':>9} {'compile s':>10} {'blowups':>8}")
    for n in args.num_envs:
        r = bench(args.task, n, args.steps, substeps=args.substeps, timestep=args.timestep,
                  solver_iterations=args.iterations, ls_iterations=args.ls_iterations)
        print(f"{n:>8} {r['steps_per_s']:>13.0f} {r['ms_per_step']:>9.2f} {r['compile_s']:>10.1f} "
              f"{r['blowups']:>8d}", flush=True)


if __name__ == "__main__":
    main()
