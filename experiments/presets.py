"""Named run configs: the paper's experiments and a CPU smoke test.

A preset is a dict of RunConfig overrides (experiments.run) plus, for the
paper's figures, the (task, method) grid it covers: one `experiments.run`
call trains one task and method for `num_seeds` seeds; `commands(name)` lists
the calls a figure needs.
"""
from __future__ import annotations

from mjx_envs import shapes

TASKS = shapes.TASKS   # the task registry's names (mjx_envs.shapes.PEG_TASKS)

# The paper's appendix table (plus DrQ-v2 defaults where it is silent).
DEFAULT = dict(frames=60_000, num_envs=64, num_seeds=1, utd=2, batch_size=256, image_size=96,
               force_penalty=False, terminal_on_success=False, reach_orientation_scale=0.0, complete_dist_mm=1.0,
               action_repeat=None,
               eval_every=2_500, eval_episodes=10,
               checkpoint_every=10_000, log_every=2_560, warmup_frames=4_000,
               num_expl_steps=2_000, stddev_schedule_unit="decisions", max_episode_steps=200, channels=(32, 64, 128, 256),
               feature_dim=64, hidden_dims=(1024, 1024), conv_impl="xla", videos=4,
               seed_updates="auto",   # experiments.run.resolve_seed_updates
               # Curriculum domain randomisation (docs/env.md): off unless asked for (preset
               # sim2real). When on, the strength ramps 0 -> 1 over the first half of the
               # paper's 60k frames (the paper gives no schedule; our reading).
               domain_randomization=False, dr_start_frames=0, dr_ramp_frames=30_000,
               eval_domain_randomization=False)

PRESETS: dict[str, dict] = {
    # The paper's full config (SPEC.md s5), one seed.
    "default": {},
    # Finishes on a 2-core CPU in a few minutes (mostly MJX compile time): tiny
    # images and networks, 2 envs, short episodes, a few thousand frames.
    "smoke": dict(frames=4_000, num_envs=2, utd=2, batch_size=16, image_size=24, eval_every=1_000,
                  eval_episodes=4, checkpoint_every=2_000, log_every=200, warmup_frames=400,
                  num_expl_steps=200, max_episode_steps=40, channels=(8, 16), feature_dim=16,
                  hidden_dims=(32,), conv_impl="im2col", videos=3,
                  dr_ramp_frames=2_000),   # with --domain_randomization: full strength at half the budget
    # The paper's config plus the yaw-shaping deviation that made trapezoid and
    # X-shape learn in our runs (docs/learning.md); not the paper's reward.
    "shaped": dict(reach_orientation_scale=2.0),
    # Fig. rr_2: ten tasks, S2P-DrQ-v2 vs DrQ-v2 and MAPLE, 5 seeds, no force penalty.
    "fig_benchmark": dict(num_seeds=5),
    # Fig. rr_force: force-penalised X / V; DrQ-v2 runs its planned AR-1 sequence, MAPLE AR 1.
    "fig_force": dict(num_seeds=5, force_penalty=True),
    # Action-repeat ablation: S2P with AR 2 (4 env steps a decision) on force-penalised X / V.
    "ablation_ar": dict(num_seeds=5, force_penalty=True, action_repeat=2),
    # Fig. rr_sac: S2P on SAC (S2P-SAC) on force-penalised X / V, against MAPLE (the text
    # compares them on X); its MAPLE runs have the config of fig_force's.
    "ablation_sac": dict(num_seeds=5, force_penalty=True),
    # The paper's sim2real recipe ("Real-world Experiments"): S2P-SVEA (scheme s2p_sim2real)
    # with curriculum domain randomisation of light, appearance, camera pose and dynamics,
    # evaluated in the default scene. The frozen encoder and actor at transfer are the
    # deployment side, outside this code base.
    "sim2real": dict(method="svea", domain_randomization=True),
}

# (tasks, methods) each figure covers.
GRIDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "fig_benchmark": (TASKS, ("s2p_drqv2", "drqv2", "maple")),
    "fig_force": (("x_shape", "v_shape"), ("s2p_drqv2", "drqv2", "maple")),
    "ablation_ar": (("x_shape", "v_shape"), ("s2p_drqv2",)),
    "ablation_sac": (("x_shape", "v_shape"), ("s2p_sac", "maple")),
    # Tab. test_result: the five tasks transferred to the real robot.
    "sim2real": (("square", "triangle", "x_shape", "v_shape", "trapezoid"), ("svea",)),
}


def resolve(name: str) -> dict:
    """DEFAULT overridden by the preset's fields."""
    if name not in PRESETS:
        raise KeyError(name)
    return {**DEFAULT, **PRESETS[name]}


def commands(name: str, logdir: str = "runs") -> list[str]:
    """The experiments.run calls that make up a preset's figure (one per task and method)."""
    tasks, methods = GRIDS.get(name, (("trapezoid",), ("s2p_drqv2",)))
    return [f"python -m experiments.run --preset={name} --task={t} --method={m} "
            f"--logdir={logdir}/{name}/{t}/{m}" for t in tasks for m in methods]
