"""`python -m experiments.serve`: flags, their checks before anything loads, bind, load,
warm, then serve (or `--bench`).
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import os
import socket
import sys
import threading
import time

import jax

from experiments.serve.client import bench
from experiments.serve.loading import load_policy, untrained_policy
from experiments.serve.policy import DEFAULT_MAX_BATCH
from experiments.serve.server import DEFAULT_MAX_CONNECTIONS, DEFAULT_TIMEOUT, PolicyServer, make_server
from s2p_jax.checkpoint import CheckpointError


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
