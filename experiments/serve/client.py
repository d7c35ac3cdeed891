"""The robot-side client, stdlib and numpy only (copy this file to a robot): `PolicyClient`,
`PolicyError`; and `bench`, the latency of a served policy through it.
"""
from __future__ import annotations

import io
import json
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from experiments.serve.policy import Policy


class PolicyError(RuntimeError):
    """The server answered with an error (client side)."""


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
