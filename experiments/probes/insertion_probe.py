"""Can a peg that is in the hole but off-centre still complete? (issue 6, the hole phase)

    python -m experiments.probes.insertion_probe --tasks trapezoid x_shape

Every learning run went through evals that end in the insertion stage without
completing (docs/learning.md). Completion needs the tip within eps_f = 1 mm of
the hole's bottom centre, and the clearance is 1.25 mm per side.
This probe starts the peg upright 2 mm above the hole with a lateral offset
(radius `--offsets_mm` along `--directions` directions) and a yaw error, then
runs fixed commands on the real env (state observation, no rendering):

- `push`: a_z = -1 for `--push_steps` env steps (what a saturated insertion
  action does; S2P's insertion primitive moves only z);
- then `recentre`: xy commanded back to the centre for `--recentre_steps`
  steps, with a_z = -1 held (`push+xy`) or a_z = 0 (`xy, no push`).

It prints, per start offset, the depth reached, the lateral offset and ds2 at
the end of each phase, and whether completion fired. No learner involved.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import datetime

import jax
import jax.numpy as jnp
import numpy as np

from experiments import validate
from mjx_envs import env as env_lib


# (name, a_z held while xy is commanded back to the centre)
RECENTRE_MODES = (("push+xy", -1.0), ("xy, no push", 0.0))


def probe(task: str, offsets_mm, yaw_deg: float, push_steps: int, recentre_steps: int, directions: int = 1):
    """Per start (offset radius x direction, radius-major): end-of-phase (depth, lateral, ds2, angle, done)."""
    env = env_lib.PegInHole(env_lib.EnvConfig(task=task, observation="state"))
    scale = env.config.pos_action_scale

    def run(start_xy):
        state = env.state_at(jnp.concatenate([start_xy, jnp.array([0.002])]), jnp.deg2rad(yaw_deg))

        def step(carry, cmd_fn):
            s, done = carry
            new = env.step(s, cmd_fn(s))
            new = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), s, new)
            return (new, done | new.metrics["success"]), None

        def push(s):
            return jnp.array([0.0, 0.0, -1.0, 0.0])

        def recentre(z):
            def cmd(s):
                rel = env.state_obs(s.data)[:2]
                return jnp.concatenate([jnp.clip(-rel / scale, -1, 1), jnp.array([z, 0.0])])
            return cmd

        def phase(carry, fn, n):
            carry, _ = jax.lax.scan(lambda c, _: step(c, fn), carry, None, length=n)
            _, ds2, angle, depth, lateral = env.pose_errors(carry[0].data)
            return carry, jnp.stack([depth, lateral, ds2, angle, carry[1].astype(jnp.float32)])

        carry, after_push = phase((state, jnp.zeros((), bool)), push, push_steps)
        # both recentre modes continue from the same pushed state
        return after_push, [phase(carry, recentre(z), recentre_steps)[1] for _, z in RECENTRE_MODES]

    angles = 2 * np.pi * np.arange(directions) / directions
    starts = np.asarray(offsets_mm)[:, None, None] * 1e-3 * np.stack([np.cos(angles), np.sin(angles)], -1)
    starts = jnp.asarray(starts.reshape(-1, 2), jnp.float32)
    after_push, after_recentre = jax.device_get(jax.jit(jax.vmap(run))(starts))
    return {name: (after_push, rec) for (name, _), rec in zip(RECENTRE_MODES, after_recentre)}


def build_parser():
    p = validate.Parser(prog="python -m experiments.probes.insertion_probe", description=__doc__)
    validate.tasks_flag(p, ["trapezoid", "x_shape"])
    p.add_argument("--offsets_mm", type=float, nargs="+", default=[0.0, 0.5, 0.9, 1.1, 1.5, 2.5, 4.0],
                   help="start offset radii from the hole's centre in mm, space-separated")
    p.add_argument("--yaw_deg", type=float, default=0.5, help="start yaw error in degrees")
    p.add_argument("--push_steps", type=int, default=25, help="env steps of a_z = -1")
    p.add_argument("--recentre_steps", type=int, default=25, help="env steps of the xy recentring")
    p.add_argument("--directions", type=int, default=1,
                   help="start offsets along this many directions (1: +x only)")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    if args.directions < 1 or min(args.push_steps, args.recentre_steps) < 1:
        p.error(f"--directions={args.directions}, --push_steps={args.push_steps} and "
                f"--recentre_steps={args.recentre_steps} must all be >= 1")
    print(f"# {datetime.date.today()} jax {jax.__version__} on {jax.devices()[0].platform}; "
          f"start 2 mm above the hole, yaw {args.yaw_deg} deg; push {args.push_steps} steps, "
          f"then recentre {args.recentre_steps} steps")
    print("task       r_mm  dir | after push: depth lat ds2 (mm) done | recentre mode   : depth lat ds2 (mm) done")
    for task in args.tasks:
        res = probe(task, args.offsets_mm, args.yaw_deg, args.push_steps, args.recentre_steps,
                    args.directions)
        starts = [(r, 360 * k // args.directions) for r in args.offsets_mm for k in range(args.directions)]
        for mode, (push, rec) in res.items():
            for i, (dx, deg) in enumerate(starts):
                d, lat, ds2, _, done = push[i] * np.array([1e3, 1e3, 1e3, 1, 1])
                rd, rlat, rds2, _, rdone = rec[i] * np.array([1e3, 1e3, 1e3, 1, 1])
                print(f"{task:10s} {dx:5.2f} {deg:4d} | {d:6.2f} {lat:5.2f} {ds2:5.2f} {bool(done)!s:5} | "
                      f"{mode:15s}: {rd:6.2f} {rlat:5.2f} {rds2:5.2f} {bool(rdone)!s:5}")
        print(summary(task, res))


def summary(task: str, res: dict, bottom_mm: float = 20.0) -> str:
    """One line: how many starts reached the bottom, where they sat, and what completed."""
    push = next(iter(res.values()))[0]
    depth, lateral, ds2, done = 1e3 * push[:, 0], 1e3 * push[:, 1], 1e3 * push[:, 2], push[:, 4] > 0
    bottomed = depth > bottom_mm
    line = f"# {task}: {int(bottomed.sum())} of {len(depth)} starts reached the bottom"
    if not bottomed.any():
        return line
    line += (f", {lateral[bottomed].min():.2f}-{lateral[bottomed].max():.2f} mm off-centre "
             f"(ds2 <= {ds2[bottomed].max():.2f} mm); {int(done[bottomed].sum())} completed on the push")
    left = bottomed & ~done
    for mode, (_, rec) in res.items():
        line += f"; {mode}: {int((rec[:, 4] > 0)[left].sum())} of the other {int(left.sum())} completed"
    return line


if __name__ == "__main__":
    main()
