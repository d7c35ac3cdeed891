"""What an agent module provides: the functions the training loop, the policy server and the benches call.

An agent is a module of pure functions, not an object: `s2p_jax.train.make_train`
takes the module and vmaps its state over seeds. `AgentModule` writes that
contract down; a module satisfies it by defining these five functions
(`isinstance(module, AgentModule)` checks they exist).
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax

from s2p_jax import replay as replay_lib
from s2p_jax.agents.drqv2_core import AgentSpec, DrQV2Config


@runtime_checkable
class AgentModule(Protocol):
    """init / act / update / update_many over one agent state (a pytree), and make_spec."""

    def make_spec(self, obs_shape: tuple, *action_dims: int, config: DrQV2Config | None = None) -> AgentSpec:
        """The spec of frame stacks `obs_shape` (S, H, W, 3) and one action width per stream.

        `config` is the CLI's DrQV2Config; an agent with its own config class takes the
        fields it shares (`DrQV2Config.of`).
        """

    def init(self, rng: jax.Array, spec: AgentSpec) -> Any:
        """A fresh agent state for `spec` (its arrays are what checkpoints save)."""

    def act(self, state: Any, obs: jax.Array, stream: int, rng: jax.Array, step, explore) -> jax.Array:
        """Actions in [-1, 1] of policy `stream` for a batch of that stream's frame stacks.

        `step` counts agent steps (exploration schedule); `explore` False is the
        deterministic evaluation action. Both may be traced.
        """

    def update(self, state: Any, batch: replay_lib.Batch, rng: jax.Array, step) -> tuple[Any, dict]:
        """One gradient update on a sampled batch: (new state, scalar metrics)."""

    def update_many(self, state: Any, replay: replay_lib.ReplayState, rng: jax.Array, step,
                    num_updates: int) -> tuple[Any, dict]:
        """`num_updates` updates on batches sampled from `replay`: (new state, mean metrics)."""
