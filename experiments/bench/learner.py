"""Learner throughput: ms per update, FLOPs per update, achieved TFLOP/s.

    python -m experiments.bench learner                # GPU: batch 256, 96x96, 50 updates
    python -m experiments.bench learner --quick        # CPU smoke run
    python -m experiments.bench learner --conv_dtype float32,bfloat16 --augment_at_gather=false,true
    python -m experiments.bench learner --precision default,float32 --profile /tmp/prof
    python -m experiments.bench learner --agents s2p --flat_optimizer=false,true

Times `update_many` (sample -> augment -> critic -> actor -> Polyak, in one
lax.scan of --updates updates, state donated), block_until_ready, compile
excluded. FLOPs come from XLA:CPU's cost analysis of ONE `update` plus one
`sample` (cost analysis counts a while-loop body once, so the scan's own
number is not per update; XLA:GPU's does not count cuDNN convolutions). S2P = two streams, four Q heads; DrQ-v2 = one
stream, two Q heads; MAPLE = one stream, two Q heads, a categorical and two
parameter policies; paper-default widths.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import validate
from experiments.bench import profile_trace
from s2p_jax import replay as R, train
from s2p_jax.agents import drqv2, drqv2_core, maple, s2p_drqv2, s2p_sac, svea

# --agents names -> agent modules (each with make_spec / init / update / update_many)
AGENTS = {"s2p": s2p_drqv2, "drqv2": drqv2, "s2p_sac": s2p_sac, "maple": maple, "svea": svea}
# per-stream action dims of each agent's unconstrained scheme (default: S2P's (4, 1))
ACTION_DIMS = {"drqv2": (4,), "maple": (2 + 4,), "svea": (3, 1)}


def _flops(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float((ca or {}).get("flops", float("nan")))


def count_flops(spec, state, rb, agent_mod=drqv2_core) -> float:
    """FLOPs of one `update` plus one `sample`, from XLA:CPU's cost analysis.

    Counted on CPU (abstract inputs, nothing runs) because XLA:GPU's cost
    analysis does not see inside cuDNN convolution calls; the conv impl is
    'xla' so the count is of the convolutions themselves.
    """
    cpu = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])
    spec = dataclasses.replace(spec, config=dataclasses.replace(spec.config, conv_impl="xla"))
    abstract = lambda tree: jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=cpu), tree)
    st = abstract(state).replace(spec=spec)
    rb_a = abstract(rb)
    c = spec.config
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype, sharding=cpu)
    step = jax.ShapeDtypeStruct((), jnp.int32, sharding=cpu)
    batch_a = jax.eval_shape(lambda r, k: R.sample(r, k, c.batch_size, c.nstep, c.gamma),
                             rb_a, key)
    batch_a = abstract(batch_a)
    f_upd = _flops(jax.jit(agent_mod.update).lower(st, batch_a, key, step).compile())
    f_smp = _flops(jax.jit(R.sample, static_argnums=(2, 3, 4)).lower(
        rb_a, key, c.batch_size, c.nstep, c.gamma).compile())
    return f_upd + f_smp


def agent_spec(agent: str, res: int, cfg: drqv2_core.DrQV2Config):
    """The spec of an --agents name on res x res frames, its unconstrained scheme's dims."""
    obs = (3, res, res, 3)
    if agent not in AGENTS:
        raise ValueError(f"--agents {agent!r}: use one of {', '.join(AGENTS)}")
    return AGENTS[agent].make_spec(obs, *ACTION_DIMS.get(agent, (4, 1)), config=cfg)


def _replay(spec, num_envs=2, slots=64, seed=0):
    """A small buffer of random frames with episodes of 20 decisions."""
    rng = np.random.default_rng(seed)
    rb = R.init(spec.replay_config(num_envs, slots))
    add = jax.jit(R.add)
    shape = (num_envs, spec.num_streams, *spec.obs_shape[1:])
    for t in range(slots):
        rb = add(rb, rng.integers(0, 256, shape, dtype=np.uint8),
                 rng.uniform(-1, 1, (num_envs, spec.action_dim)).astype(np.float32),
                 rng.normal(size=num_envs).astype(np.float32), np.ones(num_envs, np.float32),
                 np.full(num_envs, t % 21 == 0), np.full(num_envs, t % 21 == 20))
    return rb


def bench_one(agent: str, conv_dtype: str, conv_impl: str, batch: int, res: int,
              updates: int, repeats: int, precision: str = "default",
              profile_dir: str | None = None, flops: bool = True,
              augment_at_gather: bool | None = None, num_seeds: int = 1,
              seed_updates: str = "vmap", flat_optimizer: bool | None = None) -> dict:
    """Time one config; `precision` is jax_default_matmul_precision for f32
    convs and dots ('default' = the backend's choice, TF32 on recent GPUs)."""
    with (contextlib.nullcontext() if precision == "default"
          else jax.default_matmul_precision(precision)):
        return _bench_one(agent, conv_dtype, conv_impl, batch, res, updates, repeats, precision,
                          profile_dir, flops, augment_at_gather, num_seeds, seed_updates, flat_optimizer)


def _bench_one(agent, conv_dtype, conv_impl, batch, res, updates, repeats, precision, profile_dir,
               flops, augment_at_gather, num_seeds, seed_updates, flat_optimizer):
    cfg = dataclasses.replace(drqv2_core.DrQV2Config(), batch_size=batch, conv_dtype=conv_dtype,
                              conv_impl=conv_impl)
    if augment_at_gather is not None:
        cfg = dataclasses.replace(cfg, augment_at_gather=augment_at_gather)
    if flat_optimizer is not None:
        cfg = dataclasses.replace(cfg, flat_optimizer=flat_optimizer)
    spec = agent_spec(agent, res, cfg)
    agent_mod = AGENTS[agent]
    state = agent_mod.init(jax.random.key(0), spec)
    rb = _replay(spec)
    step = jnp.int32(10_000)
    flops = count_flops(spec, state, rb, agent_mod) if flops else float("nan")

    many = agent_mod.update_many
    if num_seeds > 1:   # as the train loop: per-seed agent and replay, vmapped (flops stay per seed)
        stack = lambda x: jnp.broadcast_to(x, (num_seeds, *x.shape))
        state = jax.vmap(lambda k: agent_mod.init(k, spec))(jax.random.split(jax.random.key(0), num_seeds))
        rb = jax.tree.map(stack, rb)
        if seed_updates == "map":   # as train's --seed_updates=map: one seed after another
            def many(st, r, k, s, n):
                xs = (st, r, jax.random.split(k, num_seeds))
                return jax.lax.map(lambda x: agent_mod.update_many(*x, s, n), xs)
        else:
            vm = jax.vmap(agent_mod.update_many, in_axes=(0, 0, 0, None, None))
            many = lambda st, r, k, s, n: vm(st, r, jax.random.split(k, num_seeds), s, n)
    many = jax.jit(many, static_argnums=4, donate_argnums=0)
    t0 = time.perf_counter()
    compiled = many.lower(state, rb, jax.random.key(1), step, updates).compile()
    compile_s = time.perf_counter() - t0

    state, m = compiled(state, rb, jax.random.key(4), step)       # warm-up
    jax.block_until_ready((state, m))
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        state, m = compiled(state, rb, jax.random.key(5 + r), step)
        jax.block_until_ready((state, m))
        times.append((time.perf_counter() - t0) / updates)   # per (vmapped) update
    ms = 1e3 * statistics.median(times)
    if profile_dir:
        with jax.profiler.trace(profile_dir):
            state, m = compiled(state, rb, jax.random.key(99), step)
            jax.block_until_ready((state, m))
    return dict(agent=agent, conv_dtype=conv_dtype, conv_impl=conv_impl, precision=precision,
                augment_at_gather=cfg.augment_at_gather, flat_optimizer=cfg.flat_optimizer, num_seeds=num_seeds,
                seed_updates=seed_updates if num_seeds > 1 else "-",
                batch=batch, res=res, updates=updates, ms=ms, gflop=flops / 1e9,
                tflops=num_seeds * flops / (ms * 1e-3) / 1e12,
                compile_s=compile_s, finite=bool(np.isfinite(np.asarray(m["critic_loss"])).all()))


def build_parser():
    p = validate.Parser(prog="python -m experiments.bench learner", description=__doc__)
    p.add_argument("--agents", default="s2p,drqv2", help=f"comma list of {', '.join(AGENTS)}")
    p.add_argument("--conv_dtype", default="float32", help="comma list: float32,bfloat16")
    p.add_argument("--conv_impl", default="auto",
                   help="comma list: xla | im2col | auto (im2col on CPU, else xla)")
    p.add_argument("--batch", type=int, default=256, help="replay batch per update")
    p.add_argument("--res", type=int, default=96, help="image side in pixels")
    p.add_argument("--updates", type=int, default=50, help="updates per timed scan")
    p.add_argument("--repeats", type=int, default=3, help="timed scans (median)")
    p.add_argument("--precision", default="default",
                   help="comma list of jax_default_matmul_precision values: default, "
                        "tensorfloat32, float32 (true f32), bfloat16")
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="trace one extra scan per config into DIR/<agent>_<conv>_<precision> "
                        "and print where the device time goes [default: no trace]")
    validate.bool_flag(p, "augment_at_gather", default=None, sweep=True,
                       help="the random shift as a crop in the replay gather (frames stored padded) or on "
                            "the sampled batch; --augment_at_gather=false,true times both "
                            "[default: the agent config's]")
    validate.bool_flag(p, "flat_optimizer", default=None, sweep=True,
                       help="Adam on one raveled vector per optimiser (optax.flatten) or per leaf; "
                            "--flat_optimizer=false,true times both [default: the agent config's]")
    p.add_argument("--num_seeds", default="1",
                   help="comma list: seeds vmapped in one update (per-seed agent and replay, as the "
                        "train loop); ms is per vmapped update, TFLOP/s counts all seeds")
    p.add_argument("--seed_updates", default="vmap",
                   help="comma list of vmap | map: how several seeds' updates run (train's "
                        "--seed_updates); ignored for 1 seed")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the rows to FILE [default: none]")
    validate.bool_flag(p, "flops", default=True,
                       help="count FLOPs (an XLA:CPU compile per config; --no_flops skips it)")
    validate.bool_flag(p, "quick", help="2 updates x 1 repeat (CPU smoke run)")
    return p


def main(argv=None):
    p = build_parser()
    a = p.parse_args(argv)
    if a.quick:
        a.updates, a.repeats = 2, 1
    impls = [("im2col" if jax.default_backend() == "cpu" else "xla") if i == "auto" else i
             for i in a.conv_impl.split(",")]
    dev = jax.devices()[0]
    print(f"# jax {jax.__version__} on {dev.platform}:{getattr(dev, 'device_kind', '?')}, "
          f"batch {a.batch}, {a.res}x{a.res}, {a.updates} updates/scan, median of {a.repeats}")
    for ag in a.agents.split(","):
        if ag not in AGENTS:
            p.error(f"--agents {ag!r}: use one of {', '.join(AGENTS)}")
    for m in a.seed_updates.split(","):
        if m not in train.SEED_UPDATES:
            p.error(f"--seed_updates {m!r}: use one of {', '.join(train.SEED_UPDATES)}")
    gathers = a.augment_at_gather or [None]      # None: the agent config's default
    flats = a.flat_optimizer or [None]
    hdr = f"{'agent':7} {'seeds':>5} {'mode':4} {'conv':9} {'impl':8} {'gather':6} {'adam':4} {'precision':13} {'ms/upd':>9} {'GFLOP/upd':>10} {'TFLOP/s':>8} {'compile_s':>9}"
    print(hdr)
    print("-" * len(hdr))
    rows = []
    for agent in a.agents.split(","):
        for impl in impls:
            for dt in a.conv_dtype.split(","):
                combos = [(x, y, fl, int(z), m) for x in a.precision.split(",")
                          for y in gathers for fl in flats
                          for z in a.num_seeds.split(",")
                          for m in (a.seed_updates.split(",") if int(z) > 1 else ["-"])]
                for prec, g, fl, ns, mode in combos:
                    gname = {None: "default", True: "on", False: "off"}[g]
                    pdir = (os.path.join(a.profile, f"{agent}_{impl}_{dt}_{prec}_{gname}"
                                         + ("_flat" if fl else "") + (f"_x{ns}{mode}" if ns > 1 else ""))
                            if a.profile else None)
                    r = bench_one(agent, dt, impl, a.batch, a.res, a.updates, a.repeats, prec,
                                  pdir, a.flops, g, ns,
                                  mode if ns > 1 else "vmap", fl)
                    rows.append(r)
                    gather = "on" if r["augment_at_gather"] else "off"
                    adam = "flat" if r["flat_optimizer"] else "leaf"
                    print(f"{r['agent']:7} {ns:5d} {mode:4} {r['conv_dtype']:9} {r['conv_impl']:8} {gather:6} {adam:4} {prec:13} "
                          f"{r['ms']:9.2f} {r['gflop']:10.2f} {r['tflops']:8.3f} {r['compile_s']:9.1f}"
                          + ("" if r["finite"] else "  (non-finite loss!)"), flush=True)
                    if pdir:
                        lines = profile_trace.summarise(pdir, top=40)
                        with open(pdir + ".txt", "w") as f:
                            f.write("\n".join(lines) + "\n")
                    if a.json:      # after every row: a run cut by its timeout keeps what it measured
                        with open(a.json, "w") as f:
                            json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
