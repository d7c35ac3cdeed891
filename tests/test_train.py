"""s2p_jax.train and s2p_jax.checkpoint on a toy pixel env (fast compiles, CPU).

The env is tests/toy_pixel_env.py behind the train loop's env protocol
(`train.EnvFns`); experiments.run with the MJX env is tests/test_train_run.py.
"""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import toy_pixel_env as T
from s2p_jax import checkpoint, train
from s2p_jax.agents import drqv2, drqv2_core, s2p_drqv2

CFG = T.ToyConfig(res=16, decisions=6)
AGENT = drqv2_core.DrQV2Config(batch_size=8, channels=(8, 8), feature_dim=8, hidden_dims=(16,),
                           conv_impl="im2col", num_expl_steps=20, aug_pad=1)


@struct.dataclass
class ToyS:
    toy: T.ToyState
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    first: jax.Array
    frames: jax.Array
    succ: jax.Array
    rng: jax.Array


def toy_reset(rng):
    rng, key = jax.random.split(rng)
    t = T.reset(CFG, key)
    return ToyS(toy=t, obs=t.stack, reward=jnp.zeros(()), done=jnp.zeros((), bool),
                first=jnp.ones((), bool), frames=jnp.zeros((), jnp.int32),
                succ=jnp.zeros((), bool), rng=rng)


def toy_step_stream(state, stream, action):
    """S2P-shaped: stream 0 moves (x, y, z), stream 1 moves z; one env step each."""
    dxyz = action[:3] if stream == 0 else jnp.concatenate([jnp.zeros(2), action])
    nt = T._physics(CFG, state.toy, dxyz)
    r, succ = T.reward_fn(CFG, nt)
    t = nt.t + (1 if stream == 1 else 0)
    nt = nt.replace(t=t)
    done = succ | ((t >= CFG.decisions) if stream == 1 else False)
    nxt = state.replace(toy=nt, obs=nt.stack, reward=r, done=done, first=jnp.zeros((), bool),
                        frames=state.frames + 1, succ=succ)
    keep = state.replace(first=jnp.zeros((), bool))
    return jax.tree.map(lambda a, b: jnp.where(state.done, a, b), keep, nxt)


def toy_auto_reset(state):
    fresh = toy_reset(state.rng)
    return jax.tree.map(lambda a, b: jnp.where(state.done, a, b), fresh, state)


ENV = train.EnvFns(reset=toy_reset, step_stream=toy_step_stream, auto_reset=toy_auto_reset,
                   success=lambda s: s.succ, action_dims=(4, 1), obs_shape=(3, 16, 16, 3),
                   frames_per_decision=2, decisions_per_episode=CFG.decisions)
SPEC = s2p_drqv2.make_spec(ENV.obs_shape, 4, 1, AGENT)
TCFG = train.TrainConfig(num_envs=2, num_seeds=2, chunk_iters=4, utd=1, warmup_frames=24,
                         capacity_per_env=40, eval_episodes=3)


# tiny learner sizes for the other agents' train-loop tests (their own agent configs)
TINY_AGENT = dict(batch_size=8, channels=(8, 8), feature_dim=8, hidden_dims=(16,), conv_impl="im2col",
                  num_expl_steps=20, aug_pad=1)


def vmapped_seeds_match_single(agent, spec, replay, step=10_000, num_updates=2):
    """The agents' shared check: update_many vmapped over two seeds' states (one replay)
    equals each seed's own update_many, params and metrics. Returns the vmapped
    (state, metrics) for agent-specific checks."""
    keys = jax.random.split(jax.random.key(0), 2)
    states = jax.jit(jax.vmap(lambda k: agent.init(k, spec)))(keys)
    rngs = jax.random.split(jax.random.key(5), 2)
    vm = jax.jit(jax.vmap(agent.update_many, in_axes=(0, None, 0, None, None)), static_argnums=4)
    out_v, met_v = vm(states, replay, rngs, step, num_updates)
    um = jax.jit(agent.update_many, static_argnums=4)
    for i in range(2):
        out_s, met_s = um(agent.init(keys[i], spec), replay, rngs[i], step, num_updates)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a[i], b, rtol=2e-5, atol=2e-6),
                     (out_v.params, met_v), (out_s.params, met_s))
    return out_v, met_v


def guarded_chunk(env, agent, spec, tcfg=TCFG):
    """The compiled loop of `agent` on `env`: two chunks (compiles, then past the warm-up),
    a third under jax.transfer_guard("disallow"). Returns (state, the third chunk's metrics
    as numpy, the eval metrics of the final agents)."""
    init, run_chunk, evaluate = train.make_train(env, agent, spec, tcfg)
    st = jax.jit(init)(train.seed_keys(0, tcfg.num_seeds))
    st, _ = run_chunk(st)
    st, _ = run_chunk(st)
    with jax.transfer_guard("disallow"):
        st, m = run_chunk(st)
    ev, _ = evaluate(st.seeds.agent, train.eval_keys(0, tcfg.num_seeds, 0))
    assert np.asarray(ev["eval_success"]).shape == (tcfg.num_seeds,)
    return st, jax.tree.map(np.asarray, m), ev


@pytest.fixture(scope="module")
def fns():
    return train.make_train(ENV, drqv2_core, SPEC, TCFG)


def _host(m):
    return jax.tree.map(np.asarray, m)


def test_warmup_then_utd_updates(fns):
    init, run_chunk, _ = fns
    st = jax.jit(init)(train.seed_keys(0, 2))
    st, m0 = run_chunk(st)
    st, m1 = run_chunk(st)
    m0, m1 = _host(m0), _host(m1)
    n_warm = train.warmup_iters(ENV, SPEC, TCFG)                     # 6 vector steps
    assert n_warm == 6 and (m0["updates"] == 0).all()
    assert (m1["updates"] == (8 - n_warm + 1) * TCFG.updates_per_iter).all()
    assert int(st.iteration) == 8 and st.seeds.frames.shape == (2,)
    assert (np.asarray(st.seeds.replay.pos) == 8).all()
    assert (m0["env_frames"] == 16).all()                            # 4 steps x 2 envs x 2 frames
    assert not np.allclose(m1["critic_loss"][0], m1["critic_loss"][1])  # seeds differ


def test_seed_updates_map_equals_vmap(fns):
    """lax.map over seeds (dense convs per seed) is the same loop as vmap (grouped convs)."""
    init, run_chunk, _ = fns
    _, run_map, _ = train.make_train(ENV, drqv2_core, SPEC, dataclasses.replace(TCFG, seed_updates="map"))
    a = b = jax.jit(init)(train.seed_keys(0, 2))
    for _ in range(2):
        a, ma = run_chunk(jax.tree.map(jnp.copy, a))
        b, mb = run_map(jax.tree.map(jnp.copy, b))
    assert (_host(mb)["updates"] > 0).all()
    jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-5), _host(ma), _host(mb))
    jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-4, atol=1e-5),
                 a.seeds.agent.params, b.seeds.agent.params)
    with pytest.raises(ValueError, match="seed_updates 'pmap'"):
        train.make_train(ENV, drqv2_core, SPEC, dataclasses.replace(TCFG, seed_updates="pmap"))


def test_chunk_has_no_host_transfers(fns):
    init, run_chunk, evaluate = fns
    st = jax.jit(init)(train.seed_keys(1, 2))
    st, _ = run_chunk(st)                                            # compile outside the guard
    keys = jax.device_put(train.eval_keys(1, 2, 0))
    evaluate(st.seeds.agent, keys)
    with jax.transfer_guard("disallow"):
        st, m = run_chunk(st)
        st, m = run_chunk(st)
        ev, video = evaluate(st.seeds.agent, keys)
    assert _host(m)["updates"].shape == (2,)
    assert video.shape == (2, 1 + 2 * CFG.decisions, 16, 16, 3) and video.dtype == jnp.uint8
    assert ((np.asarray(ev["eval_success"]) >= 0) & (np.asarray(ev["eval_success"]) <= 1)).all()


def test_checkpoint_restore_continues_bit_exactly(fns, tmp_path):
    init, run_chunk, _ = fns
    st = train.place(jax.jit(init)(train.seed_keys(2, 2)))
    for _ in range(2):
        st, _ = run_chunk(st)
    ck = checkpoint.Checkpointer(str(tmp_path / "ck"))
    ck.save(2, st, {"chunk": 2})
    abstract = jax.eval_shape(init, train.seed_keys(2, 2))
    saved_agent = jax.device_get(st.seeds.agent)
    ref = []
    for _ in range(2):
        st, m = run_chunk(st)
        ref.append(_host(m))
    restored, meta = ck.restore(abstract)
    assert meta == {"chunk": 2}
    compiled = run_chunk._cache_size()
    for r in ref:
        restored, m = run_chunk(restored)
        for k in r:
            np.testing.assert_array_equal(_host(m)[k], r[k], err_msg=k)
    assert run_chunk._cache_size() == compiled            # restored state reuses the compile
    agent, meta = ck.restore_part(abstract, lambda s: s.seeds.agent)   # what the policy server reads
    assert meta == {"chunk": 2}
    assert jax.tree.structure(agent) == jax.tree.structure(saved_agent)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(agent), saved_agent)
    with pytest.raises(ValueError, match="subtree"):
        ck.restore_part(abstract, lambda s: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), s.seeds.agent))
    ck.close()
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.Checkpointer(str(tmp_path / "empty")).restore(abstract)


@pytest.mark.slow
def test_two_cpu_devices_shard_seeds_and_envs(tmp_path):
    """Seeds (2 seeds) and envs (1 seed, 2 envs) sharded over 2 forced host devices."""
    code = f"""
import sys; sys.path.insert(0, {os.path.dirname(__file__)!r})
import dataclasses, jax, numpy as np
import test_train as TT
from s2p_jax import train
from s2p_jax.agents import drqv2_core
assert len(jax.devices()) == 2
mesh = jax.sharding.Mesh(np.array(jax.devices()), ("d",))
for seeds in (2, 1):
    tcfg = dataclasses.replace(TT.TCFG, num_seeds=seeds)
    init0, _, _ = train.make_train(TT.ENV, drqv2_core, TT.SPEC, tcfg)
    keys = train.seed_keys(0, seeds)
    sh = train.state_shardings(jax.eval_shape(init0, keys), mesh)
    init, run_chunk, _ = train.make_train(TT.ENV, drqv2_core, TT.SPEC, tcfg, sh)
    st = jax.jit(init, out_shardings=sh)(keys)
    st, m = run_chunk(st)
    spec = st.seeds.replay.frames.sharding.spec
    print(seeds, spec, np.asarray(m["env_frames"]))
    assert len(st.seeds.replay.frames.sharding.device_set) == 2
"""
    env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]


def test_plot_pools_seeds_per_task_and_method(tmp_path):
    import json
    from experiments import plot
    dirs = []
    for task in ("square", "x_shape"):
        for method, speed in (("s2p_drqv2", 2.0), ("drqv2", 1.0)):
            d = tmp_path / f"{task}_{method}"
            d.mkdir()
            (d / "config.json").write_text(json.dumps({"run": {"task": task, "method": method,
                                                               "force_penalty": False, "action_repeat": None}}))
            with open(d / "metrics.jsonl", "w") as fh:
                for seed in range(3):
                    for frames in range(0, 60_001, 10_000):
                        sr = min(1.0, speed * frames / 60_000 + 0.05 * seed)
                        fh.write(json.dumps({"frames": frames, "seed": seed, "eval_success": sr}) + "\n")
                        fh.write(json.dumps({"frames": frames + 1, "seed": seed, "eval_success": None}) + "\n")
            dirs.append(str(d))
    _, curves = plot.load_run(dirs[0])
    x, mean, std, n = plot.aggregate(curves)
    assert n == 3 and len(x) == 7 and mean[-1] == 1.0 and std[0] > 0
    out = plot.plot(dirs, str(tmp_path / "fig.png"))
    assert os.path.getsize(out) > 10_000
    # the table prints the same numbers: seed values and mean +- population std at each eval
    lines = plot.table(dirs).splitlines()
    assert lines[0] == "square:" and "x_shape:" in lines
    row = next(l for l in lines if l.startswith("| 30.0K"))       # square, 30K: s2p 1.0 / 1.0 / 1.0, drqv2 .5/.55/.6
    # (3 seeds: the bootstrap CI of the mean is their range wherever one resample in 27 is
    # all one seed, more than the 2.5% tail)
    assert row == ("| 30.0K | 0.50 / 0.55 / 0.60 | 0.55 +- 0.04 | [0.50, 0.60] | 1.00 / 1.00 / 1.00 | 1.00 +- 0.00 "
                   "| [1.00, 1.00] |")
    assert "DrQ-v2 (s0/s1/s2) | mean +- std | 95% CI | S2P-DrQ-v2 (s0/s1/s2)" in lines[2]
    assert lines[3] == "|---:|---|---:|---:|---|---:|---:|"
    # a run cut short (S2P, square: seed 2 at 30K, the others at 40K) leaves its later evals empty
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "config.json").write_text((tmp_path / "square_s2p_drqv2" / "config.json").read_text())
    with open(tmp_path / "square_s2p_drqv2" / "metrics.jsonl") as fh:
        lines_in = [json.loads(l) for l in fh]
    (cut / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines_in
                                               if x["frames"] <= (30_000 if x["seed"] == 2 else 40_000)))
    rows = plot.table([str(cut), str(tmp_path / "square_drqv2")]).splitlines()
    assert ("| 40.0K | 0.67 / 0.72 / 0.77 | 0.72 +- 0.04 | [0.67, 0.77] | 1.00 / 1.00 / - | 1.00 +- 0.00 (n=2) "
            "| - |") in rows
    assert "| 60.0K | 1.00 / 1.00 / 1.00 | 1.00 +- 0.00 | [1.00, 1.00] | - / - / - | - | - |" in rows
    # --at: each seed's first eval at or after each frame count (15K -> the 20K eval), labelled
    # with the evals taken; none after a seed's last eval (S2P seed 2 stops at 30K)
    rows = plot.table([str(cut), str(tmp_path / "square_drqv2")], at=[15_000, 30_000, 35_000, 70_000]).splitlines()
    assert rows[4:8] == [
        "| 15K (20.0K) | 0.33 / 0.38 / 0.43 | 0.38 +- 0.04 | [0.33, 0.43] | 0.67 / 0.72 / 0.77 | 0.72 +- 0.04 | [0.67, 0.77] |",
        "| 30K (30.0K) | 0.50 / 0.55 / 0.60 | 0.55 +- 0.04 | [0.50, 0.60] | 1.00 / 1.00 / 1.00 | 1.00 +- 0.00 | [1.00, 1.00] |",
        "| 35K (40.0K) | 0.67 / 0.72 / 0.77 | 0.72 +- 0.04 | [0.67, 0.77] | 1.00 / 1.00 / - | 1.00 +- 0.00 (n=2) | - |",
        "| 70K (none) | - / - / - | - | - | - / - / - | - | - |"]
    # --metric: any numeric key but a line's position; a learner key tabulates from its train lines
    d = tmp_path / "losses"
    d.mkdir()
    (d / "config.json").write_text((tmp_path / "square_drqv2" / "config.json").read_text())
    (d / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in [
        {"frames": 0, "env_frames": 0, "seed": 0, "chunk": 0, "eval_success": 0.0, "critic_loss": None},
        {"frames": 2560, "env_frames": 2560, "seed": 0, "chunk": 1, "critic_loss": 1.5, "running": True},
        {"frames": 5120, "env_frames": 5120, "seed": 0, "chunk": 2, "critic_loss": 250.0}]))
    assert plot.metric_keys(plot.read_metrics(str(d / "metrics.jsonl"))) == {"eval_success", "critic_loss"}
    assert plot.table([str(d)], "critic_loss", at=[2000, 5120]).splitlines()[4:6] == [
        "| 2K (2.6K) | 1.50 | 1.50 +- 0.00 |", "| 5.12K (5.1K) | 250.00 | 250.00 +- 0.00 |"]
    # the mid-training line: 30K of the paper's 60K, also for runs cut at 30K; half a short run
    assert plot.mid_training(61_440) == plot.mid_training(30_720) == 30_000
    assert plot.mid_training(800) == 400
    # one method's paper config is solid and its deviations get distinct styles
    styles = plot.line_styles({"S2P": ("s2p_drqv2", False), "S2P, k=2": ("s2p_drqv2", True),
                               "S2P, k=2, eps": ("s2p_drqv2", True), "DrQ, k=2": ("drqv2", True)})
    assert styles == {"S2P": "-", "S2P, k=2": "--", "S2P, k=2, eps": ":", "DrQ, k=2": "--"}
    # a deviation option is named in the label (and never pooled with the paper's config)
    shaped = {"task": "square", "method": "drqv2", "reach_orientation_scale": 2.0}
    assert plot.method_label(shaped) == "DrQ-v2, orient. shaping k=2" and plot.deviates(shaped)
    eps = {"method": "s2p_drqv2", "reach_orientation_scale": 0.0, "complete_dist_mm": 1.5}
    assert plot.method_label(eps) == "S2P-DrQ-v2, eps_f=1.5 mm" and plot.deviates(eps)
    assert not plot.deviates({"method": "drqv2", "complete_dist_mm": 1.0, "terminal_on_success": False})
    assert plot.legend_label("S2P", {"trapezoid": {"S2P": 3}, "x_shape": {"S2P": 3, "DrQ": 1}}) == "S2P (n=3)"
    assert plot.legend_label("S2P", {"trapezoid": {"S2P": 1}, "x_shape": {"S2P": 2}}) == \
        "S2P (n: trapezoid 1, x-shape 2)"
    assert plot.method_label({"method": "drqv2"}) == "DrQ-v2" and not plot.deviates({"method": "drqv2"})


def _seed_runs(root, task, method, seeds, curve):
    """One run directory per seed (as separate seed runs are), eval_success = curve(seed, frames)."""
    import json
    dirs = []
    for seed in seeds:
        d = root / f"{task}_{method}_s{seed}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"run": {"task": task, "method": method}}))
        (d / "metrics.jsonl").write_text("".join(
            json.dumps({"frames": f, "seed": seed, "eval_success": curve(seed, f)}) + "\n"
            for f in range(0, 60_001, 10_000)))
        dirs.append(str(d))
    return dirs


def test_plot_bootstrap_band_with_three_seeds_std_with_two(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt
    from PIL import Image
    from experiments import plot
    noisy = lambda s, f: float(np.clip(f / 60_000 + 0.1 * ((s * 7 + f // 10_000 * 3) % 5 - 2), 0, 1))  # noqa: E731
    three = _seed_runs(tmp_path, "trapezoid", "s2p_drqv2", (0, 1, 2), noisy)
    two = _seed_runs(tmp_path, "trapezoid", "drqv2", (0, 1), noisy)
    groups, _ = plot.group_runs(three + two)
    x, mean, lo, hi, kind = plot.band(groups["trapezoid"]["S2P-DrQ-v2"])
    ys = np.array([[noisy(s, f) for f in x] for s in (0, 1, 2)])
    assert kind == "ci" and len(x) == 7
    assert np.all(lo >= ys.min(0) - 1e-12) and np.all(hi <= ys.max(0) + 1e-12)
    assert np.all(lo <= mean) and np.all(mean <= hi) and np.any(hi > lo)
    np.testing.assert_array_equal(plot.band(groups["trapezoid"]["S2P-DrQ-v2"])[2], lo)   # fixed RNG seed
    x2, mean2, lo2, hi2, kind2 = plot.band(groups["trapezoid"]["DrQ-v2"])
    ys2 = np.array([[noisy(s, f) for f in x2] for s in (0, 1)])
    assert kind2 == "std"
    np.testing.assert_allclose(hi2, ys2.mean(0) + ys2.std(0))

    figs = []
    monkeypatch.setattr(plt, "close", figs.append)             # keep the figure to look at
    out = plot.plot(three + two, str(tmp_path / "fig.png"))
    assert Image.open(out).info["dpi"][0] >= 199.5
    (ax, *_), = [f.axes for f in figs]
    seeds_drawn = [l for l in ax.get_lines() if l.get_linewidth() == 0.6]
    assert len(seeds_drawn) == 3                               # only the 3-seed method's seeds
    assert {tuple(l.get_ydata()) for l in seeds_drawn} == {tuple(100 * y) for y in ys}
    s2p_band = ax.collections[1].get_paths()[0].vertices[:, 1]   # sorted labels: DrQ-v2 first
    assert s2p_band.min() >= 100 * ys.min() - 1e-9 and s2p_band.max() <= 100 * ys.max() + 1e-9
    legend = figs[0].legends[0]
    assert legend.get_title().get_text() == plot.band_caption({"ci", "std"})
    assert "bootstrap 95% CI" in legend.get_title().get_text() and "(n < 3)" in legend.get_title().get_text()
    figs[0].canvas.draw()
    assert legend.get_window_extent().y1 <= ax.get_tightbbox().y0    # below the panels, not over them
    assert [t.get_text() for t in legend.get_texts()] == ["DrQ-v2 (n=2)", "S2P-DrQ-v2 (n=3)"]
    rows = plot.table(three + two).splitlines()
    assert rows[2] == "| frames | DrQ-v2 (s0/s1) | mean +- std | S2P-DrQ-v2 (s0/s1/s2) | mean +- std | 95% CI |"


def test_bootstrap_ci_is_the_percentile_bootstrap_of_the_mean():
    import itertools
    from experiments import plot
    vals = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    lo, hi = plot.bootstrap_ci(np.stack([vals, vals[::-1]], 1))     # two columns, seeds on axis 0
    # every one of the 5**5 resamples, equally likely: the exact bootstrap distribution
    exact = np.sort([vals[list(i)].mean() for i in itertools.product(range(5), repeat=5)])
    want = np.percentile(exact, [2.5, 97.5])
    np.testing.assert_allclose([lo[0], hi[0]], want, atol=0.03)
    np.testing.assert_allclose([lo[1], hi[1]], want, atol=0.03)
    assert 0 < lo[0] < 0.5 < hi[0] < 1                          # narrower than the seeds' range


@pytest.mark.parametrize("preset", ["default", "smoke", "shaped", "fig_benchmark", "fig_force", "ablation_ar",
                                    "ablation_sac"])
def test_presets_resolve_and_validate(preset, tmp_path, monkeypatch):
    from experiments import presets, run, validate
    # GPU configs: their replay is checked against the GPU's memory there, not this host's
    monkeypatch.setattr(validate, "host_memory_available", lambda: None)
    cfg, _ = run.resolve([f"--preset={preset}", f"--logdir={tmp_path}/r"])
    assert cfg.preset == preset
    if preset == "default":
        assert (cfg.frames, cfg.utd, cfg.batch_size, cfg.image_size, cfg.channels, cfg.hidden_dims) == \
            (60_000, 2, 256, 96, (32, 64, 128, 256), (1024, 1024))
    assert all(c.startswith("python -m experiments.run") for c in presets.commands(preset))
    assert set(presets.GRIDS.get(preset, ((), ()))[1]) <= set(run.METHODS)     # every method runs
    assert cfg.reach_orientation_scale == (2.0 if preset == "shaped" else 0.0)
    assert cfg.complete_dist_mm == 1.0                                          # the paper's eps_f


@pytest.mark.parametrize("terminal", [False, True])
def test_success_discount_follows_the_truncation_reading(terminal):
    """Default (paper: success truncates) stores discount 1; terminal_on_success stores 0."""
    def always_succeed(state, stream, action):
        nxt = toy_step_stream(state, stream, action)
        return jax.tree.map(lambda a, b: jnp.where(state.done, a, b), state,
                            nxt.replace(done=jnp.ones((), bool), succ=jnp.ones((), bool)))
    env = dataclasses.replace(ENV, step_stream=always_succeed)
    cfg = dataclasses.replace(TCFG, num_seeds=1, warmup_frames=10_000, terminal_on_success=terminal)
    init, run_chunk, _ = train.make_train(env, drqv2_core, SPEC, cfg)
    st, _ = run_chunk(jax.jit(init)(train.seed_keys(0, 1)))
    rb = st.seeds.replay
    written = np.arange(rb.reward.shape[-1]) < int(np.asarray(rb.pos).reshape(-1)[0])
    transitions = written & ~np.asarray(rb.last)[0, 0]
    assert transitions.sum() >= 2  # every other slot is a success, then a terminal slot
    assert np.all(np.asarray(rb.discount)[0, 0][transitions] == (0.0 if terminal else 1.0))


def test_eval_reports_final_state_diagnostics_and_max_stage():
    """eval_<k> is the mean of the diagnostic over the final states; eval_max_stage the
    per-episode maximum of 'stage' over time (here 'stage' is 1 only after the first decision)."""
    env = dataclasses.replace(ENV, diagnostics=lambda s: {
        "stage": (s.toy.t == 1).astype(jnp.float32), "decisions": s.toy.t.astype(jnp.float32)},
        stage_names=("low", "high"))
    cfg = dataclasses.replace(TCFG, num_seeds=1)
    init, _, evaluate = train.make_train(env, drqv2_core, SPEC, cfg)
    st = jax.jit(init)(train.seed_keys(0, 1))
    m, video = evaluate(st.seeds.agent, train.eval_keys(0, 1, 0))
    m = {k: float(np.asarray(v)[0]) for k, v in m.items()}
    assert m["eval_max_stage"] == 1.0 and m["eval_stage"] == 0.0
    assert m["eval_end_low"] == 1.0 and m["eval_end_high"] == 0.0    # fractions by final stage
    assert 1.0 <= m["eval_decisions"] <= CFG.decisions
    for i in range(5):                                       # S2P: (x, y, z, r) + (z)
        assert 0.0 <= m[f"eval_action_sat_{i}"] <= 1.0 and 0.0 <= m[f"eval_action_abs_{i}"] <= 1.0
    assert "eval_action_abs_5" not in m
    assert video.shape[1] == 1 + 2 * ENV.decisions_per_episode


def test_agent_step_counts_decisions():
    """The agents' `step` is DrQ-v2's global_step: decisions summed over envs, i.e. executed
    env frames // frames_per_decision (2 here), in act and in update_many alike."""
    import types

    def act(state, obs, stream, rng, step, explore):
        # the step as the action, so the replay records what act saw
        return jnp.full((obs.shape[0], SPEC.action_dims[stream]), step, jnp.float32)

    def update_many(state, replay, rng, step, num_updates):
        return state, {"step_seen": jnp.asarray(step, jnp.float32)}

    rec = types.SimpleNamespace(init=drqv2_core.init, act=act, update_many=update_many)
    # one seed; warm-up 32 frames = 8 vector steps: only the 8th (last) one updates
    tcfg = dataclasses.replace(TCFG, num_seeds=1, warmup_frames=32)
    init, run_chunk, _ = train.make_train(ENV, rec, SPEC, tcfg)
    st = jax.jit(init)(train.seed_keys(0, 1))
    st, _ = run_chunk(st)
    st, m = run_chunk(st)
    rb = jax.tree.map(lambda x: np.asarray(x)[0], st.seeds.replay)
    last = rb.last[:, :8]                                             # (N, 8 vector steps)
    executed = 2 * (~last).sum(0)                                     # frames of each vector step
    frames_before = np.concatenate([[0], np.cumsum(executed)[:-1]])
    for e in range(last.shape[0]):
        live = ~last[e]
        np.testing.assert_array_equal(rb.action[e, :8, 0][live], (frames_before // 2)[live])
    frames = int(np.asarray(m["env_frames"])[0])
    assert frames == executed.sum() and frames > 16
    assert float(np.asarray(m["step_seen"])[0]) == frames // 2


def test_blowups_and_nonfinite_losses_are_counted():
    """train_blowups counts the chunk's episodes that ended in a blow-up (here: every
    episode that ended without success); nonfinite_updates the updates whose metrics
    were NaN / inf, so a null loss in metrics.jsonl is told apart from "no update yet"."""
    import types
    from experiments import run

    def nan_update_many(state, replay, rng, step, num_updates):
        state, m = drqv2_core.update_many(state, replay, rng, step, num_updates)
        return state, {**m, "critic_loss": m["critic_loss"] * jnp.nan}

    agent = types.SimpleNamespace(init=drqv2_core.init, act=drqv2_core.act, update_many=nan_update_many)
    env = dataclasses.replace(ENV, blowup=lambda s: ~s.succ)
    init, run_chunk, _ = train.make_train(env, agent, SPEC, TCFG)
    st = jax.jit(init)(train.seed_keys(0, 2))
    streaks, total_eps = [0, 0], 0
    for chunk in range(3):
        st, m = run_chunk(st)
        m = _host(m)
        eps, succ = m["train_episodes"], np.rint(m["train_success"] * m["train_episodes"])
        np.testing.assert_array_equal(m["train_blowups"], eps - succ)
        total_eps += int(eps.sum())
        np.testing.assert_array_equal(m["nonfinite_updates"], m["updates"])   # every update NaN
        assert np.isnan(m["critic_loss"][m["updates"] > 0]).all()
        streaks = run.nonfinite_streaks(streaks, m["updates"], m["nonfinite_updates"])
        assert streaks == ([0, 0] if chunk == 0 else [chunk, chunk])       # chunk 0: warm-up, no updates
    assert total_eps > 0
    assert run.nonfinite_streaks([2, 2], [8, 8], [8, 4]) == [3, 0]          # one finite round resets
    # the plain env counts none, and finite updates count no non-finite ones
    init, run_chunk, _ = train.make_train(ENV, drqv2_core, SPEC, TCFG)
    st = jax.jit(init)(train.seed_keys(0, 2))
    for _ in range(2):
        st, m = run_chunk(st)
    m = _host(m)
    assert (m["train_blowups"] == 0).all() and (m["nonfinite_updates"] == 0).all() and (m["updates"] > 0).all()
