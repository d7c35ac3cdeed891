"""Orbax checkpoints of the whole train state (agent, envs, replay, rngs) plus JSON metadata.

Layout: `<run_dir>/checkpoints/<step>/{state,meta}` (orbax CheckpointManager,
step = chunks done). A save returns once orbax has copied the state to host
memory, and orbax writes it in a background thread while the next chunk runs
(the chunk donates the state's device buffers: the copy comes first). A save, a
read and `close` first wait for the write before them. The replay buffer is in
the state, so a checkpoint is about the replay's size (replay.buffer_bytes), and
the host holds one such copy while it is written.

The state is stored as a flat dict {leaf path: array} of its non-empty
leaves: orbax refuses zero-size arrays (mjx.Data has several) and a flat dict
keeps custom pytree nodes out of the file format. Restore rebuilds the tree
from an abstract state (`jax.eval_shape(init, ...)`), so no init compile;
`restore_part` reads one subtree only (the policy server's agents, without the replay).
"""
from __future__ import annotations

import os
import re

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A missing or unreadable checkpoint (one-line message)."""


class Checkpointer:
    def __init__(self, directory: str, max_to_keep: int = 2, create: bool = True):
        self.directory = os.path.abspath(directory)
        if not create and not os.path.isdir(self.directory):
            raise CheckpointError(f"no checkpoint directory {self.directory}")
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create,
                                               enable_async_checkpointing=True)
        self._mngr = ocp.CheckpointManager(self.directory, options=options,
                                           item_names=("state", "meta"))

    def latest_step(self) -> int | None:
        self.wait_until_finished()             # a step in writing is not on disk yet
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        self.wait_until_finished()
        return list(self._mngr.all_steps())

    def _step(self, step: int | None) -> int:
        """`step` (the latest if None), once any write in progress is on disk."""
        self.wait_until_finished()
        step = self._mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        return step

    def save(self, step: int, state, meta: dict, wait: bool = False) -> None:
        """Write `state` in the background (`wait`: and wait for it).

        orbax copies the arrays to host memory before it returns, so the caller
        may then donate the state's device buffers (the next chunk does). An
        existing step is overwritten only by the same step number.
        """
        self._mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_flat(state)),
                                                       meta=ocp.args.JsonSave(meta)), force=True)
        if wait:
            self.wait_until_finished()

    def wait_until_finished(self) -> None:
        """Block until the background write of the last save is on disk."""
        self._mngr.wait_until_finished()

    def restore(self, abstract_state, step: int | None = None):
        """(state, meta) of `step` (latest if None) onto abstract_state's shapes and shardings."""
        step = self._step(step)
        target = _flat(jax.tree.map(_abstract, abstract_state))
        try:
            out = self._mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()))
            state = _unflat(abstract_state, out["state"])
        except Exception as e:  # orbax raises many types for truncated / mismatched files
            raise self._unreadable(step, e) from None
        return state, dict(out["meta"])

    def read_meta(self, step: int | None = None) -> dict:
        """The JSON metadata of `step` (latest if None) alone: no array is read."""
        step = self._step(step)
        try:
            return dict(self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])
        except Exception as e:
            raise self._unreadable(step, e) from None

    def restore_part(self, abstract_state, part, step: int | None = None):
        """(part(state), meta) of `step` (latest if None), reading only part's leaves.

        `part` picks a subtree of the state, e.g. `lambda s: s.seeds.agent` for a
        policy server: orbax's partial restore reads those arrays and never loads
        the rest (the replay, about all of a checkpoint's bytes, or the envs).
        """
        step = self._step(step)
        abstract_state = jax.tree.map(_abstract, abstract_state)
        key_of = {id(x): _key(path) for path, x in jax.tree_util.tree_flatten_with_path(abstract_state)[0]}
        sub = part(abstract_state)
        leaves, treedef = jax.tree_util.tree_flatten(sub)
        if any(id(x) not in key_of for x in leaves):
            raise ValueError("part(state) must return a subtree of the state (its leaves, not copies)")
        keys = [key_of[id(x)] for x in leaves]
        target = {k: x for k, x in zip(keys, leaves) if int(np.prod(x.shape)) > 0}
        try:
            flat = ocp.PyTreeCheckpointer().restore(
                os.path.join(self.directory, str(step), "state"),
                args=ocp.args.PyTreeRestore(
                    item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target),
                    partial_restore=True))
            meta = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:
            raise self._unreadable(step, e) from None
        vals = [jax.numpy.asarray(flat[k]) if k in target else jax.numpy.zeros(x.shape, x.dtype)
                for k, x in zip(keys, leaves)]
        return jax.tree_util.tree_unflatten(treedef, vals), dict(meta)

    def _unreadable(self, step: int, e: Exception) -> CheckpointError:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        return CheckpointError(f"checkpoint {step} in {self.directory} is unreadable "
                               f"({type(e).__name__}: {msg[:200]})")

    def close(self) -> None:
        """Finish the last save's write, then release the manager."""
        self.wait_until_finished()
        self._mngr.close()


def _key(path) -> str:
    return re.sub(r"[^0-9A-Za-z]+", "_", jax.tree_util.keystr(path)).strip("_")


def _flat(tree) -> dict:
    """{sanitised leaf path: leaf} of the non-empty leaves."""
    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if int(np.prod(x.shape)) > 0:
            k = _key(path)
            if k in out:
                raise ValueError(f"two leaves map to checkpoint key {k!r}")
            out[k] = x
    return out


def _unflat(abstract, flat: dict):
    """The tree of `abstract` with restored leaves; zero-size leaves made fresh."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    vals = []
    for path, a in leaves:
        if int(np.prod(a.shape)) > 0:
            vals.append(flat[_key(path)])
        else:
            z = np.zeros(a.shape, a.dtype)
            sh = getattr(a, "sharding", None)
            vals.append(jax.device_put(z, sh) if sh is not None else jax.numpy.asarray(z))
    return jax.tree_util.tree_unflatten(treedef, vals)


def _abstract(x):
    sharding = getattr(x, "sharding", None)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
