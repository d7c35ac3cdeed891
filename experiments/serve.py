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
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import dataclasses
import io
import json
import os
import re
import socket
import sys
import threading
import time
import types
import urllib.error
import urllib.parse
import urllib.request
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import jax
import jax.numpy as jnp
import numpy as np

from s2p_jax.checkpoint import CheckpointError

COMPONENTS = ("a_x", "a_y", "a_z", "a_r")
UNITS = ("m", "m", "m", "rad")
DEFAULT_MAX_BATCH = 64
DEFAULT_TIMEOUT = 10.0           # seconds a connection may wait on its client (idle, head or body)
DEFAULT_MAX_CONNECTIONS = 32     # handler threads; a further client waits up to the timeout, then 503
MAX_DRAIN_BYTES = 1 << 30        # a refused body up to this is read (and discarded) before the reply
BODY_SECONDS_PER_MB = 1.0        # plus the timeout: the whole-body deadline, against a trickling client
CONTENT_TYPES = ("application/x-npy", "application/octet-stream")   # and none at all


def batch_buckets(max_batch: int) -> tuple[int, ...]:
    """The batch sizes programs are compiled for: powers of two below max_batch, and max_batch."""
    out, b = [], 1
    while b < max_batch:
        out.append(b)
        b *= 2
    return tuple(out) + (int(max_batch),)


class RequestError(ValueError):
    """A bad request (HTTP 400); one-line message naming the bad value and the allowed ones."""


class PolicyError(RuntimeError):
    """The server answered with an error (client side)."""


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


# ------------------------------------------------------------------ loading

def _read_config(run_dir: str) -> dict:
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        raise CheckpointError(f"{run_dir} is not a run directory (missing config.json)")
    try:
        with open(path) as fh:
            saved = json.load(fh)
        saved["run"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path} is unreadable ({type(e).__name__}: {e})") from None
    return saved


def _run_config(saved: dict, path: str):
    from experiments import training
    try:   # the nested tree, or the flat "run" of older runs (as experiments.training.load_config)
        cfg = training.from_json(saved["run"], saved.get("agent"))
    except (TypeError, AttributeError) as e:
        raise CheckpointError(f"{path} is unreadable ({e})") from None
    if cfg.method not in training.METHODS:
        raise CheckpointError(f"method {cfg.method!r} of {path} cannot be served; supported: "
                              f"{', '.join(training.METHODS)}")
    return cfg


def load_policy(run_dir: str, step: int | None = None, seed_index: int = 0,
                max_batch: int = DEFAULT_MAX_BATCH) -> Policy:
    """The frozen policy of `run_dir`'s checkpoint `step` (latest if None), seed `seed_index`.

    Read-only: nothing in run_dir is created or changed. Raises CheckpointError
    (one line) for a missing run, config or checkpoint, or an unreadable one.
    """
    from experiments import training
    from s2p_jax import checkpoint as ckpt_lib, train
    run_dir = os.path.abspath(run_dir)
    if not os.path.isdir(run_dir):
        raise CheckpointError(f"no run directory {run_dir}")
    saved = _read_config(run_dir)
    cfg = _run_config(saved, os.path.join(run_dir, "config.json"))
    if not 0 <= seed_index < cfg.num_seeds:
        raise ValueError(f"--seed_index={seed_index} not allowed; the run has seeds 0..{cfg.num_seeds - 1} "
                         f"(seed {cfg.seed}..{cfg.seed + cfg.num_seeds - 1})")
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    ckpt = ckpt_lib.Checkpointer(ckpt_dir, create=False)
    try:
        steps = sorted(ckpt.all_steps())
        if not steps:
            raise CheckpointError(f"no checkpoint in {ckpt_dir}")
        if step is not None and step not in steps:
            raise CheckpointError(f"no checkpoint step {step} in {ckpt_dir}; steps: {', '.join(map(str, steps))}")
        step = steps[-1] if step is None else step
        b = training.build(cfg)
        abstract = jax.eval_shape(b.init, train.seed_keys(cfg.seed, cfg.num_seeds))
        try:
            agents, meta = ckpt.restore_part(abstract, lambda s: s.seeds.agent, step)
        except CheckpointError as e:
            others = [s for s in steps if s != step]
            hint = f"; other steps: {', '.join(map(str, others))} (--step)" if others else ""
            raise CheckpointError(f"{e}{hint}") from None
    finally:
        ckpt.close()
    agent_state = jax.tree.map(lambda x: x[seed_index], agents)
    info = {"task": cfg.task, "force_penalty": cfg.force_penalty, "run_dir": run_dir,
            "seed": cfg.seed + seed_index,
            "checkpoint": {"step": int(step), "frames": meta.get("frames"), "steps": steps}}
    module = training.agent_module(cfg)
    return Policy(cfg.method, module, agent_state, b.env, b.env.env.config, info, max_batch=max_batch)


def untrained_policy(method: str = "s2p_drqv2", task: str = "square", preset: str = "default",
                     force_penalty: bool = False, action_repeat: int | None = None, image_size: int | None = None,
                     seed: int = 0, max_batch: int = DEFAULT_MAX_BATCH) -> Policy:
    """A freshly initialised (untrained) policy of `preset`'s network and image size: the
    same program as a trained run of that config, for client plumbing and latency. No
    MJX env is built (the command mapping needs only the scheme and the env config)."""
    from experiments import config, training
    from mjx_envs import env as env_lib, wrappers
    values = dict(method=method, task=task, force_penalty=force_penalty, action_repeat=action_repeat, seed=seed)
    if image_size is not None:
        values["image_size"] = image_size
    if method not in training.METHODS:
        raise ValueError(f"unknown method {method!r}; allowed: {', '.join(training.METHODS)}")
    cfg = config.make(preset, values)
    scheme = training.make_scheme(cfg)
    spec = training.make_spec(cfg, scheme)
    module = training.agent_module(cfg)
    env_config = env_lib.EnvConfig(task=task, observation="pixels", image_size=cfg.image_size,
                                   max_episode_steps=cfg.max_episode_steps)
    scheme_env = wrappers.SchemeEnv(types.SimpleNamespace(config=env_config), scheme)  # commands only
    info = {"task": task, "force_penalty": force_penalty, "run_dir": None, "seed": seed,
            "checkpoint": None, "untrained": True}
    # eager, not jitted: jax.jit(critic init) at the paper's widths hung on a 2-core CPU (jax 0.10.2)
    state = module.init(jax.random.PRNGKey(seed), spec)
    return Policy(method, module, state, scheme_env, env_config, info, max_batch=max_batch)


# ------------------------------------------------------------------ server

def _json(obj) -> bytes:
    return (json.dumps(obj) + "\n").encode()


def _stderr_line(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _one_line(message) -> str:
    return " ".join(str(message).split())


class _Handler(BaseHTTPRequestHandler):
    """One connection. Bounded in time (socket timeout `timeout`, a whole-body deadline)
    and memory (a body is only kept whole when it can be a valid /act request; others
    are drained in chunks); every client error is a JSON 4xx and one `log` line."""

    protocol_version = "HTTP/1.1"
    policy: Policy = None        # set by make_server / PolicyServer.set_policy
    verbose: bool = False
    timeout = DEFAULT_TIMEOUT    # socketserver.StreamRequestHandler: the socket's timeout
    log = staticmethod(_stderr_line)

    def _who(self) -> str:
        return f"{self.client_address[0]}:{self.client_address[1]}"

    def log_message(self, fmt, *args):   # requests: quiet unless --verbose
        if self.verbose:
            self.log(f"serve: {self._who()} {_one_line(fmt % args)}")

    def log_error(self, fmt, *args):     # http.server's own (a timed-out request line)
        self.log(f"serve: {self._who()} {_one_line(fmt % args)}")

    def _send(self, code: int, payload: dict) -> None:
        body = _json(payload)
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(body)

    def _error(self, code: int, message: str, close: bool = False) -> None:
        message = _one_line(message)
        if close:
            self.close_connection = True
        self.log(f"serve: {self._who()} {self.command or '-'} {_one_line(self.path or '-')[:200]} "
                 f"-> {code} {message}")
        self._send(code, {"error": message})

    def send_error(self, code, message=None, explain=None):
        """http.server's protocol errors (bad request line or version, headers too long,
        unsupported method) as JSON 4xx; the connection closes."""
        code = int(code)
        if code == HTTPStatus.NOT_IMPLEMENTED:
            code, message = 405, f"method {self.command!r} not allowed; allowed: GET, POST"
        elif code >= 500:
            code = 400
        if self.request_version == "HTTP/0.9":      # a bad request line: still a real HTTP reply
            self.request_version = "HTTP/1.0"
        if not getattr(self, "path", None):
            self.path = "-"
        try:
            self._error(code, message or HTTPStatus(code).phrase, close=True)
        except OSError:
            self.close_connection = True

    def do_GET(self):
        path = urllib.parse.urlparse(self.path).path
        if self.headers.get("Content-Length") not in (None, "0"):
            return self._error(400, "a GET has no body; allowed: GET /info, POST /act?stream=NAME", close=True)
        if path == "/info":
            self._send(200, self.policy.info())
        else:
            self._error(404, f"unknown path {path!r} for GET; allowed: GET /info, POST /act?stream=NAME")

    def _content_length(self) -> int | None:
        """The declared body size; None after an error reply (the connection then closes)."""
        if self.headers.get("Transfer-Encoding") is not None:
            self._error(411, f"Transfer-Encoding {self.headers['Transfer-Encoding']!r} not allowed; "
                             f"send the body with a Content-Length", close=True)
            return None
        values = self.headers.get_all("Content-Length") or []
        if not values:
            self._error(411, "no Content-Length; send the frames as numpy.save bytes with a Content-Length",
                        close=True)
            return None
        if len(values) > 1 or not re.fullmatch(r"[0-9]{1,18}", values[0].strip(), re.ASCII):
            self._error(400, f"Content-Length {', '.join(map(repr, values))} not allowed; expected one "
                             f"decimal byte count", close=True)
            return None
        return int(values[0].strip())

    def _read_body(self, n: int, keep: bool) -> bytes | None:
        """Read n bytes in 64 KiB pieces (kept only if `keep`) within the socket timeout per
        piece and a whole-body deadline. None (after a 408 and close) if the client stalls."""
        deadline = time.monotonic() + self.timeout + BODY_SECONDS_PER_MB * n / 2**20
        parts, got = [], 0
        try:
            while got < n:
                if time.monotonic() > deadline:
                    raise TimeoutError("body deadline")
                piece = self.rfile.read(min(65536, n - got))
                if not piece:
                    break
                got += len(piece)
                if keep:
                    parts.append(piece)
        except (TimeoutError, socket.timeout):
            pass
        if got < n:
            self.close_connection = True
            try:
                self._error(408, f"body of {got} of the {n} bytes of Content-Length after "
                                 f"{self.timeout:g} s without data or the body deadline; closed", close=True)
            except OSError:
                pass
            return None
        return b"".join(parts) if keep else b""

    def _refuse(self, n: int, code: int, message: str) -> None:
        """An error reply to a request with an n-byte body: drained first, so the client
        (which sends its whole body before it reads) sees the reply, not a broken pipe."""
        if n > MAX_DRAIN_BYTES:
            return self._error(code, message, close=True)
        if self._read_body(n, keep=False) is not None:
            self._error(code, message)

    def do_POST(self):
        url = urllib.parse.urlparse(self.path)
        n = self._content_length()
        if n is None:
            return
        if url.path != "/act":
            return self._refuse(n, 404, f"unknown path {url.path!r} for POST; allowed: POST /act?stream=NAME, "
                                        f"GET /info")
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if ctype and ctype not in CONTENT_TYPES:
            return self._refuse(n, 415, f"Content-Type {ctype!r} not allowed; allowed: "
                                        f"{', '.join(CONTENT_TYPES)} (numpy.save bytes)")
        p = self.policy
        limit = p.max_batch * int(np.prod(p.obs_shape)) + 4096
        if n > limit:
            return self._refuse(n, 413, f"body of {n} bytes not allowed; at most {limit} "
                                        f"({p.max_batch} uint8 frame stacks {p.obs_shape})")
        body = self._read_body(n, keep=True)
        if body is None:
            return
        stream = urllib.parse.parse_qs(url.query).get("stream", [None])[0]
        try:
            p.stream_index(stream)
            try:
                frames = np.load(io.BytesIO(body), allow_pickle=False)
            except Exception as e:
                raise RequestError(f"body is not a .npy array ({type(e).__name__}: {e}); "
                                   f"expected numpy.save bytes of uint8 {p.obs_shape}") from None
            if not isinstance(frames, np.ndarray):
                raise RequestError(f"body is a {type(frames).__name__}, not one .npy array")
            t0 = time.perf_counter()
            out = p.act(frames, stream)
            dt = time.perf_counter() - t0
        except RequestError as e:
            return self._error(400, str(e))
        except Exception as e:   # a bug, not the client's fault
            return self._error(500, f"{type(e).__name__}: {e}")
        self._send(200, {"stream": stream, "batched": out["action"].ndim == 2,
                         "step": (p.meta.get("checkpoint") or {}).get("step"),
                         "action": out["action"].tolist(), "command": out["command"].tolist(),
                         "target_offset": out["target_offset"].tolist(),
                         "compute_ms": round(1e3 * dt, 3)})


class PolicyServer(ThreadingHTTPServer):
    """ThreadingHTTPServer with at most `max_connections` handler threads: a further
    connection waits (in the accept loop) up to the handler timeout for a free slot,
    then gets a JSON 503 and is closed. Connection errors are one log line, no traceback."""

    daemon_threads = True

    def __init__(self, address, handler, max_connections: int = DEFAULT_MAX_CONNECTIONS):
        self.max_connections = int(max_connections)
        self._slots = threading.BoundedSemaphore(self.max_connections)
        super().__init__(address, handler)

    def set_policy(self, policy: Policy) -> None:
        self.RequestHandlerClass.policy = policy

    def process_request(self, request, client_address):
        if not self._slots.acquire(timeout=self.RequestHandlerClass.timeout):
            self._busy(request, client_address)
            return
        try:
            super().process_request(request, client_address)      # starts the thread
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def _busy(self, request, client_address) -> None:
        body = _json({"error": f"server busy: {self.max_connections} connections open (--max_connections); "
                               f"retry"})
        self.RequestHandlerClass.log(f"serve: {client_address[0]}:{client_address[1]} -> 503 busy "
                                     f"({self.max_connections} connections open)")
        try:
            request.settimeout(1.0)
            request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                            b"Connection: close\r\nContent-Length: %d\r\n\r\n" % len(body) + body)
        except OSError:
            pass
        self._close(request, linger=0.05)     # the accept loop: only what has already arrived

    def shutdown_request(self, request):
        self._close(request, linger=0.5)

    def _close(self, request, linger: float, max_bytes: int = 1 << 20) -> None:
        """A lingering close: stop writing, read (and drop) what the client still sends for up
        to `linger` s of silence, then close. Closing with unread input sends a TCP reset, which
        can destroy the reply before the client reads it (a rejected head or body)."""
        try:
            request.shutdown(socket.SHUT_WR)
            request.settimeout(linger)
            deadline, got = time.monotonic() + 2 * linger + 0.5, 0
            while got < max_bytes and time.monotonic() < deadline:
                chunk = request.recv(65536)
                if not chunk:
                    break
                got += len(chunk)
        except OSError:
            pass
        self.close_request(request)

    def handle_error(self, request, client_address):
        e = sys.exc_info()[1]
        self.RequestHandlerClass.log(f"serve: {client_address[0]}:{client_address[1]} connection error: "
                                     f"{type(e).__name__}: {_one_line(e)}")


def make_server(policy: Policy | None, host: str = "127.0.0.1", port: int = 8765, verbose: bool = False,
                timeout: float = DEFAULT_TIMEOUT, max_connections: int = DEFAULT_MAX_CONNECTIONS,
                log=None) -> PolicyServer:
    """A bound PolicyServer for `policy` (port 0 = a free port; see server.server_address).

    `policy` may be None and set later (`set_policy`): the CLI binds first, so a port in
    use is an error before anything loads. `log(line)` receives one line per client
    error (default: stderr).
    """
    attrs = {"policy": policy, "verbose": verbose, "timeout": float(timeout),
             "log": staticmethod(log or _stderr_line)}
    handler = type("PolicyHandler", (_Handler,), attrs)
    return PolicyServer((host, port), handler, max_connections)


# ------------------------------------------------------------------ client

class PolicyClient:
    """Robot-side client (stdlib only): `info()` and `act(frames, stream)`.

    >>> c = PolicyClient("http://127.0.0.1:8765")
    >>> out = c.act(frames, "location")   # frames: uint8 (S, H, W, 3) or (N, S, H, W, 3)
    >>> out["action"], out["command"], out["target_offset"]
    """

    def __init__(self, url: str, timeout: float = 30.0):
        self.url = url.rstrip("/")
        self.timeout = timeout

    def _request(self, req) -> dict:
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as e:
            raw = e.read()
            try:
                msg = json.loads(raw)["error"]
            except Exception:
                msg = raw.decode(errors="replace").strip() or e.reason
            raise PolicyError(f"HTTP {e.code}: {msg}") from None

    def info(self) -> dict:
        return self._request(urllib.request.Request(self.url + "/info"))

    def act(self, frames, stream: str) -> dict:
        """{'action', 'command', 'target_offset'} as float32 numpy arrays, plus the reply's metadata."""
        buf = io.BytesIO()
        np.save(buf, np.asarray(frames), allow_pickle=False)
        req = urllib.request.Request(f"{self.url}/act?{urllib.parse.urlencode({'stream': stream})}",
                                     data=buf.getvalue(), method="POST",
                                     headers={"Content-Type": "application/x-npy"})
        out = self._request(req)
        for k in ("action", "command", "target_offset"):
            out[k] = np.asarray(out[k], np.float32)
        return out


# ------------------------------------------------------------------ bench

def bench(policy: Policy, url: str, n: int = 100, batch: int = 1, seed: int = 0) -> list[dict]:
    """Median / p90 latency per stream: HTTP round trip via PolicyClient (npy encode, POST,
    act, JSON decode) and the in-process policy.act, on random uint8 frames."""
    rng = np.random.default_rng(seed)
    client = PolicyClient(url)
    frames = rng.integers(0, 256, (batch, *policy.obs_shape), dtype=np.uint8)
    if batch == 1:
        frames = frames[0]
    rows = []
    for name in policy.names:
        for _ in range(5):
            client.act(frames, name)
        http, local = [], []
        for _ in range(n):
            t0 = time.perf_counter()
            client.act(frames, name)
            http.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            policy.act(frames, name)
            local.append(time.perf_counter() - t0)
        rows.append({"stream": name, "batch": batch, "n": n,
                     "http_ms_median": 1e3 * float(np.median(http)), "http_ms_p90": 1e3 * float(np.percentile(http, 90)),
                     "act_ms_median": 1e3 * float(np.median(local)), "act_ms_p90": 1e3 * float(np.percentile(local, 90))})
    return rows


# ------------------------------------------------------------------ CLI

def build_parser():
    from experiments import validate
    p = validate.Parser(prog="python -m experiments.serve",
                        description="Serve a run's frozen deterministic policy over HTTP "
                                    "(GET /info, POST /act?stream=NAME); see docs/serving.md.")
    p.add_argument("run_dir", nargs="?", help="a run directory of experiments.run (config.json, checkpoints/)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=int, default=8765, help="0 = a free port (printed)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (chunks done) [default: latest]")
    p.add_argument("--seed_index", type=int, default=0, help="which of the run's seeds")
    p.add_argument("--max_batch", type=int, default=DEFAULT_MAX_BATCH, help="largest N of a batched request")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT,
                   help="seconds a connection may wait on its client")
    p.add_argument("--max_connections", type=int, default=DEFAULT_MAX_CONNECTIONS,
                   help="concurrent connections (handler threads)")
    p.add_argument("--bench", type=int, default=0, metavar="N",
                   help="time N batch-1 requests per stream against the started server, print, exit; 0 = serve")
    p.add_argument("--bench_batch", type=int, default=1, help="frame stacks per --bench request")
    validate.bool_flag(p, "untrained",
                       help="no RUN_DIR: a freshly initialised policy of --preset (client plumbing, latency)")
    p.add_argument("--preset", default="default", help="with --untrained: the config")
    p.add_argument("--method", default="s2p_drqv2", help="with --untrained: the method")
    p.add_argument("--task", default="square", help="with --untrained: the task")
    validate.bool_flag(p, "force_penalty", help="with --untrained: the force scheme")
    validate.bool_flag(p, "verbose", help="log every request")
    return p


MAX_BATCH_LIMIT = 4096
MAX_CONNECTIONS_LIMIT = 1024


def check_args(args) -> None:
    """Every flag checked before anything loads or compiles (validate.UsageError, one line)."""
    from experiments import presets, run, validate
    validate.port(args.port)
    if not args.host:
        raise validate.UsageError("--host is empty; e.g. 127.0.0.1")
    validate.int_range("max_batch", args.max_batch, 1, MAX_BATCH_LIMIT)
    validate.nonnegative_int("bench", args.bench)
    validate.int_range("bench_batch", args.bench_batch, 1, args.max_batch)
    validate.float_range("timeout", args.timeout, 0.01, 3600.0)
    validate.int_range("max_connections", args.max_connections, 1, MAX_CONNECTIONS_LIMIT)
    if args.step is not None:
        validate.nonnegative_int("step", args.step)
    validate.nonnegative_int("seed_index", args.seed_index)
    if args.untrained:
        if args.run_dir:
            raise validate.UsageError("give RUN_DIR or --untrained, not both")
        validate.preset(args.preset, presets.PRESETS)
        validate.method(args.method, run.METHODS)
        validate.task(args.task)
    elif not args.run_dir:
        raise validate.UsageError("RUN_DIR missing (or pass --untrained)")
    elif not os.path.isdir(args.run_dir):                  # as load_policy says it, before the bind
        raise validate.UsageError(f"no run directory {os.path.abspath(args.run_dir)}")


def bind(args) -> PolicyServer:
    """The server socket, bound before the policy loads: a port in use is a one-line error at once."""
    from experiments import validate
    try:
        return make_server(None, args.host, args.port, args.verbose, args.timeout, args.max_connections)
    except socket.gaierror as e:
        raise validate.UsageError(f"--host={args.host}: {e.strerror or e}") from None
    except OSError as e:
        why = e.strerror or str(e)
        raise validate.UsageError(f"--host={args.host} --port={args.port}: cannot listen ({why}); "
                                  f"choose another --port (0 = a free one)") from None


def main(argv=None) -> int:
    from experiments import validate
    try:
        args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
        check_args(args)
        server = bind(args)
    except validate.UsageError as e:
        print(e.code, file=sys.stderr)
        return 2
    from experiments import compile_cache
    compile_cache.enable()
    try:
        try:
            if args.untrained:
                policy = untrained_policy(args.method, args.task, args.preset, args.force_penalty,
                                          max_batch=args.max_batch)
            else:
                policy = load_policy(args.run_dir, args.step, args.seed_index, args.max_batch)
        except (CheckpointError, ValueError, KeyError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        t0 = time.perf_counter()
        policy.warm(1)
        warm_s = time.perf_counter() - t0
        server.set_policy(policy)
        host, port = server.server_address[:2]
        url = f"http://{host}:{port}"
        info = policy.info()
        ck = info["checkpoint"]
        source = f"{info['run_dir']} step {ck['step']}" if ck else f"an untrained {args.preset} config"
        print(f"serving {info['method']} ({info['scheme']}: {', '.join(policy.names)}) of {source} at {url} "
              f"on {jax.devices()[0].platform} (batch-1 programs compiled in {warm_s:.1f} s)", flush=True)
        if args.bench:
            thread = threading.Thread(target=server.serve_forever, daemon=True)
            thread.start()
            try:
                for r in bench(policy, url, args.bench, args.bench_batch):
                    print(f"bench {r['stream']}: batch {r['batch']}, {r['n']} requests: HTTP round trip "
                          f"median {r['http_ms_median']:.2f} ms (p90 {r['http_ms_p90']:.2f}); in-process act "
                          f"median {r['act_ms_median']:.2f} ms (p90 {r['act_ms_p90']:.2f})", flush=True)
            finally:
                server.shutdown()
            return 0
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
    finally:
        server.server_close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
