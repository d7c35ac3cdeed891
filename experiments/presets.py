"""Named run configs: overrides of the config tree (experiments.config), and the paper's grids.

A preset is a dict of overrides of `experiments.config.RunConfig`'s defaults (the
paper's appendix table, DrQ-v2's where it is silent), nested by group or dotted
(`{"train": {"frames": 4000}}` or `{"train.frames": 4000}`). For the paper's figures it
also has the (task, method) grid it covers: one `experiments.run` call trains one
task and method for `num_seeds` seeds; `commands(name)` lists the calls a figure needs.
This module is data: experiments.config applies it.
"""
from __future__ import annotations

from mjx_envs import shapes

TASKS = shapes.TASKS   # the task registry's names (mjx_envs.shapes.PEG_TASKS)

PRESETS: dict[str, dict] = {
    # The paper's full config (SPEC.md s5), one seed: the tree's defaults.
    "default": {},
    # Finishes on a 2-core CPU in a few minutes (mostly MJX compile time): tiny
    # images and networks, 2 envs, short episodes, a few thousand frames.
    "smoke": {"env": dict(image_size=24, max_episode_steps=40,
                          dr_ramp_frames=2_000),   # with --env.domain_randomization: full strength at half the budget
              "agent": dict(batch_size=16, num_expl_steps=200, channels=(8, 16), feature_dim=16,
                            hidden_dims=(32,), conv_impl="im2col"),
              "train": dict(frames=4_000, num_envs=2, eval_every=1_000, eval_episodes=4, checkpoint_every=2_000,
                            log_every=200, warmup_frames=400, videos=3)},
    # The paper's config plus the yaw-shaping deviation that made trapezoid and
    # X-shape learn in our runs (docs/learning.md); not the paper's reward.
    "shaped": {"reward.reach_orientation_scale": 2.0},
    # Fig. rr_2: ten tasks, S2P-DrQ-v2 vs DrQ-v2 and MAPLE, 5 seeds, no force penalty.
    "fig_benchmark": {"num_seeds": 5},
    # Fig. rr_force: force-penalised X / V; DrQ-v2 runs its planned AR-1 sequence, MAPLE AR 1.
    "fig_force": {"num_seeds": 5, "reward.force_penalty": True},
    # Action-repeat ablation: S2P with AR 2 (4 env steps a decision) on force-penalised X / V.
    "ablation_ar": {"num_seeds": 5, "reward.force_penalty": True, "env.action_repeat": 2},
    # Fig. rr_sac: S2P on SAC (S2P-SAC) on force-penalised X / V, against MAPLE (the text
    # compares them on X); its MAPLE runs have the config of fig_force's.
    "ablation_sac": {"num_seeds": 5, "reward.force_penalty": True},
    # The paper's sim2real recipe ("Real-world Experiments"): S2P-SVEA (scheme s2p_sim2real)
    # with curriculum domain randomisation of light, appearance, camera pose and dynamics,
    # evaluated in the default scene. The frozen encoder and actor at transfer are the
    # deployment side, outside this code base.
    "sim2real": {"method": "svea", "env.domain_randomization": True},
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
    """The preset's whole config as {bare field name: value} (older callers' flat form;
    experiments.config.preset_values gives the dotted one)."""
    if name not in PRESETS:
        raise KeyError(name)
    from experiments import config
    return {k.rpartition(".")[2]: v for k, v in config.preset_values(name).items() if k != "preset"}


def __getattr__(name: str):
    if name == "DEFAULT":   # the tree's defaults, flat (older callers)
        return resolve("default")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def commands(name: str, logdir: str = "runs") -> list[str]:
    """The experiments.run calls that make up a preset's figure (one per task and method)."""
    tasks, methods = GRIDS.get(name, (("trapezoid",), ("s2p_drqv2",)))
    return [f"python -m experiments.run --preset={name} --task={t} --method={m} "
            f"--logdir={logdir}/{name}/{t}/{m}" for t in tasks for m in methods]
