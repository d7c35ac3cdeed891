"""The compiled training loop: act -> env step per stream -> replay insert -> UTD updates.

PureJaxRL style: `make_train(env, agent, spec, config)` returns pure functions
`init(keys)`, `run_chunk(state)` and `evaluate(agent, keys)`. `run_chunk` is
one jitted, donated `lax.scan` over `config.chunk_iters` vector steps; Python
only runs between chunks (logging, evaluation, checkpoints), and nothing
leaves the device inside a chunk.

Every per-seed quantity carries a leading seed axis (`jax.vmap` over seeds),
so `num_seeds` seeds train in one program. The vector-step counter
`TrainState.iteration` is outside that vmap: it is the same for every seed,
which keeps the warm-up gate a real `lax.cond` (a batched predicate would turn
it into a select that runs the update branch anyway).

The env side is a protocol, not an import (s2p_jax knows nothing of MuJoCo):
`EnvFns` holds single-env pure functions and the env state must expose `.obs`
(frame stack of the stream to act next), `.reward` (reward of the decision),
`.done`, `.first` and `.frames` (env steps since reset). This is
`mjx_envs.wrappers.SchemeEnv`'s state; `experiments.run` wires it up.

Readings (docs/training.md): `frames` in the state is the count of env steps
actually executed, summed over a seed's envs. The agents' `step` (the noise
schedule and the uniform-action phase) is DrQ-v2's `global_step`, agent steps:
`frames // frames_per_decision`, decisions summed over envs. The budget, the logs and the
eval / checkpoint schedule count *nominal* frames, `iteration * num_envs *
frames_per_decision`, the same for every seed. Updates start once the nominal
frames reach `warmup_frames` (DrQ-v2's num_seed_frames).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from s2p_jax import replay as replay_lib


@dataclasses.dataclass(frozen=True)
class EnvFns:
    """Single-env pure functions of the env side plus its static facts (train vmaps them)."""

    reset: Callable            # rng -> state
    step_stream: Callable      # (state, stream (static int), action) -> state
    auto_reset: Callable       # state -> state (resets only if state.done)
    success: Callable          # state -> bool: the state is a success
    action_dims: tuple         # per stream
    obs_shape: tuple           # one stream's frame stack (S, H, W, 3)
    frames_per_decision: int   # env steps of one decision (S2P: 2, DrQ-v2 AR 2: 2)
    decisions_per_episode: int
    # Optional (state, stream (traced int32), action padded to max(action_dims)) -> state:
    # one compiled env step for every stream (the loop scans over streams). Without
    # it the loop switches over step_stream, which compiles one copy per stream.
    step_any: Callable | None = None
    # Optional state -> {name: scalar}: what evaluation reports of each episode's
    # final state (mean over eval envs, as eval_<name>); a "stage" entry also
    # gives eval_max_stage, the highest stage an episode reached.
    diagnostics: Callable | None = None
    # Optional names of the values of diagnostics' "stage" (0, 1, ...): evaluation also
    # reports eval_end_<name>, the fraction of episodes whose final stage is that one
    # (with the peg-in-hole stages, eval_end_insertion counts pegs left in the hole).
    stage_names: tuple = ()
    # Resets that follow training progress (a curriculum, e.g. of domain randomisation):
    # True calls reset(rng, frames) and auto_reset(state, frames) with the nominal
    # training frames so far (int32 scalar, the same for every env and seed: 0 at init,
    # iteration * num_envs * frames_per_decision after a vector step).
    reset_takes_frames: bool = False
    # Optional rng -> state: how evaluation envs start (e.g. without, or at full, domain
    # randomisation). None: `reset` (at frames 0 if reset_takes_frames).
    eval_reset: Callable | None = None
    # Optional state -> bool: the episode ended in a physics blow-up (the env parks such a
    # state and ends the episode); counted per chunk as `train_blowups`.
    blowup: Callable | None = None
    # Optional state -> uint8 (H, W, 3): a second view of eval env 0 at each decision
    # (e.g. a third-person camera); evaluate's video is then (obs frames, these frames).
    video_frame: Callable | None = None


SEED_UPDATES = ("vmap", "map")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static shape of the compiled loop (changing any field recompiles)."""

    num_envs: int = 64              # per seed
    num_seeds: int = 1
    chunk_iters: int = 10           # vector steps per compiled call
    utd: int = 2                    # updates per collected transition: utd * num_envs per vector step
    warmup_frames: int = 4000       # nominal frames before the first update (DrQ-v2 num_seed_frames)
    capacity_per_env: int = 1000    # replay slots per env (see replay.default_capacity_per_env)
    eval_episodes: int = 10         # eval envs per seed, one episode each
    # The paper "marks the episode successful and then truncates" it: a truncation
    # bootstraps (discount 1). True stores discount 0 at success instead. With the
    # staged reward, no bootstrap makes hovering just short of completion worth
    # more than completing (4.96 per step forever vs 10 once; seen on the toy task).
    terminal_on_success: bool = False
    # How the UTD updates run over the seed axis. "vmap": one batched program;
    # the per-seed conv kernels make every conv a grouped conv
    # (feature_group_count = num_seeds). "map": lax.map, one seed's updates
    # after another, each with the dense convs of a 1-seed run. Same results.
    seed_updates: str = "vmap"

    @property
    def updates_per_iter(self) -> int:
        return self.utd * self.num_envs


@struct.dataclass
class SeedState:
    """Everything one seed owns; every leaf has the seed axis in front when batched."""

    agent: Any
    replay: replay_lib.ReplayState
    env: Any                 # env states, leading num_envs axis
    rng: jax.Array
    frames: jax.Array        # () int32, env steps executed (// frames_per_decision: the agents' `step`)
    ep_return: jax.Array     # (num_envs,) running return of each env's episode


@struct.dataclass
class TrainState:
    seeds: SeedState         # leading seed axis
    iteration: jax.Array     # () int32, vector steps done (same for all seeds)


def warmup_iters(env: EnvFns, spec, config: TrainConfig) -> int:
    """Vector steps before updates start; at least enough decisions for an n-step window."""
    per_iter = config.num_envs * env.frames_per_decision
    return max(math.ceil(config.warmup_frames / per_iter), spec.config.nstep + 2)


def _where(mask, a, b):
    """Per-env select over pytrees whose leaves have a leading env axis."""
    return jax.tree.map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


def over_seeds(f, num_seeds: int):
    """`jax.vmap(f)` over the leading seed axis; for one seed, f on the squeezed arguments
    with the axis put back. The same function, but one seed's program is traced without
    batching its scans: vmap's scan rule re-batches every nested scan body (the eval
    rollout over decisions, streams, physics substeps), which made tracing the eval and
    chunk programs most of a run's start-up (docs/benchmarks.md, "The README's CPU
    command, cold")."""
    if num_seeds != 1:
        return jax.vmap(f)

    def one(*args):
        out = f(*jax.tree.map(lambda x: x[0], args))
        return jax.tree.map(lambda x: x[None], out)
    return one


def make_train(env: EnvFns, agent, spec, config: TrainConfig, shardings=None):
    """Build the pure functions of one training setup.

    agent: a module with init(rng, spec), act(state, obs, stream, rng, step,
    explore) and update_many(state, replay, rng, step, num_updates).
    shardings: optional pytree of `jax.sharding.Sharding` matching TrainState
    (see `state_shardings`); the chunk pins its output to it.
    Returns (init, run_chunk, evaluate).
    """
    n, f = config.num_envs, len(env.action_dims)
    if tuple(spec.action_dims) != tuple(env.action_dims):
        raise ValueError(f"agent action dims {spec.action_dims} != env's {env.action_dims}")
    n_warm = warmup_iters(env, spec, config)
    if config.seed_updates not in SEED_UPDATES:
        raise ValueError(f"seed_updates {config.seed_updates!r}: use one of {', '.join(SEED_UPDATES)}")
    if env.reset_takes_frames:
        v_reset = jax.vmap(env.reset, in_axes=(0, None))
        v_auto_reset = jax.vmap(env.auto_reset, in_axes=(0, None))
    else:
        v_reset = lambda keys, frames: jax.vmap(env.reset)(keys)               # noqa: E731
        v_auto_reset = lambda states, frames: jax.vmap(env.auto_reset)(states)  # noqa: E731
    if env.eval_reset is not None:
        v_eval_reset = jax.vmap(env.eval_reset)
    else:
        v_eval_reset = lambda keys: v_reset(keys, jnp.zeros((), jnp.int32))   # noqa: E731
    v_success = jax.vmap(env.success)
    v_blowup = jax.vmap(env.blowup) if env.blowup is not None else (lambda e: jnp.zeros(e.done.shape, bool))
    a_max = max(env.action_dims)

    def agent_step(frames):
        """DrQ-v2's global_step: decisions summed over envs (frames are env steps)."""
        return frames // env.frames_per_decision

    def _switch_step(state, stream, action):
        branches = [lambda st, a, s=s: env.step_stream(st, s, a[:env.action_dims[s]]) for s in range(f)]
        return jax.lax.switch(stream, branches, state, action)

    v_step_any = jax.vmap(env.step_any or _switch_step, in_axes=(0, None, 0))

    def play_streams(e, act, keys):
        """Every stream in order: its policy acts on e.obs, the env executes it.

        act(stream, obs, key) -> (N, action_dims[stream]). A lax.scan over the
        streams with one env-step call site, so the physics compiles once; each
        scan step evaluates every stream's policy and keeps the current one's
        (a policy forward is cheap next to the physics). Returns the env state,
        the newest frame before each stream (F, N, H, W, 3), the padded actions
        (F, N, A_max) and the newest frame after each stream (F, N, H, W, 3).
        """
        def body(e, xs):
            stream, key = xs
            acts = jnp.stack([jnp.pad(act(s, e.obs, key), ((0, 0), (0, a_max - env.action_dims[s])))
                              for s in range(f)])
            a = acts[0] if f == 1 else acts[stream]
            before = e.obs[:, -1]
            e = v_step_any(e, stream, a)
            return e, (before, a, e.obs[:, -1])

        if f == 1:
            e, out = body(e, (jnp.int32(0), keys[0]))
            return (e, *(x[None] for x in out))
        e, (before, acts, after) = jax.lax.scan(body, e, (jnp.arange(f, dtype=jnp.int32), keys))
        return e, before, acts, after

    # ---------------------------------------------------------------- init

    def init_seed(key) -> SeedState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        agent_state = agent.init(k_agent, spec)
        env_state = v_reset(jax.random.split(k_env, n), jnp.zeros((), jnp.int32))
        rb = replay_lib.init(spec.replay_config(n, config.capacity_per_env))
        return SeedState(agent=agent_state, replay=rb, env=env_state, rng=k_run,
                         frames=jnp.zeros((), jnp.int32), ep_return=jnp.zeros((n,), jnp.float32))

    def init(keys) -> TrainState:
        """keys: (num_seeds, 2) uint32 PRNG keys, one per seed.

        lax.map, not vmap, over seeds: the agents' orthogonal inits are LAPACK QR
        custom calls, and a batched one (vmapped seeds) fans its batch out into the
        XLA:CPU intra-op pool it runs on, then blocks until the parts finish. The
        thunk executor runs the independent layer inits concurrently, so on a 2-core
        host both pool workers block in such a QR and the parts never run: a
        deadlock at 0% CPU (seen as a hang at the first evaluation, which waits for
        init's output; tests/test_train_run.py runs 2 seeds on the MJX env).
        Mapped, each QR has batch 1 and runs inline. Same values either way.
        """
        return TrainState(seeds=jax.lax.map(init_seed, keys), iteration=jnp.zeros((), jnp.int32))

    # ---------------------------------------------------------------- collect

    def collect(s: SeedState):
        """One decision of every env of one seed, written as one replay slot per env."""
        rng, k_act, k_upd = jax.random.split(s.rng, 3)
        start = s.env
        last = start.done                     # already done: store the terminal obs, then reset
        act = lambda stream, obs, key: agent.act(s.agent, obs, stream, key, agent_step(s.frames), True)
        e, newest, acts, _ = play_streams(start, act, jax.random.split(k_act, f))
        action = jnp.concatenate([acts[i, :, :d] for i, d in enumerate(env.action_dims)], -1)
        ended = e.done & ~last
        success = ended & v_success(e)
        frames_new = jnp.moveaxis(newest, 0, 1)                              # (N, F, H, W, 3)
        frames_term = jnp.repeat(start.obs[:, -1:], f, axis=1)
        slot = dict(
            frames=_where(last, frames_term, frames_new),
            action=jnp.where(last[:, None], 0.0, action),
            reward=jnp.where(last, 0.0, e.reward),
            discount=jnp.where(success & config.terminal_on_success, 0.0, 1.0),
            first=start.first & ~last, last=last)
        rb = replay_lib.add(s.replay, **slot)
        new_env = _where(last, start, e)      # `iteration` resets the `last` envs
        ret = s.ep_return + slot["reward"]
        steps = jnp.sum(jnp.where(last, 0, e.frames - start.frames))
        stats = dict(ep_return_sum=jnp.sum(jnp.where(ended, ret, 0.0)),
                     episodes=jnp.sum(ended), successes=jnp.sum(success),
                     blowups=jnp.sum(ended & v_blowup(e)),
                     reward_sum=jnp.sum(slot["reward"]), active=jnp.sum(~last))
        s = s.replace(replay=rb, env=new_env, rng=rng, frames=s.frames + steps,
                      ep_return=jnp.where(ended, 0.0, ret))
        return s, k_upd, stats, last

    def update_seed(agent_state, replay, frames, key):
        return agent.update_many(agent_state, replay, key, agent_step(frames), config.updates_per_iter)

    def update_seeds(seeds, keys):
        """The UTD updates of every seed; the replay goes in only (no copy of it comes out)."""
        xs = (seeds.agent, seeds.replay, seeds.frames, keys)
        if config.seed_updates == "map":
            agents, m = jax.lax.map(lambda x: update_seed(*x), xs)
        else:
            agents, m = over_seeds(update_seed, config.num_seeds)(*xs)
        return seeds.replace(agent=agents), m

    def reset_last(seeds, last, frames):
        return over_seeds(lambda s, l: s.replace(env=_where(l, v_auto_reset(s.env, frames), s.env)),
                          config.num_seeds)(seeds, last)

    def iteration(ts: TrainState, _):
        seeds, k_upd, stats, last = over_seeds(collect, config.num_seeds)(ts.seeds)
        it = ts.iteration + 1
        # Resets (IK + forward + render) only on vector steps where some episode
        # ended; outside the seed vmap so the predicate stays unbatched.
        # (The nominal frames, for curricula; a branch that ignores them does not capture them.)
        frames = it * (n * env.frames_per_decision)
        seeds = jax.lax.cond(jnp.any(last), lambda x, l: reset_last(x, l, frames), lambda x, _: x,
                             seeds, last)
        m_shape = jax.eval_shape(lambda x, k: update_seeds(x, k)[1], seeds, k_upd)
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), m_shape)
        seeds, m = jax.lax.cond(it >= n_warm, lambda x: update_seeds(x, k_upd),
                                lambda x: (x, zeros), seeds)
        stats["updated"] = jnp.broadcast_to(it >= n_warm, stats["episodes"].shape)
        return TrainState(seeds=seeds, iteration=it), (stats, m)

    def summarize(stats, m):
        """Per-seed chunk metrics from per-iteration outputs (iteration axis first)."""
        eps = stats["episodes"].sum(0)
        upd = stats["updated"].sum(0)
        out = {"train_return": stats["ep_return_sum"].sum(0) / jnp.maximum(eps, 1),
               "train_success": stats["successes"].sum(0) / jnp.maximum(eps, 1),
               "train_episodes": eps,
               "train_reward": stats["reward_sum"].sum(0) / jnp.maximum(stats["active"].sum(0), 1),
               "updates": upd * config.updates_per_iter,
               "train_blowups": stats["blowups"].sum(0)}
        # updates of rounds (one vector step's utd * num_envs) whose metrics had a NaN / inf:
        # the chunk's mean of such a metric is non-finite too (written null), this tells it apart
        # from "no update yet" (updates == 0)
        bad = jnp.zeros(stats["updated"].shape, bool)
        for v in m.values():
            bad = bad | ~jnp.all(jnp.isfinite(v).reshape(v.shape[:2] + (-1,)), -1)
        out["nonfinite_updates"] = (bad & stats["updated"]).sum(0) * config.updates_per_iter
        w = stats["updated"].astype(jnp.float32)
        for k, v in m.items():
            out[k] = (v * w).sum(0) / jnp.maximum(w.sum(0), 1.0)
        return out

    def _run_chunk(ts: TrainState):
        ts, (stats, m) = jax.lax.scan(iteration, ts, None, length=config.chunk_iters)
        if shardings is not None:
            ts = jax.lax.with_sharding_constraint(ts, shardings)
        metrics = summarize(stats, m)
        metrics["env_frames"] = ts.seeds.frames
        return ts, metrics

    run_chunk = jax.jit(_run_chunk, donate_argnums=0)

    # ---------------------------------------------------------------- evaluate

    def eval_seed(agent_state, key):
        """Deterministic policy, one full episode per eval env; video of env 0."""
        e = e0 = v_eval_reset(jax.random.split(key, config.eval_episodes))
        z = jnp.zeros((config.eval_episodes,))
        diag = jax.vmap(env.diagnostics) if env.diagnostics is not None else (lambda _: {})
        stage = lambda e: diag(e).get("stage", z)

        def decision(carry, _):
            e, ret, succ, top, act_abs, act_sat, n = carry
            alive = ~e.done
            act = lambda stream, obs, k: agent.act(agent_state, obs, stream, k, jnp.int32(2**30), False)
            e, _, acts, after = play_streams(e, act, jnp.stack([key] * f))
            a = jnp.abs(jnp.concatenate([acts[i, :, :d] for i, d in enumerate(env.action_dims)], -1))
            w = alive[:, None].astype(jnp.float32)
            ret = ret + jnp.where(alive, e.reward, 0.0)
            succ = succ | (alive & e.done & v_success(e))
            shot = after[:, 0] if env.video_frame is None else (after[:, 0], view(e))
            return (e, ret, succ, jnp.maximum(top, stage(e)), act_abs + (w * a).sum(0),
                    act_sat + (w * (a > 0.99)).sum(0), n + w.sum()), shot

        view = lambda e: env.video_frame(jax.tree.map(lambda x: x[0], e))   # noqa: E731  (env 0)
        first = e.obs[0, -1]
        zero_a = jnp.zeros((sum(env.action_dims),))
        carry = (e, z, z.astype(bool), stage(e), zero_a, zero_a, jnp.zeros(()))
        (e, ret, succ, top, act_abs, act_sat, n), shots = jax.lax.scan(
            decision, carry, None, length=env.decisions_per_episode)
        if env.video_frame is None:
            video = jnp.concatenate([first[None], shots.reshape((-1, *first.shape))])
        else:
            obs_shots, views = shots
            video = (jnp.concatenate([first[None], obs_shots.reshape((-1, *first.shape))]),
                     jnp.concatenate([view(e0)[None], views]))
        final = diag(e)
        # The deterministic policy's |action| per component (concatenated streams) and the
        # fraction of decisions where it saturates (|a| > 0.99), over live decisions.
        out = {"eval_success": succ.mean(), "eval_return": ret.mean(),
               **{f"eval_{k}": jnp.mean(v) for k, v in final.items()},
               **{f"eval_action_abs_{i}": act_abs[i] / jnp.maximum(n, 1.0) for i in range(len(zero_a))},
               **{f"eval_action_sat_{i}": act_sat[i] / jnp.maximum(n, 1.0) for i in range(len(zero_a))}}
        if "stage" in final:
            out["eval_max_stage"] = jnp.mean(top)
            for i, name in enumerate(env.stage_names):
                out[f"eval_end_{name}"] = jnp.mean(final["stage"] == i)
        return out, video

    @jax.jit
    def evaluate(agent_state, keys):
        """agent_state and keys with a leading seed axis -> (metrics per seed, videos);
        videos is (wrist, view) when env.video_frame is set."""
        return over_seeds(eval_seed, config.num_seeds)(agent_state, keys)

    return init, run_chunk, evaluate


def state_shardings(abstract: TrainState, mesh, axis: str = "d"):
    """Shard seeds across `mesh` devices if they divide, else envs; replicate the rest.

    Seed-axis sharding needs no communication (seeds are independent); env-axis
    sharding splits the env states and the replay rings (leaves whose axis 1
    is num_envs), the agent stays replicated and XLA adds the collectives.
    """
    from jax.sharding import NamedSharding, PartitionSpec as P
    ndev = mesh.devices.size
    num_seeds = abstract.seeds.frames.shape[0]
    num_envs = abstract.seeds.ep_return.shape[1]
    rep = NamedSharding(mesh, P())

    if num_seeds % ndev == 0:
        seeds = jax.tree.map(lambda x: NamedSharding(mesh, P(axis)), abstract.seeds)
    elif num_envs % ndev == 0:
        def env_axis(x):
            if x.ndim >= 2 and x.shape[1] == num_envs:
                return NamedSharding(mesh, P(None, axis))
            return rep
        seeds = abstract.seeds.replace(
            agent=jax.tree.map(lambda x: rep, abstract.seeds.agent),
            replay=jax.tree.map(env_axis, abstract.seeds.replay),
            env=jax.tree.map(env_axis, abstract.seeds.env),
            rng=rep, frames=rep, ep_return=env_axis(abstract.seeds.ep_return))
    else:
        raise ValueError(f"neither num_seeds={num_seeds} nor num_envs={num_envs} "
                         f"is a multiple of the {ndev} devices")
    return TrainState(seeds=seeds, iteration=rep)


def place(state, shardings=None):
    """Commit the state to its devices: jit caches on committed-ness, and restored
    checkpoints are committed, so fresh and restored states must both be to share a compile."""
    return jax.device_put(state, shardings if shardings is not None else jax.devices()[0])


def seed_keys(seed: int, num_seeds: int) -> jax.Array:
    """(num_seeds, 2) raw uint32 keys for seeds seed, seed+1, ... (raw keys: orbax-friendly)."""
    return jnp.stack([jax.random.PRNGKey(seed + i) for i in range(num_seeds)])


def eval_keys(seed: int, num_seeds: int, index: int) -> jax.Array:
    """Keys of the `index`-th evaluation: a pure function of (seed, index), so resume repeats them."""
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(seed + i), 1_000_003 + index)
                      for i in range(num_seeds)])
