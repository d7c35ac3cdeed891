"""Frames/s of the JAX renderer: vmapped render of N envs at 96x96.

python -m experiments.bench render --num_envs 64 1024 4096 [--task=square]
    [--shadows] [--chunk=512] [--quick]
Times jit(vmap(render)) with block_until_ready; first_call_s = compile + one
run, excluded from ms/batch (median of --reps). --chunk renders envs in
lax.map batches of that size (bounds memory on big N).
"""
from __future__ import annotations

import mjx_envs  # noqa: F401  (XLA flags before jax)

import datetime  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments import validate  # noqa: E402
from experiments.probes import render_check as rc  # noqa: E402
from mjx_envs import render as R  # noqa: E402


def batched_render(tables, chunk: int | None):
    """jit(params, inputs) -> (N, H, W, 3) uint8, optionally env-chunked."""
    one = lambda a: R.render(tables, a[0], a[1])  # noqa: E731

    def fn(params, inputs):
        if chunk is None:
            return jax.vmap(one)((params, inputs))
        return jax.lax.map(one, (params, inputs), batch_size=chunk)
    return jax.jit(fn)


def make_batch(model, tables, n: int, seed: int = 0):
    """n random states (tiled from a few) and per-env randomised params."""
    datas = rc.random_states(model, min(n, 16), seed)
    xs = [R.render_inputs(d) for d in datas]
    xs = jax.tree.map(lambda *a: jnp.stack(a), *xs)
    xs = jax.tree.map(lambda a: jnp.resize(a, (n,) + a.shape[1:]), xs)
    p0 = R.default_render_params(tables)
    key = jax.random.PRNGKey(seed)
    params = jax.vmap(lambda k: R.RenderParams(
        rgb=jnp.clip(p0.rgb + 0.1 * jax.random.normal(k, p0.rgb.shape), 0, 1),
        light_dir=p0.light_dir, light_diffuse=p0.light_diffuse,
        head_diffuse=p0.head_diffuse, ambient=p0.ambient,
        cam_pos=0.002 * jax.random.normal(jax.random.fold_in(k, 1), (3,)),
        cam_rot=0.02 * jax.random.normal(jax.random.fold_in(k, 2), (3,)),
        fovy=p0.fovy))(jax.random.split(key, n))
    return params, xs


GPU_NUM_ENVS, CPU_NUM_ENVS = [64, 1024, 4096], [8, 64]


def build_parser():
    ap = validate.Parser(prog="python -m experiments.bench render", description=__doc__)
    validate.backend_sized(ap, "num_envs", GPU_NUM_ENVS, CPU_NUM_ENVS, "batch sizes timed, space-separated",
                           type=int, nargs="+")
    ap.add_argument("--task", default="test", help="a peg/hole task, or test (a small scene)")
    ap.add_argument("--size", type=int, default=96, help="image side in pixels")
    validate.bool_flag(ap, "shadows", help="cast shadows")
    ap.add_argument("--chunk", type=int, default=None, help="render in lax.map batches of this many envs "
                    "[default: none, one vmap]")
    ap.add_argument("--reps", type=int, default=5, help="timed calls (median)")
    validate.bool_flag(ap, "quick", help="CPU smoke: N=8,64, 2 reps")
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)
    args.num_envs = validate.by_backend(args.num_envs, GPU_NUM_ENVS, CPU_NUM_ENVS, "num_envs")
    if args.quick:
        args.num_envs, args.reps = [8, 64], 2
    model, cam = rc.load_task(args.task)
    tables = R.build_render_tables(model, cam, args.size, args.size, shadows=args.shadows)
    dev = jax.devices()[0]
    print(f"# {datetime.date.today()} {platform.node()} {dev.platform}:{dev.device_kind} "
          f"jax {jax.__version__} task={args.task} size={args.size} shadows={args.shadows} "
          f"chunk={args.chunk} prims={tables.num_prims} planes={tables.num_planes}")
    print(f"{'num_envs':>9} {'first_call_s':>12} {'ms/batch':>10} {'frames/s':>12}")
    rows = []
    for n in args.num_envs:
        params, xs = make_batch(model, tables, n)
        fn = batched_render(tables, args.chunk if args.chunk and args.chunk < n else None)
        t0 = time.perf_counter()
        fn(params, xs).block_until_ready()
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            fn(params, xs).block_until_ready()
            times.append(time.perf_counter() - t0)
        dt = float(np.median(times))
        rows.append((n, compile_s, dt, n / dt))
        print(f"{n:>9} {compile_s:>12.2f} {1e3 * dt:>10.2f} {n / dt:>12.0f}", flush=True)
    return rows


if __name__ == "__main__":
    main()
