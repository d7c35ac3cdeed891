"""The frozen deterministic policy of one seed: `Policy` (the jitted act, the request
checks of frames and stream, /info's metadata) and what it is made of.
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import dataclasses
import threading

import jax
import jax.numpy as jnp
import numpy as np

COMPONENTS = ("a_x", "a_y", "a_z", "a_r")
UNITS = ("m", "m", "m", "rad")
DEFAULT_MAX_BATCH = 64


def batch_buckets(max_batch: int) -> tuple[int, ...]:
    """The batch sizes programs are compiled for: powers of two below max_batch, and max_batch."""
    out, b = [], 1
    while b < max_batch:
        out.append(b)
        b *= 2
    return tuple(out) + (int(max_batch),)


class RequestError(ValueError):
    """A bad request (HTTP 400); one-line message naming the bad value and the allowed ones."""


def stream_names(scheme) -> tuple[str, ...]:
    """The scheme's own stream names if it defines them, else location/insertion (two
    primitives: S2P's schemes) or policy (one: DrQ-v2, MAPLE)."""
    names = getattr(scheme, "stream_names", None)
    if names:
        return tuple(names)
    n = len(scheme.streams)
    if n == 1:
        return ("policy",)
    if n == 2:
        return ("location", "insertion")
    return tuple(f"stream{i}" for i in range(n))


def freeze(agent_state):
    """The agent state with only params['encoder'] and params['actor'] (own copies);
    critic, target critic, temperatures and optimiser states dropped (None)."""
    params = {k: jax.tree.map(lambda x: jnp.array(np.asarray(x)), agent_state.params[k])
              for k in ("encoder", "actor")}
    drop = {f.name: None for f in dataclasses.fields(agent_state) if f.name not in ("params", "spec")}
    return agent_state.replace(params=params, **drop)


class Policy:
    """The frozen deterministic policy of one seed, plus the scheme's command mapping.

    `act(frames, stream)` is one jitted program per (stream, batch bucket): a
    batch of N is padded to the smallest of `batch_buckets(max_batch)` >= N and
    the outputs sliced back (rows are independent), so a client sweeping N
    compiles log2(max_batch) + 1 programs per stream, not max_batch. It runs the
    agent module's own `act(..., explore=False)` and the scheme env's
    `_commands`, so the server and the training loop cannot disagree.
    """

    def __init__(self, method: str, agent_module, agent_state, scheme_env, env_config,
                 meta: dict, max_batch: int = DEFAULT_MAX_BATCH):
        self.method = method
        self.agent = agent_module
        self.frozen = freeze(agent_state)
        self.spec = agent_state.spec
        self.scheme_env = scheme_env
        self.scheme = scheme_env.scheme
        self.env_config = env_config
        self.meta = dict(meta)
        self.max_batch = int(max_batch)
        self.buckets = batch_buckets(self.max_batch)
        self.names = stream_names(self.scheme)
        if len(self.names) != self.spec.num_streams:
            raise ValueError(f"scheme {self.scheme.name!r} has {len(self.names)} streams, "
                             f"the agent {self.spec.num_streams}")
        self.obs_shape = tuple(int(x) for x in self.spec.obs_shape)
        self.scales = np.array([env_config.pos_action_scale] * 3 + [env_config.yaw_action_scale], np.float32)
        self._fn = jax.jit(self._forward, static_argnums=2)
        self._lock = threading.Lock()
        self.batch_sizes: set[tuple[str, int]] = set()

    # ---- the compiled program
    def _forward(self, frozen, obs, stream: int):
        action = self.agent.act(frozen, obs, stream, jax.random.PRNGKey(0), jnp.int32(0), False)
        cmds = jax.vmap(lambda a: self.scheme_env._commands(stream, a))(action)   # (N, env_steps, 4)
        # PegInHole.step clips the command to [-1, 1], then scales it into target offsets
        offsets = jnp.clip(cmds, -1.0, 1.0) * jnp.asarray(self.scales)
        return action, cmds, offsets

    # ---- validation
    def stream_index(self, stream) -> int:
        if stream is None:
            raise RequestError(f"no stream given (?stream=NAME); allowed: {', '.join(self.names)}")
        if stream not in self.names:
            raise RequestError(f"unknown stream {stream!r}; allowed: {', '.join(self.names)}")
        return self.names.index(stream)

    def check_frames(self, frames) -> tuple[np.ndarray, bool]:
        """(N, S, H, W, 3) uint8 frames and whether the request was batched."""
        frames = np.asarray(frames)
        if frames.dtype != np.uint8:
            raise RequestError(f"frames dtype {frames.dtype} not allowed; expected uint8")
        shape, want = tuple(frames.shape), self.obs_shape
        if shape == want:
            return frames[None], False
        if len(shape) == len(want) + 1 and shape[1:] == want:
            if not 1 <= shape[0] <= self.max_batch:
                raise RequestError(f"batch size {shape[0]} not allowed; expected 1..{self.max_batch}")
            return frames, True
        raise RequestError(f"frames shape {shape} not allowed; expected {want} (S, H, W, 3) "
                           f"or (N, {', '.join(map(str, want))}) with N in 1..{self.max_batch}")

    # ---- acting
    def act(self, frames, stream: str) -> dict:
        """{'action' (N, A) or (A,), 'command' (..., env_steps, 4), 'target_offset' (same)} numpy."""
        s = self.stream_index(stream)
        obs, batched = self.check_frames(frames)
        n = obs.shape[0]
        bucket = next(b for b in self.buckets if b >= n)
        if bucket > n:
            obs = np.concatenate([obs, np.zeros((bucket - n, *obs.shape[1:]), obs.dtype)])
        with self._lock:
            self.batch_sizes.add((stream, bucket))
        action, cmds, offsets = jax.device_get(self._fn(self.frozen, jnp.asarray(obs), s))
        out = {"action": action[:n], "command": cmds[:n], "target_offset": offsets[:n]}
        return out if batched else {k: v[0] for k, v in out.items()}

    def warm(self, batch: int = 1) -> None:
        """Compile every stream's program for `batch` frame stacks."""
        for name in self.names:
            self.act(np.zeros((batch, *self.obs_shape), np.uint8), name)

    def compiled_programs(self) -> int:
        return self._fn._cache_size()

    # ---- metadata
    def info(self) -> dict:
        cfg = self.env_config
        streams = []
        for i, (name, prim) in enumerate(zip(self.names, self.scheme.streams)):
            streams.append({
                "name": name, "index": i, "action_dim": int(prim.action_dim),
                "dims": [COMPONENTS[d] for d in prim.dims],
                "sub_steps": [[COMPONENTS[d] for d in sub] for sub in prim.sub_steps],
                "repeat": int(prim.repeat), "env_steps": int(prim.env_steps),
                "options": None if prim.options is None else [[COMPONENTS[d] for d in o] for o in prim.options],
            })
        return {
            "method": self.method, "task": self.meta.get("task"), "scheme": self.scheme.name,
            "force_penalty": self.meta.get("force_penalty"),
            "deterministic": True,
            "frozen": ["encoder", "actor"],
            "streams": streams,
            "decision_order": list(self.names),
            "obs": {"shape": list(self.obs_shape), "dtype": "uint8", "batch_shape": ["N", *self.obs_shape],
                    "max_batch": self.max_batch, "layout": "(S, H, W, RGB) frame stack, oldest frame first",
                    "body": "numpy.save bytes (allow_pickle=False)"},
            "checkpoint": self.meta.get("checkpoint"),
            "run_dir": self.meta.get("run_dir"),
            "seed": self.meta.get("seed"),
            "command": {
                "components": list(COMPONENTS), "units": list(UNITS),
                "pos_action_scale": float(cfg.pos_action_scale), "yaw_action_scale": float(cfg.yaw_action_scale),
                "rows": "one per env step of the primitive: its sub-steps (a plan) x repeat",
                "mapping": "command[dims] = action (with options: the argmax option's dims = the first "
                           "params); other components 0",
                "target_offset": "clip(command, -1, 1) * (pos, pos, pos, yaw) scale: metres along the "
                                 "base-frame x, y, z and radians of yaw, relative to the peg tip's current "
                                 "position and yaw",
                "sim_clamps": {"workspace_low_m": list(cfg.workspace_low), "workspace_high_m": list(cfg.workspace_high),
                               "relative_to": "the hole's surface centre", "yaw_limit_rad": float(cfg.yaw_limit)},
                "env_step_seconds": float(cfg.timestep * cfg.substeps),
            },
        }
