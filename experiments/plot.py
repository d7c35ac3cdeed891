"""Success rate vs frames over seeds, one panel per task (the paper's Fig. rr_2).

    python -m experiments.plot RUN_DIR [RUN_DIR ...] --out=curves.png
    python -m experiments.plot RUN_DIR [RUN_DIR ...] --table     # the same numbers, as markdown
    python -m experiments.plot RUN_DIR ... --table --at=15000,30000,45000,60000 --metric=eval_max_stage

Each RUN_DIR is an experiments.run directory (config.json + metrics.jsonl);
runs of the same task and method (e.g. separate seed runs) are pooled. With
MIN_SEEDS_FOR_CI or more seeds a curve is the seeds' mean with a percentile-bootstrap
95% confidence band (BOOTSTRAP_RESAMPLES resamples of the seeds, fixed RNG seed) over
each seed as a thin line; with fewer, the mean with a +- std band. The gray dashed
line marks mid-training, 30K of the paper's 60K frames, where it quotes its gaps.
`--metric` is any numeric key the runs log (the evals' stage reached, tip distances and
action saturation; the learner's losses and Q: docs/training.md, "Outputs"); `--at` gives
a table's rows at chosen frames, each seed's first logged value at or after them.
"""
from __future__ import annotations

import collections
import json
import math
import os
import sys

import numpy as np

from experiments import validate

LABELS = {"s2p_drqv2": "S2P-DrQ-v2", "drqv2": "DrQ-v2", "s2p_sac": "S2P-SAC", "maple": "MAPLE",
          "svea": "S2P-SVEA"}
COLORS = {"s2p_drqv2": "tab:red", "drqv2": "tab:blue", "s2p_sac": "tab:green", "maple": "tab:orange",
          "svea": "tab:purple"}


METRICS = {"eval_success": "success rate (%)", "eval_return": "eval return"}   # axis labels; others: the key
# matplotlib's Agg canvas formats (FigureCanvasBase.get_supported_filetypes), checked before drawing
IMAGE_FORMATS = ("png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff", "webp", "pgf",
                 "raw", "rgba")
DPI = 200
# Below 3 seeds a bootstrap band is the seeds themselves (2 seeds: 4 resamples), so it says
# nothing a std band does not; from 3 on it is the band the curves carry.
MIN_SEEDS_FOR_CI = 3
BOOTSTRAP_RESAMPLES = 2000
CI_LEVEL = 0.95
BOOTSTRAP_SEED = 0


def mid_training(last_frames: float) -> float:
    """Where the gray line goes: half the paper's 60K budget (30K, where it quotes its gaps),
    also for runs cut at 30K; half the data for runs shorter than that (smoke runs)."""
    from experiments import config
    half = config.RunConfig().train.frames / 2
    return half if last_frames >= half else last_frames / 2


class RunError(ValueError):
    """A run directory that cannot be plotted (one line)."""


def read_metrics(path: str, warn=None) -> list[dict]:
    """The lines of a metrics.jsonl. A last line without its newline that is not JSON is
    what a kill mid-write leaves: skipped, with a warning; any other bad line raises RunError."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as e:
        raise RunError(f"{path} is unreadable ({e.strerror})") from None
    lines = raw.split(b"\n")
    complete = raw.endswith(b"\n")
    if complete:
        lines = lines[:-1]
    out = []
    for i, line in enumerate(lines, 1):
        try:
            x = json.loads(line)
            if not isinstance(x, dict) or not isinstance(x.get("frames"), (int, float)) or "seed" not in x:
                raise ValueError("not a metrics line (an object with frames and seed)")
        except (ValueError, UnicodeDecodeError) as e:
            if i == len(lines) and not complete:
                (warn or _warn)(f"warning: {path}: skipped the truncated last line {i} "
                                f"(an interrupted write)")
                continue
            raise RunError(f"{path} line {i} is not a metrics line ({type(e).__name__}: "
                           f"{' '.join(str(e).split())[:120]})") from None
        out.append(x)
    if not out:
        raise RunError(f"{path} has no metrics lines")
    return out


def _warn(message: str) -> None:
    print(message, file=sys.stderr)


def read_config(run_dir: str) -> dict:
    path = os.path.join(run_dir, "config.json")
    try:
        with open(path) as fh:
            cfg = json.load(fh)["run"]
        if isinstance(cfg, dict):
            from experiments import config
            cfg = config.flat_view(cfg)     # the tree, or an older run's flat "run"
        if not isinstance(cfg, dict) or not isinstance(cfg.get("task"), str) or not isinstance(cfg.get("method"), str):
            raise ValueError("no run.task / run.method")
    except FileNotFoundError:
        raise RunError(f"{run_dir} is not a run directory (no config.json)") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RunError(f"{path} is unreadable ({type(e).__name__}: {' '.join(str(e).split())[:120]})") from None
    return cfg


def load_run(run_dir: str, metric: str = "eval_success"):
    """(config['run'], {seed: (frames, metric)}) from the eval lines of one run."""
    cfg = read_config(run_dir)
    curves = collections.defaultdict(dict)
    for x in read_metrics(os.path.join(run_dir, "metrics.jsonl")):
        if isinstance(x.get(metric), (int, float)) and not isinstance(x.get(metric), bool):
            curves[x["seed"]][x["frames"]] = x[metric]
    return cfg, {s: (np.array(sorted(c)), np.array([c[k] for k in sorted(c)])) for s, c in curves.items()}


def method_label(cfg: dict) -> str:
    label = LABELS.get(cfg["method"], cfg["method"])
    if cfg.get("action_repeat"):
        label += f" (AR={cfg['action_repeat']})"
    for key, name in DEVIATIONS.items():
        if _deviates(cfg, key):
            label += ", " + name(cfg[key])
    return label


# Config fields that depart from the paper when not at its value (experiments.config's defaults)
# (docs/learning.md, docs/training.md): field -> label.
DEVIATIONS = {"reach_orientation_scale": lambda k: f"orient. shaping k={k:g}",
              "complete_dist_mm": lambda mm: f"eps_f={mm:g} mm",
              "terminal_on_success": lambda _: "terminal success"}


def _deviates(cfg: dict, key: str) -> bool:
    from experiments import config
    default = config.defaults()[config.ALIASES[key]]
    return cfg.get(key, default) != default


def deviates(cfg: dict) -> bool:
    """A run with a deviation option from the paper (drawn dashed)."""
    return any(_deviates(cfg, key) for key in DEVIATIONS)


def seed_matrix(curves: dict):
    """(frames, values (seeds, frames)) on the frames every seed has (interpolated if they differ)."""
    grid = sorted(set.intersection(*(set(f.tolist()) for f, _ in curves.values())))
    if not grid:
        grid = sorted(set().union(*(f.tolist() for f, _ in curves.values())))
    grid = np.asarray(grid, float)
    return grid, np.stack([np.interp(grid, f, y) for f, y in curves.values()])


def aggregate(curves: dict):
    """Mean and std over seeds on the frames every seed has (interpolated if they differ)."""
    grid, ys = seed_matrix(curves)
    return grid, ys.mean(0), ys.std(0), len(curves)


def bootstrap_ci(ys, resamples: int = BOOTSTRAP_RESAMPLES, level: float = CI_LEVEL,
                 seed: int = BOOTSTRAP_SEED):
    """Percentile-bootstrap confidence interval of the mean over seeds (axis 0), per column:
    whole seeds are resampled with replacement, the same resamples for every column (a
    seed's curve stays one draw), from a fixed RNG seed so a figure redraws identically."""
    ys = np.asarray(ys, float)
    idx = np.random.default_rng(seed).integers(0, len(ys), (resamples, len(ys)))
    means = ys[idx].mean(1)
    tail = 100 * (1 - level) / 2
    return np.percentile(means, tail, axis=0), np.percentile(means, 100 - tail, axis=0)


def band(curves: dict):
    """(frames, mean, lo, hi, kind) of a curve: kind "ci" (bootstrap band) with
    MIN_SEEDS_FOR_CI or more seeds, else "std" (mean +- std)."""
    x, ys = seed_matrix(curves)
    mean = ys.mean(0)
    if len(ys) >= MIN_SEEDS_FOR_CI:
        return (x, mean, *bootstrap_ci(ys), "ci")
    return x, mean, mean - ys.std(0), mean + ys.std(0), "std"


def band_caption(kinds) -> str:
    """The legend's title: what the shaded bands are, for the kinds drawn ("ci", "std")."""
    ci = (f"shaded: bootstrap {CI_LEVEL:.0%} CI of the mean over seeds ({BOOTSTRAP_RESAMPLES} resamples), "
          f"thin lines: the seeds")
    std = "shaded: mean +- std over seeds"
    if "ci" in kinds and "std" in kinds:
        return f"{ci} (n >= {MIN_SEEDS_FOR_CI}); {std} (n < {MIN_SEEDS_FOR_CI})"
    return ci if "ci" in kinds else std


def legend_label(label: str, seeds: dict) -> str:
    """`label (n=k)` for the figure's one legend; where panels pool different numbers of
    seeds for the method, each panel's count: `label (n: trapezoid 1, x-shape 2)`."""
    counts = {task: n[label] for task, n in seeds.items() if label in n}
    if len(set(counts.values())) == 1:
        return f"{label} (n={next(iter(counts.values()))})"
    return f"{label} (n: " + ", ".join(f"{t.replace('_', '-')} {k}" for t, k in counts.items()) + ")"


def group_runs(run_dirs, metric: str = "eval_success"):
    """task -> label -> {seed: (frames, values)}, and label -> (method, deviates)."""
    groups = collections.defaultdict(dict)
    methods = {}
    for d in run_dirs:
        cfg, curves = load_run(d, metric)
        task = cfg["task"] + (" (force)" if cfg.get("force_penalty") else "")
        label = method_label(cfg)
        methods[label] = (cfg["method"], deviates(cfg))
        groups[task].setdefault(label, {}).update(curves)
    return groups, methods


def table(run_dirs, metric: str = "eval_success", at=None) -> str:
    """One markdown table per task: each eval point, per method the seeds' values
    (s0 / s1 / ...) and their mean +- population std, and for a method with
    MIN_SEEDS_FOR_CI or more seeds the bootstrap CI of the mean at points where that
    many have a value, as the plot draws them. With `at` (frames), one row per entry:
    each seed's first value at or after it (evals fall on chunk ends: 15K is 15.4K at
    2,560 frames a chunk), labelled with the eval frames taken; "-" where a seed has none."""
    groups, _ = group_runs(run_dirs, metric)
    out = []
    for task in sorted(groups):
        labels = sorted(l for l, c in groups[task].items() if c)
        ci = {l: len(groups[task][l]) >= MIN_SEEDS_FOR_CI for l in labels}
        out += [f"{task}:", "", "| frames | " + " | ".join(
            f"{l} ({'/'.join(f's{s}' for s in sorted(groups[task][l]))}) | mean +- std"
            + (f" | {CI_LEVEL:.0%} CI" if ci[l] else "") for l in labels) + " |",
                "|---:|" + "".join("---|---:|" + ("---:|" if ci[l] else "") for l in labels)]
        # label -> per seed {row: (eval frames, value)}
        by_seed = {l: [_rows(x, y, at) for _, (x, y) in sorted(groups[task][l].items())] for l in labels}
        rows = at if at is not None else sorted({r for l in labels for seed in by_seed[l] for r in seed})
        for r in rows:
            cells = []
            for l in labels:
                vals = [seed[r][1] if r in seed else None for seed in by_seed[l]]
                got = [v for v in vals if v is not None]
                cells.append(" / ".join("-" if v is None else f"{v:.2f}" for v in vals))
                cells.append("-" if not got else f"{np.mean(got):.2f} +- {np.std(got):.2f}"
                             + ("" if len(got) == len(vals) else f" (n={len(got)})"))
                if ci[l]:
                    lo, hi = bootstrap_ci(np.array(got)[:, None]) if len(got) >= MIN_SEEDS_FOR_CI else (None, None)
                    cells.append("-" if lo is None else f"[{lo[0]:.2f}, {hi[0]:.2f}]")
            if at is None:
                head = f"{r / 1e3:.1f}K"
            else:
                taken = sorted({seed[r][0] for l in labels for seed in by_seed[l] if r in seed})
                head = f"{r / 1e3:g}K (" + (", ".join(f"{t / 1e3:.1f}K" for t in taken) or "none") + ")"
            out.append(f"| {head} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def _rows(frames, values, at) -> dict:
    """One seed's table rows, {row: (eval frames, value)}: every eval, or per entry of
    `at` the first value at or after it (none after the seed's last)."""
    if at is None:
        return {f: (f, v) for f, v in zip(frames.tolist(), values.tolist())}
    idx = {a: int(np.searchsorted(frames, a)) for a in at}
    return {a: (float(frames[i]), float(values[i])) for a, i in idx.items() if i < len(frames)}


def line_styles(methods: dict) -> dict:
    """label -> line style: a method's paper config solid, its deviations dashed, then
    dotted and dash-dot when one method has several (the colour names the method)."""
    styles, taken = {}, collections.defaultdict(list)
    for label, (method, dev) in sorted(methods.items(), key=lambda kv: (kv[1][1], kv[0])):
        free = [s for s in (["--", ":", "-."] if dev else ["-", "--", ":", "-."]) if s not in taken[method]]
        styles[label] = free[0] if free else "-."
        taken[method].append(styles[label])
    return styles


def plot(run_dirs, out: str, title: str | None = None, metric: str = "eval_success") -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups, methods = group_runs(run_dirs, metric)     # task -> label -> {seed: curve}
    if not any(c for g in groups.values() for c in g.values()):
        raise RunError(f"no {metric} values in {', '.join(run_dirs)} (no evaluation logged yet)")
    tasks = sorted(groups)
    cols = min(5, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    longest = max(len(l) + len(" (n=10)") for g in groups.values() for l in g)
    caption = band_caption({"ci" if len(c) >= MIN_SEEDS_FOR_CI else "std" for g in groups.values()
                            for c in g.values() if c})
    width = max(3.2 * cols, longest / 12, len(title or "") / 10, len(caption) / 16)  # legend, its title
    fig, axes = plt.subplots(rows, cols, figsize=(width, 2.6 * rows), squeeze=False)
    styles = line_styles(methods)
    k = 100 if metric == "eval_success" else 1
    for ax, task in zip(axes.flat, tasks):
        fmax = 0.0
        for label, curves in sorted(groups[task].items()):
            if not curves:
                continue
            x, mean, lo, hi, kind = band(curves)
            method, _ = methods[label]
            c = COLORS.get(method)
            if metric == "eval_success":
                lo, hi = np.clip(lo, 0, 1), np.clip(hi, 0, 1)
            if kind == "ci":                           # each seed, thin, under the band
                for f, y in curves.values():
                    ax.plot(f / 1e3, k * y, color=c, lw=0.6, alpha=0.45, ls=styles[label], zorder=1.5)
            ax.plot(x / 1e3, k * mean, color=c, label=f"{label} (n={len(curves)})", lw=1.6, ls=styles[label],
                    zorder=3)
            ax.fill_between(x / 1e3, k * lo, k * hi, color=c, alpha=0.2, lw=0, zorder=2)
            fmax = max(fmax, x.max())
        if fmax:
            ax.axvline(mid_training(fmax) / 1e3, color="gray", ls="--", lw=1)
        ax.set_title(task.replace("_", "-"))
        if metric == "eval_success":
            ax.set_ylim(-2, 102)
        ax.set_xlabel("frames (x1e3)")
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel(METRICS.get(metric, metric))
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    legend = {}                                        # every method of every panel, once
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(lab.rsplit(" (n=", 1)[0], h)
    seeds = {task: {label: len(c) for label, c in groups[task].items() if c} for task in tasks}
    handles, labels = list(legend.values()), [legend_label(lab, seeds) for lab in legend]
    per_row = int(14 * fig.get_figwidth()) // (max(map(len, labels)) + 6)   # ~14 small chars per inch
    ncol = max(1, min(len(labels), cols, per_row))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    # below the panels, hanging off the figure's bottom edge; bbox_inches="tight" takes it in
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=ncol, frameon=False,
               fontsize="small", title=caption, title_fontsize="x-small")
    fig.savefig(out, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return out


# metrics.jsonl's keys that place a line, not measure anything
POSITION_KEYS = ("frames", "env_frames", "seed", "chunk")


def metric_keys(lines) -> set:
    """The numeric keys that metrics lines hold, bar their position: what --metric can name
    (the evals' `eval_*`, the learner's `critic_loss`, `critic_q`, ...)."""
    return {k for x in lines for k, v in x.items()
            if k not in POSITION_KEYS and isinstance(v, (int, float)) and not isinstance(v, bool)}


def parse_at(text: str) -> list[float]:
    """--at's frame counts, comma-separated, non-negative and increasing."""
    try:
        at = [float(t) for t in text.split(",")]
    except ValueError:
        at = None
    if not at or any(not math.isfinite(a) or a < 0 for a in at) or at != sorted(set(at)):
        raise validate.UsageError(f"--at={text}: use increasing non-negative frame counts, "
                                  f"comma-separated (e.g. 15000,30000,45000,60000)")
    return at


def main(argv=None):
    p = validate.Parser(prog="python -m experiments.plot", description=__doc__.split("\n")[0])
    p.add_argument("run_dirs", nargs="+", help="experiments.run directories")
    p.add_argument("--out", default="success_curves.png", help="output image [default: success_curves.png]")
    p.add_argument("--title", default=None, help="figure title [default: none]")
    p.add_argument("--metric", default="eval_success",
                   help="curve to draw: eval_success, eval_return or any numeric key the runs log "
                        "(eval_max_stage, eval_action_sat_3, critic_loss, ...) [default: eval_success]")
    validate.bool_flag(p, "table", help="print the curves' numbers as markdown tables instead of drawing them")
    p.add_argument("--at", default=None, metavar="F1,F2,...",
                   help="with --table, one row per frame count: each seed's first value at or after it "
                        "[default: every logged value]")
    args = p.parse_args(argv)
    at = parse_at(args.at) if args.at is not None else None
    if at is not None and not args.table:
        raise validate.UsageError(f"--at={args.at} needs --table (the plot draws every eval)")
    for d in args.run_dirs:
        if not os.path.isfile(os.path.join(d, "metrics.jsonl")):
            raise validate.UsageError(f"{d} is not a run directory (no metrics.jsonl)")
    if not args.table:
        validate.writable_file("out", args.out)
        ext = os.path.splitext(args.out)[1].lstrip(".").lower()
        if ext not in IMAGE_FORMATS:
            raise validate.UsageError(f"--out={args.out}: unknown image format {ext!r}; allowed: "
                                      f"{', '.join(IMAGE_FORMATS)}")
    try:
        logged = set()
        for d in args.run_dirs:          # every run readable before anything is drawn
            read_config(d)
            logged |= metric_keys(read_metrics(os.path.join(d, "metrics.jsonl"), warn=lambda _: None))
        if args.metric not in logged | set(METRICS):
            raise validate.UsageError(f"--metric={args.metric!r}: not a key these runs log; allowed: "
                                      f"{', '.join(sorted(logged | set(METRICS)))}")
        print(table(args.run_dirs, args.metric, at) if args.table
              else plot(args.run_dirs, args.out, args.title, args.metric))
    except RunError as e:
        raise validate.UsageError(str(e)) from None


if __name__ == "__main__":
    main()
