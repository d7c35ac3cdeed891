"""experiments.serve: a real run's checkpoint served over HTTP (CPU, tiny), the client, errors.

The run is test_train_run's TINY config (same static config, so the
persistent compilation cache shares its programs): 4 chunks, checkpoints 2
and 4 kept. Other methods are served from freshly initialised agents of the
smoke network (no MJX env needed for their command mapping).
"""
from __future__ import annotations

import http.client
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np
import pytest

from experiments import run, serve
from s2p_jax import checkpoint as ckpt_lib, train
from s2p_jax.agents import s2p_drqv2
from dir_snapshot import snapshot

TINY = ["--preset=smoke", "--task=square", "--frames=160", "--log_every=40", "--warmup_frames=40",
        "--num_expl_steps=20", "--eval_every=80", "--checkpoint_every=80", "--max_episode_steps=20",
        "--image_size=16", "--eval_episodes=2", "--num_envs=2", "--utd=2", "--batch_size=16",
        "--no_progress"]
OBS = (3, 16, 16, 3)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def frames(n=None, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, OBS if n is None else (n, *OBS), dtype=np.uint8)


def restored_agent(run_dir, step):
    """The agent state of seed 0 at `step`, restored independently of the server."""
    cfg, _ = run.resolve(["--resume", f"--logdir={run_dir}", "--no_progress"])
    b = run.build(cfg)
    ck = ckpt_lib.Checkpointer(os.path.join(run_dir, "checkpoints"), create=False)
    try:
        state, _ = ck.restore(jax.eval_shape(b.init, train.seed_keys(cfg.seed, cfg.num_seeds)), step)
    finally:
        ck.close()
    return jax.tree.map(lambda x: x[0], state.seeds.agent), b


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    run_dir = run.main(TINY + [f"--logdir={root}/run"])
    before = snapshot(run_dir)
    policy = serve.load_policy(run_dir)
    policy.warm(1)
    server = serve.make_server(policy, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    url = "http://127.0.0.1:%d" % server.server_address[1]
    yield {"root": root, "run_dir": run_dir, "before": before, "policy": policy, "url": url,
           "client": serve.PolicyClient(url)}
    server.shutdown()
    server.server_close()


def post(url, body: bytes, query="stream=location", path="/act"):
    """(status, parsed JSON) of a raw POST."""
    req = urllib.request.Request(f"{url}{path}?{query}", data=body, method="POST",
                                 headers={"Content-Type": "application/x-npy"})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def npy(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def test_info(served):
    info = served["client"].info()
    assert (info["method"], info["task"], info["scheme"]) == ("s2p_drqv2", "square", "s2p")
    assert [(s["name"], s["action_dim"]) for s in info["streams"]] == [("location", 4), ("insertion", 1)]
    assert info["streams"][0]["dims"] == ["a_x", "a_y", "a_z", "a_r"]
    assert info["streams"][1]["dims"] == ["a_z"] and info["streams"][1]["env_steps"] == 1
    assert info["obs"]["shape"] == list(OBS) and info["obs"]["dtype"] == "uint8"
    assert info["checkpoint"]["step"] == 4 and info["checkpoint"]["steps"] == [2, 4]
    assert info["checkpoint"]["frames"] == 160
    assert info["frozen"] == ["encoder", "actor"] and info["deterministic"] is True
    env_cfg = run.build(run.resolve(["--resume", f"--logdir={served['run_dir']}"])[0]).env.env.config
    cmd = info["command"]
    assert cmd["components"] == ["a_x", "a_y", "a_z", "a_r"] and cmd["units"] == ["m", "m", "m", "rad"]
    assert cmd["pos_action_scale"] == env_cfg.pos_action_scale == 0.005
    assert cmd["yaw_action_scale"] == env_cfg.yaw_action_scale == 0.05


def test_act_equals_the_agents_deterministic_act(served):
    agent, b = restored_agent(served["run_dir"], 4)
    x = frames(3)
    for s, name in enumerate(("location", "insertion")):
        want = np.asarray(s2p_drqv2.act(agent, x, s, jax.random.PRNGKey(7), 10_000, False))
        got = served["client"].act(x, name)
        assert got["action"].shape == want.shape == (3, b.spec.action_dims[s])
        np.testing.assert_allclose(got["action"], want, rtol=1e-6, atol=1e-6)
        assert not np.allclose(got["action"][0], got["action"][1])    # depends on the frames
        one = served["client"].act(x[1], name)                         # unbatched: no leading N
        assert one["action"].shape == (b.spec.action_dims[s],) and one["batched"] is False
        np.testing.assert_allclose(one["action"], want[1], rtol=1e-6, atol=1e-6)
        # the noisy training action is not what is served
        noisy = np.asarray(s2p_drqv2.act(agent, x, s, jax.random.PRNGKey(7), 10_000, True))
        assert not np.allclose(noisy, want)


def test_step_selects_the_checkpoint(served):
    agent2, _ = restored_agent(served["run_dir"], 2)
    p2 = serve.load_policy(served["run_dir"], step=2)
    assert p2.info()["checkpoint"]["step"] == 2
    x = frames(2, seed=1)
    a2 = p2.act(x, "location")["action"]
    np.testing.assert_allclose(a2, s2p_drqv2.act(agent2, x, 0, jax.random.PRNGKey(0), 0, False), rtol=1e-6, atol=1e-6)
    a4 = served["policy"].act(x, "location")["action"]
    assert np.abs(a2 - a4).max() > 1e-6                # 80 updates apart: a different policy


def test_command_mapping_matches_the_scheme(served):
    client, policy = served["client"], served["policy"]
    x = frames(4, seed=2)
    scale = np.array([0.005, 0.005, 0.005, 0.05], np.float32)
    loc = client.act(x, "location")
    a = loc["action"]
    assert loc["command"].shape == (4, 1, 4)                      # one env step, 4 components
    np.testing.assert_allclose(loc["command"][:, 0], a, atol=1e-7)   # s2p location: (a_x, a_y, a_z, a_r)
    np.testing.assert_allclose(loc["target_offset"][:, 0], np.clip(a, -1, 1) * scale, atol=1e-7)
    ins = client.act(x, "insertion")
    z = ins["action"][:, 0]
    want = np.zeros((4, 1, 4), np.float32)
    want[:, 0, 2] = z                                              # (0, 0, a_z, 0)
    np.testing.assert_allclose(ins["command"], want, atol=1e-7)
    np.testing.assert_allclose(ins["target_offset"][:, 0, 2], z * 0.005, atol=1e-7)
    # the same rows as the sim's SchemeEnv builds for the env step
    for s, out in enumerate((loc, ins)):
        sim = jax.vmap(lambda act: policy.scheme_env._commands(s, act))(out["action"])
        np.testing.assert_allclose(out["command"], np.asarray(sim), atol=1e-7)


@pytest.mark.parametrize("body, query, code, message", [
    (npy(np.zeros(OBS, np.float32)), "stream=location", 400,
     "frames dtype float32 not allowed; expected uint8"),
    (npy(np.zeros((3, 8, 8, 3), np.uint8)), "stream=location", 400,
     "frames shape (3, 8, 8, 3) not allowed; expected (3, 16, 16, 3)"),
    (npy(np.zeros((2, 16, 16, 3), np.uint8)), "stream=insertion", 400,
     "frames shape (2, 16, 16, 3) not allowed"),
    (npy(np.zeros((65, *OBS), np.uint8)), "stream=location", 400,
     "batch size 65 not allowed; expected 1..64"),
    (npy(np.zeros(OBS, np.uint8)), "stream=policy", 400,
     "unknown stream 'policy'; allowed: location, insertion"),
    (npy(np.zeros(OBS, np.uint8)), "", 400, "no stream given (?stream=NAME); allowed: location, insertion"),
    (b"not an array", "stream=location", 400, "body is not a .npy array"),
], ids=["dtype", "shape", "stack", "batch", "stream", "no_stream", "not_npy"])
def test_bad_requests_are_400_with_one_line(served, body, query, code, message):
    status, out = post(served["url"], body, query)
    assert status == code and message in out["error"] and "\n" not in out["error"], out


def test_bad_requests_other(served):
    url = served["url"]
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)   # a pickle in the body
    status, out = post(url, buf.getvalue())
    assert status == 400 and "body is not a .npy array" in out["error"] and "pickle" in out["error"]
    status, out = post(url, npy(np.zeros(OBS, np.uint8)), path="/predict")
    assert status == 404 and "allowed: POST /act?stream=NAME" in out["error"]
    with pytest.raises(serve.PolicyError, match=r"HTTP 400: unknown stream 'loc'; allowed: location, insertion"):
        served["client"].act(frames(), "loc")
    with pytest.raises(serve.PolicyError, match=r"HTTP 400: frames dtype int64"):
        served["client"].act(frames().astype(np.int64), "location")
    # the server still answers after the errors
    assert served["client"].act(frames(), "location")["action"].shape == (4,)


def test_batch_sizes_share_a_few_bucketed_programs(served):
    policy, client = served["policy"], served["client"]
    assert policy.buckets == (1, 2, 4, 8, 16, 32, 64) == serve.batch_buckets(64)
    assert serve.batch_buckets(1) == (1,) and serve.batch_buckets(48) == (1, 2, 4, 8, 16, 32, 48)
    before = policy.compiled_programs()
    for _ in range(3):
        for name in policy.names:
            client.act(frames(5), name)
            client.act(frames(), name)                               # batch 1: warmed at start
    assert policy.compiled_programs() - before <= 2                  # bucket 8, once per stream
    assert {(n, 1) for n in policy.names} | {(n, 8) for n in policy.names} <= policy.batch_sizes
    x = frames(64, seed=4)
    for n in list(range(1, 21)) + [33, 64]:                          # 22 sizes -> buckets 1..64
        out = client.act(x[:n], "location")
        assert out["action"].shape == (n, 4) and out["command"].shape == (n, 1, 4)
    assert {b for name, b in policy.batch_sizes if name == "location"} == set(policy.buckets)
    assert policy.compiled_programs() == len(policy.batch_sizes) <= 2 * len(policy.buckets)
    # a padded batch gives each row what it gives alone
    np.testing.assert_allclose(client.act(x[:5], "location")["action"][3],
                               client.act(x[3], "location")["action"], rtol=1e-5, atol=1e-6)


def test_serving_left_the_run_dir_untouched(served):
    served["client"].act(frames(), "location")
    assert snapshot(served["run_dir"]) == served["before"]


def test_bad_run_dirs_raise_checkpoint_error_and_change_nothing(served, tmp_path):
    bad = tmp_path / "corrupt"
    shutil.copytree(served["run_dir"], bad)
    state_dir = bad / "checkpoints" / "4" / "state"
    for dirpath, _, files in os.walk(state_dir):
        for f in files:
            with open(os.path.join(dirpath, f), "wb") as fh:
                fh.write(b"garbage")
    before = snapshot(bad)
    with pytest.raises(ckpt_lib.CheckpointError, match=r"checkpoint 4 .* unreadable.*other steps: 2 \(--step\)"):
        serve.load_policy(str(bad))
    assert snapshot(bad) == before
    assert serve.load_policy(str(bad), step=2).info()["checkpoint"]["step"] == 2   # the intact one still loads
    assert snapshot(bad) == before
    with pytest.raises(ckpt_lib.CheckpointError, match=r"no checkpoint step 3 .*; steps: 2, 4"):
        serve.load_policy(str(bad), step=3)
    with pytest.raises(ckpt_lib.CheckpointError, match="no run directory"):
        serve.load_policy(str(tmp_path / "nothing_here"))
    assert not (tmp_path / "nothing_here").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ckpt_lib.CheckpointError, match="missing config.json"):
        serve.load_policy(str(empty))
    no_ckpt = tmp_path / "no_ckpt"
    no_ckpt.mkdir()
    shutil.copy(bad / "config.json", no_ckpt / "config.json")
    before = snapshot(no_ckpt)
    with pytest.raises(ckpt_lib.CheckpointError, match="no checkpoint directory"):
        serve.load_policy(str(no_ckpt))
    assert snapshot(no_ckpt) == before                              # no checkpoints/ created
    (no_ckpt / "config.json").write_text("{not json")
    with pytest.raises(ckpt_lib.CheckpointError, match="config.json is unreadable"):
        serve.load_policy(str(no_ckpt))


def test_cli_bench_and_errors(served):
    p = subprocess.run([sys.executable, "-m", "experiments.serve", served["run_dir"], "--port=0", "--bench=5"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out = [x for x in p.stdout.splitlines() if "warp" not in x.lower()]
    assert out[0].startswith("serving s2p_drqv2 (s2p: location, insertion) of ") and "step 4 at http://" in out[0]
    assert [x.split(":")[0] for x in out[1:]] == ["bench location", "bench insertion"]
    assert all("HTTP round trip median" in x for x in out[1:])
    p = subprocess.run([sys.executable, "-m", "experiments.serve", "/no/such/run"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    err = [x for x in p.stderr.splitlines() if "warp" not in x.lower()]
    assert p.returncode == 2 and err == ["error: no run directory /no/such/run"], p.stderr
    assert snapshot(served["run_dir"]) == served["before"]


# ------------------------------------------------------------------ every method (untrained)

def _rows(scheme, stream, a):
    """The env-step commands the paper's schemes give for action `a` (SPEC.md s3, s6), by hand."""
    x = lambda *v: [float(t) for t in v]   # noqa: E731
    if scheme in ("s2p", "s2p_force", "s2p_sim2real") and stream == 1:
        return [x(0, 0, a[0], 0)]
    if scheme == "s2p":
        return [x(*a)]
    if scheme == "s2p_force":
        return [x(a[0], a[1], 0, a[2])]
    if scheme == "s2p_sim2real":
        return [x(a[0], a[1], a[2], 0)]
    if scheme == "drqv2":                                   # action repeat 2
        return [x(*a)] * 2
    if scheme == "drqv2_planned":                           # (x, y, 0, r) then (0, 0, z, 0)
        return [x(a[0], a[1], 0, a[3]), x(0, 0, a[2], 0)]
    k, p = int(np.argmax(a[:2])), a[2:]
    if scheme == "maple":                                   # AR 2
        return [x(*p) if k == 0 else x(0, 0, p[0], 0)] * 2
    if scheme == "maple_force":
        return [x(p[0], p[1], 0, p[2]) if k == 0 else x(0, 0, p[0], 0)]
    raise AssertionError(scheme)


@pytest.mark.parametrize("method, force, scheme, dims", [
    ("drqv2", False, "drqv2", [4]),
    ("drqv2", True, "drqv2_planned", [4]),
    ("svea", False, "s2p_sim2real", [3, 1]),
    ("s2p_drqv2", True, "s2p_force", [3, 1]),
    ("s2p_sac", False, "s2p", [4, 1]),
    ("maple", False, "maple", [6]),
    ("maple", True, "maple_force", [5]),          # K = 2 options + P = 3 params (x, y, r)
])
def test_every_method_serves_its_deterministic_action(method, force, scheme, dims):
    policy = serve.untrained_policy(method, "square", "smoke", force_penalty=force, image_size=16)
    info = policy.info()
    assert info["scheme"] == scheme and [s["action_dim"] for s in info["streams"]] == dims
    assert info["checkpoint"] is None and info["obs"]["shape"] == list(OBS)
    names = ["location", "insertion"] if len(dims) == 2 else ["policy"]
    assert [s["name"] for s in info["streams"]] == names
    state = policy.frozen                                               # encoder + actor params only
    assert state.params.keys() == {"encoder", "actor"} and state.critic_opt is None
    agent_act = jax.jit(policy.agent.act, static_argnums=(2, 5))        # the agent's own act
    x = frames(3, seed=3)
    for s, name in enumerate(names):
        out = policy.act(x, name)
        want = np.asarray(agent_act(state, x, s, jax.random.PRNGKey(5), 10**6, False))
        np.testing.assert_allclose(out["action"], want, rtol=1e-6, atol=1e-6)
        for i in range(3):
            np.testing.assert_allclose(out["command"][i], _rows(scheme, s, want[i]), atol=1e-6)
        if method in ("s2p_sac", "maple"):                 # stochastic: the mean / argmax is served
            noisy = np.asarray(agent_act(state, x, s, jax.random.PRNGKey(5), 10**6, True))
            assert not np.allclose(noisy, want)


# ------------------------------------------------------------------ a bounded loopback stress test

def _rss() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


def raw_http(port: int, data: bytes, body: bytes | None = None, timeout: float = 10.0):
    """Send raw bytes (then `body`, if any, in 1 MiB pieces) on a fresh connection; return
    (status, headers, parsed JSON body) of the reply, or (None, {}, None) if it closed without one."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    try:
        sock.sendall(data)
        if body is not None:
            view = memoryview(body)
            for i in range(0, len(view), 1 << 20):
                sock.sendall(view[i:i + (1 << 20)])
        buf = b""
        while True:
            if b"\r\n\r\n" in buf:
                head, rest = buf.split(b"\r\n\r\n", 1)
                headers = dict(line.split(": ", 1) for line in head.decode("latin-1").split("\r\n")[1:])
                n = int(headers.get("Content-Length", -1))
                if 0 <= n <= len(rest):
                    return int(head.split()[1]), headers, json.loads(rest[:n])
            chunk = sock.recv(65536)
            if not chunk:
                return None, {}, None
            buf += chunk
    finally:
        sock.close()


MALFORMED = [
    (b"GARBAGE\r\n\r\n", 400),
    (b"\x00\xff\xfe binary \x01\r\n\r\n", 400),
    (b"GET /info HTTP/2.0\r\n\r\n", 400),
    (b"GET /info HTTP/x.y\r\n\r\n", 400),
    (b"PUT /act HTTP/1.1\r\nHost: a\r\n\r\n", 405),
    (b"DELETE /info HTTP/1.1\r\nHost: a\r\n\r\n", 405),
    (b"GET /nope HTTP/1.1\r\nHost: a\r\nConnection: close\r\n\r\n", 404),
    (b"GET /info HTTP/1.1\r\nContent-Length: 5\r\n\r\nhello", 400),
    (b"POST /act?stream=location HTTP/1.1\r\nContent-Length: \xc2\xb2\r\n\r\n", 400),
    (b"POST /act?stream=location HTTP/1.1\r\nContent-Length: -1\r\n\r\n", 400),
    (b"POST /act?stream=location HTTP/1.1\r\nContent-Length: 1e3\r\n\r\n", 400),
    (b"POST /act?stream=location HTTP/1.1\r\nContent-Length: 3\r\nContent-Length: 3\r\n\r\nabc", 400),
    (b"POST /act?stream=location HTTP/1.1\r\nContent-Length: 99999999999999999999\r\n\r\n", 400),
    (b"POST /act?stream=location HTTP/1.1\r\nHost: a\r\n\r\n", 411),
    (b"POST /act?stream=location HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n3\r\nabc\r\n0\r\n\r\n", 411),
    (b"POST /act?stream=location HTTP/1.1\r\nContent-Type: text/plain\r\nContent-Length: 5\r\n"
     b"Connection: close\r\n\r\nhello", 415),
    (b"POST /act?stream=location HTTP/1.1\r\nContent-Length: 5\r\nConnection: close\r\n\r\nhello", 400),
    (b"GET /info HTTP/1.1\r\nX-Long: " + b"a" * 70_000 + b"\r\n\r\n", 431),
    (b"GET /info HTTP/1.1\r\n" + b"".join(b"X-%d: 1\r\n" % i for i in range(150)) + b"\r\n", 431),
    (b"GET /" + b"a" * 70_000 + b" HTTP/1.1\r\n\r\n", 414),
]


@pytest.fixture(scope="module")
def stress_server():
    policy = serve.untrained_policy("s2p_drqv2", "square", "smoke", image_size=16, max_batch=8)
    policy.warm(1)
    lines: list[str] = []
    server = serve.make_server(policy, "127.0.0.1", 0, timeout=1.0, max_connections=8, log=lines.append)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield policy, server, lines
    server.shutdown()
    server.server_close()


def test_stress_malformed_oversized_slow_concurrent(stress_server):
    policy, server, lines = stress_server
    port = server.server_address[1]
    client = serve.PolicyClient(f"http://127.0.0.1:{port}", timeout=30)
    x = frames()

    def valid():
        assert client.act(x, "location")["action"].shape == (4,)

    for b in policy.buckets:             # every program compiled before the baseline
        policy.warm(b)
    valid()
    t_start = time.monotonic()
    threads0, rss0 = threading.active_count(), _rss()

    # malformed: every one a JSON 4xx with a one-line error
    for data, code in MALFORMED:
        status, headers, out = raw_http(port, data)
        assert status == code and headers["Content-Type"] == "application/json", (data[:60], status, out)
        assert "\n" not in out["error"], out
    valid()

    # oversized: a 48 MiB body to an unknown path is drained, not held (peak RSS sampled)
    peak, stop = [rss0], threading.Event()

    def sample():
        while not stop.is_set():
            peak.append(_rss())
            time.sleep(0.005)

    sampler = threading.Thread(target=sample)
    sampler.start()
    big = b"\x01" * (48 << 20)          # real pages: the client's copy counts in the peak
    status, _, out = raw_http(port, b"POST /upload HTTP/1.1\r\nContent-Length: %d\r\n\r\n" % len(big), big)
    assert status == 404 and "unknown path '/upload'" in out["error"]
    # over-limit /act bodies: a 413 after the body is drained, so no client sees a broken pipe
    over = b"\x01" * (4 << 20)

    def oversized(_):
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        conn.request("POST", "/act?stream=location", body=over, headers={"Content-Type": "application/x-npy"})
        r = conn.getresponse()
        body = json.loads(r.read())
        conn.close()
        return r.status, body["error"]

    with ThreadPoolExecutor(12) as pool:
        got = list(pool.map(oversized, range(24)))
    stop.set()
    sampler.join()
    assert all(st == 413 and "not allowed; at most" in e for st, e in got), got[:3]
    assert max(peak) - rss0 < (48 << 20) + (24 << 20), (max(peak) - rss0) / 2**20   # the client's buffers only
    del big, over
    valid()

    # slow: clients that promise a body and stall, and ones that send nothing, beyond max_connections
    slow = []
    for i in range(20):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        if i % 2:
            s.sendall(b"POST /act?stream=location HTTP/1.1\r\nContent-Length: 10000\r\n\r\n0123456789")
        slow.append(s)
    t0 = time.monotonic()
    for s in slow:                       # each is answered (408, 503) or closed by the server
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        assert data == b"" or data.split()[1] in (b"408", b"503"), data[:100]
        s.close()
    assert time.monotonic() - t0 < 15
    valid()

    # concurrent: valid requests from 8 threads interleaved with malformed ones
    def mixed(i):
        if i % 3 == 0:
            status, _, out = raw_http(port, MALFORMED[i % len(MALFORMED)][0])
            return status is not None and 400 <= status < 500
        out = client.act(frames(1 + i % 8, seed=i), "location" if i % 2 else "insertion")
        return out["action"].shape[0] == 1 + i % 8

    with ThreadPoolExecutor(8) as pool:
        assert all(pool.map(mixed, range(96)))

    # back to baseline: handler threads end, memory stays
    deadline = time.monotonic() + 10
    while threading.active_count() > threads0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert threading.active_count() <= threads0, threading.enumerate()
    assert _rss() - rss0 < 64 << 20, (_rss() - rss0) / 2**20
    valid()
    # the log: one line per client error, never a traceback
    assert lines and all("\n" not in x and "Traceback" not in x for x in lines)
    assert sum(" -> 4" in x for x in lines) >= len(MALFORMED) + 25
    assert time.monotonic() - t_start < 60
