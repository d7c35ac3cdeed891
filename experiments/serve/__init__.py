"""Serve a trained policy over HTTP: frames in, action out (SPEC.md s7; docs/serving.md).

    python -m experiments.serve RUN_DIR [--host 127.0.0.1 --port 8765 --step N]

Loads the run's config.json and the latest (or --step) orbax checkpoint
read-only, keeps only the agent's encoder and actor params (frozen: the
paper's transfer), and serves the deterministic policy (`act(...,
explore=False)`: the actor's mean; tanh(mean) for S2P-SAC, argmax option and
tanh(mean) of its params for MAPLE).

Protocol (stdlib `http.server`, one thread per connection, at most
--max_connections of them; sockets time out after --timeout seconds):

  GET  /info                 JSON: method, task, scheme, streams, obs shape/dtype,
                             checkpoint step, the command mapping
  POST /act?stream=NAME      body: `numpy.save` bytes of uint8 frames (S, H, W, 3),
                             or a batch (N, S, H, W, 3); oldest frame first
                             -> JSON {"action", "command", "target_offset", ...}

Batch sizes are rounded up to a few buckets (1, 2, 4, ..., max_batch; the
frames are padded, the outputs sliced), so at most that many programs per
stream are ever compiled. Every bad request gets a JSON 4xx and one log line.

`command` is what the sim's env would receive, one row (a_x, a_y, a_z, a_r)
per env step of the primitive (SchemeEnv._commands: sub-steps, action
repeat, MAPLE's option); `target_offset` is that row times (pos, pos, pos,
yaw) action scale, in metres / radians. Bad input -> HTTP 400 {"error": one
line}. `PolicyClient(url)` is the robot-side client (urllib only).

Modules: `policy` (the frozen policy and its request checks), `loading` (a policy from
a run directory, or untrained), `server` (HTTP), `client` (robot side, stdlib + numpy;
the latency bench), `cli` (`python -m experiments.serve`). Their public names are
re-exported here (`from experiments import serve; serve.load_policy(...)`).
"""
import mjx_envs  # noqa: F401  (XLA flags before jax)

from experiments.serve.client import PolicyClient, PolicyError, bench
from experiments.serve.loading import load_policy, untrained_policy
from experiments.serve.policy import (COMPONENTS, DEFAULT_MAX_BATCH, UNITS, Policy, RequestError,
                                      batch_buckets, freeze, stream_names)
from experiments.serve.server import (BODY_SECONDS_PER_MB, CONTENT_TYPES, DEFAULT_MAX_CONNECTIONS,
                                      DEFAULT_TIMEOUT, MAX_DRAIN_BYTES, PolicyServer, make_server)
from experiments.serve.cli import (MAX_BATCH_LIMIT, MAX_CONNECTIONS_LIMIT, bind, build_parser,
                                   check_args, main)
from s2p_jax.checkpoint import CheckpointError

__all__ = ["BODY_SECONDS_PER_MB", "COMPONENTS", "CONTENT_TYPES", "CheckpointError", "DEFAULT_MAX_BATCH",
           "DEFAULT_MAX_CONNECTIONS", "DEFAULT_TIMEOUT", "MAX_BATCH_LIMIT", "MAX_CONNECTIONS_LIMIT",
           "MAX_DRAIN_BYTES", "Policy", "PolicyClient", "PolicyError", "PolicyServer", "RequestError", "UNITS",
           "batch_buckets", "bench", "bind", "build_parser", "check_args", "freeze", "load_policy",
           "make_server", "main", "stream_names", "untrained_policy"]
