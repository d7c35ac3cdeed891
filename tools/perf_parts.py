"""Time the parts of one S2P update separately (scratch tool for issue 4).

    python tools/perf_parts.py

Each part runs 50 times in one lax.scan (as in update_many); median of 3.
Parts: replay sample, augmentation, the encoder forward on the target's
1024 images, the encoder forward+backward on the 512 critic images, under
several conv dtypes / precisions / layouts.
"""
from __future__ import annotations

import dataclasses
import statistics
import sys
import time

sys.path.insert(0, ".")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from experiments import bench_learner as B  # noqa: E402
from s2p_jax import replay as R  # noqa: E402
from s2p_jax.agents import common  # noqa: E402
from s2p_jax.networks import Encoder  # noqa: E402

QUICK = '--quick' in sys.argv          # CPU syntax check: 24 px, batch 16, 2 iterations
N = 2 if QUICK else 50
RES, BATCH = (24, 16) if QUICK else (96, 256)


def timed(fn, *args):
    f = jax.jit(fn)
    out = f(*args)
    jax.block_until_ready(out)
    ts = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append((time.perf_counter() - t0) / N * 1e3)
    return statistics.median(ts)


def scan_n(body):
    def run(carry, *args):
        def step(c, k):
            return body(c, k, *args), None
        c, _ = jax.lax.scan(step, carry, jax.random.split(jax.random.key(0), N))
        return c
    return run


def main():
    dev = jax.devices()[0]
    print(f"# jax {jax.__version__} {dev.platform}:{getattr(dev, 'device_kind', '?')}; ms per update-equivalent")
    cfg = common.DrQV2Config()
    spec = B._spec("s2p", RES, cfg)
    rb = B._replay(spec)
    rows = []

    smp = scan_n(lambda c, k, rb: c + R.sample(rb, k, BATCH, 3, 0.99).obs[0, 0, 0, 0, 0, 0].astype(jnp.float32))
    rows.append((f"replay.sample (B={BATCH}, 2 streams)", timed(smp, jnp.float32(0), rb)))
    batch = R.sample(rb, jax.random.key(1), BATCH, 3, 0.99)
    aug = scan_n(lambda c, k, o: c + common.augment_obs(k, o, 4)[0, 0, 0, 0, 0, 0].astype(jnp.float32))
    rows.append(("augment obs+next_obs", 2 * timed(aug, jnp.float32(0), batch.obs)))

    obs = batch.obs.reshape((2 * BATCH, 3, RES, RES, 3))
    obs2 = jnp.concatenate([obs, obs[::-1]])  # 1024 target images
    for dtype, prec in [("float32", None), ("float32", "float32"), ("float32", "tensorfloat32"),
                        ("bfloat16", None)]:
        enc = Encoder((32, 64, 128, 256), dtype, "xla")
        p = enc.init(jax.random.key(0), obs[:1])["params"]

        def fwd(c, k, p, o):
            return c + enc.apply({"params": p}, o).sum()

        def fwdbwd(c, k, p, o):
            g = jax.grad(lambda pp: enc.apply({"params": pp}, o).sum())(p)
            return c + g["conv_0"]["kernel"].sum()

        def run_both():
            a = timed(scan_n(fwd), jnp.float32(0), p, obs2)
            b = timed(scan_n(fwdbwd), jnp.float32(0), p, obs)
            return a, b
        if prec:
            with jax.default_matmul_precision(prec):
                a, b = run_both()
        else:
            a, b = run_both()
        tag = f"{dtype}/{prec or 'default'}"
        rows.append((f"encoder fwd {4 * BATCH} imgs [{tag}]", a))
        rows.append((f"encoder fwd+bwd {2 * BATCH} imgs [{tag}]", b))

    for name, ms in rows:
        print(f"{ms:9.3f} ms  {name}", flush=True)


if __name__ == "__main__":
    main()
