"""Primitive schemes, frame stacking and auto-reset around `PegInHole` (one env; vmap it).

A *scheme* is the sequence of primitives one agent decision executes
(SPEC.md sections 3 and 6). Each primitive is one observation *stream*: the
policy of that stream sees the frame stack, outputs an action for some of the
command's components (a_x, a_y, a_z, a_r), and the env executes it for
`repeat` env steps (action repeat), optionally as a planned sequence of
sub-steps with masks (the DrQ-v2 locate-then-insert plan), or as one of
several *options* the policy chooses between (MAPLE: a one-hot choice of
location or insertion plus the parameters of the chosen one). After each
primitive the newest frame is pushed on the stack, so S2P's two streams are
windows of one timeline: o_loc(t) ends at the frame after the last insertion,
o_ins(t) at the frame after the location step.

Reward of a decision: the summed reward of the env steps of its last
primitive (the paper stores the insertion step's reward; DrQ-v2's action
repeat sums). If the episode ends in an earlier primitive, the later ones do
nothing and the decision's reward is that primitive's.

Auto-reset is delayed by one decision: a finished episode keeps its terminal
state (and observation) until `auto_reset`, which the training loop calls at
the next decision, so the replay can store the terminal observation.
"""
from __future__ import annotations

import dataclasses
import types
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
from flax import struct

from mjx_envs.env import PegInHole, State

ALL = (0, 1, 2, 3)      # a_x, a_y, a_z, a_r
XY_R = (0, 1, 3)
XYZ = (0, 1, 2)
Z = (2,)


@dataclasses.dataclass(frozen=True)
class Primitive:
    dims: tuple[int, ...]                       # command components the policy's action fills
    plan: tuple[tuple[int, ...], ...] | None = None  # sub-steps, each the components it executes
    repeat: int = 1
    # MAPLE: the policy picks one of these component sets per decision. Its action is
    # (K one-hot, P params), P = the widest option; an option commands its components
    # from the first params and the env takes the option at argmax of the one-hot.
    options: tuple[tuple[int, ...], ...] | None = None

    def __post_init__(self):
        if self.options is not None:
            if self.plan is not None:
                raise ValueError("a primitive with options has no plan")
            if not all(set(o) <= set(self.dims) for o in self.options):
                raise ValueError(f"options {self.options} command components outside dims {self.dims}")

    @property
    def action_dim(self) -> int:
        """Width of the policy's action: len(dims), or K + P with options."""
        if self.options is None:
            return len(self.dims)
        return len(self.options) + max(len(o) for o in self.options)

    @property
    def sub_steps(self) -> tuple[tuple[int, ...], ...]:
        return self.plan if self.plan is not None else (self.dims,)

    @property
    def env_steps(self) -> int:
        return self.repeat * len(self.sub_steps)


@dataclasses.dataclass(frozen=True)
class Scheme:
    name: str
    streams: tuple[Primitive, ...]
    frame_stack: int = 3

    @property
    def action_dims(self) -> tuple[int, ...]:
        return tuple(p.action_dim for p in self.streams)

    @property
    def env_steps_per_decision(self) -> int:
        return sum(p.env_steps for p in self.streams)


@dataclasses.dataclass(frozen=True)
class SchemeRecipe:
    """A named scheme before its action repeat is chosen: `make_scheme` fills the repeat."""
    default_repeat: int                              # the paper's action repeat of this scheme
    streams: Callable[[int], tuple[Primitive, ...]]  # repeat -> the scheme's primitives


# The paper's primitive schemes (SPEC.md sections 3 and 6), by name.
SCHEMES: Mapping[str, SchemeRecipe] = types.MappingProxyType({
    # unconstrained S2P: a_loc = (x, y, z, r), a_ins = (0, 0, z, 0)
    "s2p": SchemeRecipe(1, lambda r: (Primitive(ALL, repeat=r), Primitive(Z, repeat=r))),
    # force-constrained S2P: a_loc = (x, y, 0, r)
    "s2p_force": SchemeRecipe(1, lambda r: (Primitive(XY_R, repeat=r), Primitive(Z, repeat=r))),
    # sim2real S2P: a_loc = (x, y, z), a_ins = (0, 0, z)
    "s2p_sim2real": SchemeRecipe(1, lambda r: (Primitive(XYZ, repeat=r), Primitive(Z, repeat=r))),
    # one policy, action repeat 2
    "drqv2": SchemeRecipe(2, lambda r: (Primitive(ALL, repeat=r),)),
    # one policy, planned (x, y, 0, r) -> (0, 0, z, 0), AR 1
    "drqv2_planned": SchemeRecipe(1, lambda r: (Primitive(ALL, plan=(XY_R, Z), repeat=r),)),
    # one policy picks location (x, y, z, r) or insertion (0, 0, z, 0); AR 2
    "maple": SchemeRecipe(2, lambda r: (Primitive(ALL, options=(ALL, Z), repeat=r),)),
    # force-penalised MAPLE: location (x, y, 0, r) or insertion; AR 1
    "maple_force": SchemeRecipe(1, lambda r: (Primitive(ALL, options=(XY_R, Z), repeat=r),)),
    # one policy, one env step per decision (scripted policies, debugging)
    "single": SchemeRecipe(1, lambda r: (Primitive(ALL, repeat=r),)),
})
SCHEME_NAMES = tuple(SCHEMES)


def make_scheme(name: str, action_repeat: int | None = None, frame_stack: int = 3) -> Scheme:
    """The paper's primitive schemes by name; `action_repeat` None = the paper's default."""
    if name not in SCHEMES:
        raise ValueError(f"unknown scheme {name!r}; allowed: {', '.join(SCHEME_NAMES)}")
    recipe = SCHEMES[name]
    repeat = recipe.default_repeat if action_repeat is None else int(action_repeat)
    if repeat < 1:
        raise ValueError(f"action_repeat={action_repeat!r} must be >= 1")
    return Scheme(name=name, streams=recipe.streams(repeat), frame_stack=frame_stack)


@struct.dataclass
class SchemeState:
    env: State
    obs: jax.Array          # frame stack (frame_stack, *frame_shape) of the stream to act next
    reward: jax.Array       # reward of the last finished primitive (see module doc)
    done: jax.Array
    first: jax.Array        # this decision starts an episode
    rng: jax.Array
    frames: jax.Array       # env steps executed since reset (for frame counting)


def _push(stack: jax.Array, frame: jax.Array) -> jax.Array:
    return jnp.concatenate([stack[1:], frame[None]], axis=0)


class SchemeEnv:
    """PegInHole driven one primitive at a time; pure functions of one env."""

    def __init__(self, env: PegInHole, scheme: Scheme):
        if env.config.max_episode_steps % scheme.env_steps_per_decision:
            raise ValueError(f"max_episode_steps={env.config.max_episode_steps} is not a multiple of "
                             f"the {scheme.env_steps_per_decision} env steps of a {scheme.name} decision")
        self.env = env
        self.scheme = scheme

    @property
    def decisions_per_episode(self) -> int:
        return self.env.config.max_episode_steps // self.scheme.env_steps_per_decision

    def reset(self, rng: jax.Array, dr_strength=None) -> SchemeState:
        """A fresh episode; `dr_strength` (scalar in [0, 1], may be traced) samples the env's
        domain randomisation at that strength (`PegInHole.reset`), None: none."""
        rng, key = jax.random.split(rng)
        env_state = self.env.reset(key, dr_strength=dr_strength)
        stack = jnp.repeat(env_state.obs[None], self.scheme.frame_stack, axis=0)
        return SchemeState(env=env_state, obs=stack, reward=jnp.zeros(()), done=jnp.zeros((), bool),
                           first=jnp.ones((), bool), rng=rng, frames=jnp.zeros((), jnp.int32))

    def command(self, stream: int, action: jax.Array, sub_step: tuple[int, ...]) -> jax.Array:
        """The 4-vector command of one sub-step of a primitive from the policy's action.

        With options (MAPLE) the action is (one-hot, params): every option's
        command is built from the first params and the argmax one is taken.
        """
        prim = self.scheme.streams[stream]
        if prim.options is None:
            cmd = jnp.zeros(4).at[jnp.asarray(prim.dims)].set(action)
        else:
            k = len(prim.options)
            cmd = jnp.stack([jnp.zeros(4).at[jnp.asarray(o)].set(action[k:k + len(o)])
                             for o in prim.options])[jnp.argmax(action[:k])]
        mask = jnp.zeros(4).at[jnp.asarray(sub_step)].set(1.0)
        return cmd * mask

    def step_stream(self, state: SchemeState, stream: int, action: jax.Array) -> SchemeState:
        """Execute primitive `stream` (static) with the policy's action; push the new frame."""
        return self._execute(state, self._commands(stream, action))

    @property
    def uniform(self) -> bool:
        """Every primitive runs the same number of env steps (step_any works)."""
        return len({p.env_steps for p in self.scheme.streams}) == 1

    def step_any(self, state: SchemeState, stream: jax.Array, action: jax.Array) -> SchemeState:
        """step_stream with a traced stream index; `action` is padded to the widest stream.

        The commands of every stream are built and the one of `stream` is
        picked, so the physics is compiled once for all primitives (the
        training loop scans over streams). Needs a uniform scheme.
        """
        if not self.uniform:
            raise ValueError(f"scheme {self.scheme.name!r}: primitives run different numbers of env "
                             f"steps ({[p.env_steps for p in self.scheme.streams]}); use step_stream")
        cmds = jnp.stack([self._commands(s, action[:p.action_dim])
                          for s, p in enumerate(self.scheme.streams)])
        return self._execute(state, cmds[stream])

    def _commands(self, stream: int, action: jax.Array) -> jax.Array:
        """(env_steps, 4) commands of one primitive: its sub-steps, `repeat` times over."""
        prim = self.scheme.streams[stream]
        subs = jnp.stack([self.command(stream, action, sub) for sub in prim.sub_steps])
        return jnp.tile(subs, (prim.repeat, 1))

    def _execute(self, state: SchemeState, cmds: jax.Array) -> SchemeState:
        """Run the env steps `cmds` (n, 4) in order, stopping at the episode's end.

        One lax.scan over all sub-steps and repeats: one compiled copy of the
        physics whatever the primitive.
        """
        def one(carry, cmd):
            env_state, done, reward, executed, frames = carry
            nxt = self.env.step(env_state, cmd)
            env_state = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), env_state, nxt)
            reward = reward + jnp.where(done, 0.0, nxt.reward)
            executed = executed | ~done
            frames = frames + (~done).astype(jnp.int32)
            done = done | nxt.done
            return (env_state, done, reward, executed, frames), None

        carry = (state.env, state.done, jnp.zeros(()), jnp.zeros((), bool), state.frames)
        if cmds.shape[0] == 1:
            carry, _ = one(carry, cmds[0])
        else:
            carry, _ = jax.lax.scan(one, carry, cmds)
        env_state, done, reward, executed, frames = carry
        reward = jnp.where(executed, reward, state.reward)
        return state.replace(env=env_state, obs=_push(state.obs, env_state.obs), reward=reward,
                             done=done, first=jnp.zeros((), bool), frames=frames)

    def step(self, state: SchemeState, policy_fn) -> SchemeState:
        """One decision: each stream acts on its own observation via policy_fn(stream, obs, state)."""
        for s in range(len(self.scheme.streams)):
            state = self.step_stream(state, s, policy_fn(s, state.obs, state))
        return state

    def auto_reset(self, state: SchemeState, dr_strength=None) -> SchemeState:
        """Reset the env if its episode ended (delayed by one decision; see module doc).

        The new episode draws its own domain randomisation at `dr_strength`; give
        the strength iff the state's episode had one (the state keeps its structure).
        """
        fresh = self.reset(state.rng, dr_strength)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(state.done, a, b), fresh, state)
