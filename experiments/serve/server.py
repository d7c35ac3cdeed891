"""The HTTP server: `make_server` binds a `PolicyServer` (bounded handler threads) whose
handler answers GET /info and POST /act, every bad request a JSON 4xx and one log line.
"""
from __future__ import annotations

import io
import json
import re
import socket
import sys
import threading
import time
import urllib.parse
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from experiments.serve.policy import Policy, RequestError

DEFAULT_TIMEOUT = 10.0           # seconds a connection may wait on its client (idle, head or body)
DEFAULT_MAX_CONNECTIONS = 32     # handler threads; a further client waits up to the timeout, then 503
MAX_DRAIN_BYTES = 1 << 30        # a refused body up to this is read (and discarded) before the reply
BODY_SECONDS_PER_MB = 1.0        # plus the timeout: the whole-body deadline, against a trickling client
CONTENT_TYPES = ("application/x-npy", "application/octet-stream")   # and none at all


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
