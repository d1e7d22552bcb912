"""Paper-style SORS figure and results table from training run directories.

Usage::

    python -m torchrl_sors.plot RUN_DIR_OR_PARENT... [--out outputs/plots/sors_figure.png] [--table PATH.md]
                                [--ema 0.9] [--steps 25000,50000,75000,100000] [--paper] [--details]

Every directory below the given paths that holds ``config.yaml`` (with ``env.name`` and ``seed``) and
``logs/scalars/eval/true_return.csv`` (``step,value`` lines, no header) is one run. The figure and its table
go to ``outputs/plots/sors_figure.png`` and ``.md`` below the current directory (git ignores ``outputs/``)
unless ``--out`` and ``--table`` say otherwise; the paths written are printed. A duplicated step keeps its
last value. A run's method is its :func:`~torchrl_sors.config.run_label` (``sors``, ``sac``, ``sac_dense``, or
``SOURCE_AGENT`` such as ``rrd_sac``). The figure has one panel per env and one line per method: the mean over
seeds with a +- std band (population std, ``ddof=0``). Curves are drawn only at the steps evaluated by *every* seed
of an (env, method) group (the intersection of their steps), so a group stops at its shortest seed. ``--ema ALPHA``
smooths each seed's curve first (``s_0 = x_0``, ``s_t = ALPHA * s_{t-1} + (1 - ALPHA) * x_t``). The markdown table
(also printed) gives the unsmoothed mean +- std (n seeds) at each ``--steps`` value, using each seed's last
evaluation at or before that step ("n/a" if some seed has none); by default, at each group's last shared step.
``--paper`` adds a second table: SORS and SAC (delayed, dense) beside the paper's values, with the ratio SORS /
SAC-delayed. ``--details`` adds each seed's value at ``--steps`` and, per run that learned a reward (SORS or RRD),
its diagnostics over the run (pair accuracy, SORS only; Kendall tau; the learned reward's scale) and its wall time,
read from the same ``logs/scalars``; it also prints (not into the table file) per run the commit(s) and CPU(s) it ran
on and how each start stopped, read from ``provenance.jsonl`` ("MIXED: 2 commits" where a resumed run changed code
or machine; see docs/run_directory.md, "Provenance").
"""

from __future__ import annotations

import argparse
import warnings
from collections import defaultdict
from dataclasses import dataclass
from functools import reduce
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from torchrl_sors.config import run_label
from torchrl_sors.paper_results import PAPER
from torchrl_sors.trainer.provenance import describe, read_provenance

__all__ = [
    "Run", "load_runs", "aggregate", "table", "comparison", "per_seed", "diagnostics", "provenance", "line_colors",
    "plot", "main",
]  # fmt: skip

CSV = Path("logs", "scalars", "eval", "true_return.csv")
OUT = Path("outputs", "plots", "sors_figure.png")  # the default --out: git ignores outputs/
LABELS = {
    "sors": "SORS",
    "sac": "SAC (delayed reward)",
    "sac_dense": "SAC (dense reward)",
    "rrd_sac": "RRD + SAC",
    "ircr_sac": "IRCR + SAC",
    "sors_td3": "SORS + TD3",
    "delayed_td3": "TD3 (delayed reward)",
}
COLORS = {
    "sors": "tab:red",
    "sac": "tab:blue",
    "sac_dense": "tab:green",
    "rrd_sac": "tab:purple",
    "ircr_sac": "tab:orange",
    "sors_td3": "tab:brown",
    "delayed_td3": "tab:gray",
}
#: Colours for lines of other names (e.g. a sweep's ``sors_k100``), none of them one of ``COLORS``.
SPARE_COLORS = ("tab:pink", "tab:olive", "tab:cyan", "black", "gold", "navy", "lime", "maroon")


def line_colors(methods) -> dict[str, str]:
    """One colour per method: ``COLORS`` for the known ones, then ``SPARE_COLORS`` in sorted order."""
    methods = set(methods)
    others = sorted(m for m in methods if m not in COLORS)
    spare = {m: SPARE_COLORS[i % len(SPARE_COLORS)] for i, m in enumerate(others)}
    return {m: COLORS.get(m) or spare[m] for m in methods}


@dataclass
class Run:
    """One training run: its evaluation curve (true return against env steps) and where it came from."""

    env: str
    method: str
    seed: int
    steps: np.ndarray
    returns: np.ndarray
    path: Path


def _read_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    values = {}  # step -> value; a repeated step (resumed run) keeps its last value
    for line in path.read_text().splitlines():
        try:
            step, value = line.split(",")
            values[int(float(step))] = float(value)
        except ValueError:  # blank, header-like or half-written line
            continue
    steps = np.array(sorted(values), dtype=np.int64)
    return steps, np.array([values[s] for s in steps.tolist()], dtype=np.float64)


def load_runs(paths) -> list[Run]:
    """Finds and loads every run directory at or below ``paths`` (runs without any evaluation are skipped;
    a run whose last evaluation is short of its ``total_steps`` is loaded with a warning)."""
    dirs = set()
    for root in map(Path, paths):
        dirs.update(c.parent.resolve() for c in [root / "config.yaml", *root.rglob("config.yaml")] if c.is_file())
    runs = []
    for d in sorted(d for d in dirs if (d / CSV).is_file()):
        cfg = OmegaConf.load(d / "config.yaml")
        meta = {key: OmegaConf.select(cfg, key) for key in ("env.name", "seed")}
        if None in meta.values():
            raise ValueError(f"{d / 'config.yaml'} lacks one of env.name, seed: {meta}")
        meta["method"] = run_label(cfg)  # the shorthand (sors, sac, sac_dense) or SOURCE_AGENT
        subset = OmegaConf.select(cfg, "reward.steps_per_episode", default=None)
        if subset is not None:  # returns from K random steps: a line of its own (sors_k100)
            meta["method"] += f"_k{subset}"
        steps, returns = _read_csv(d / CSV)
        if len(steps) == 0:
            warnings.warn(f"skipping {d}: no evaluations in {CSV} yet", stacklevel=2)
            continue
        total = OmegaConf.select(cfg, "total_steps", default=None)
        if total is not None and steps[-1] < total:  # e.g. a sweep stopped mid-run: say so, tables still read it
            warnings.warn(
                f"{d} is unfinished: its last evaluation is at step {steps[-1]} of total_steps={total}; "
                "a table at a later step reads that evaluation",
                stacklevel=2,
            )
        runs.append(Run(str(meta["env.name"]), str(meta["method"]), int(meta["seed"]), steps, returns, d))
    return runs


def _ema(x: np.ndarray, alpha: float) -> np.ndarray:
    out = np.array(x, dtype=np.float64)
    for t in range(1, len(out)):
        out[t] = alpha * out[t - 1] + (1 - alpha) * out[t]
    return out


def _order(key):
    env, method = key
    return env, list(LABELS).index(method) if method in LABELS else len(LABELS), method


def _groups(runs) -> dict:
    groups = defaultdict(list)
    for run in runs:
        groups[run.env, run.method].append(run)
    return {key: groups[key] for key in sorted(groups, key=_order)}


def aggregate(runs, ema: float = 0.0) -> dict:
    """Maps (env, method) to (steps, mean, std, n seeds) over the steps that all of the group's seeds evaluated."""
    result = {}
    for key, group in _groups(runs).items():
        shared = reduce(np.intersect1d, [r.steps for r in group])
        curves = np.stack([_ema(r.returns, ema)[np.isin(r.steps, shared)] for r in group])
        result[key] = (shared, curves.mean(0), curves.std(0), len(group))
    return result


def table(runs, steps=None) -> str:
    """Markdown table of the true return, mean +- std (n seeds), per (env, method) at ``steps``.

    Each seed contributes its last evaluation at or before a step; a cell is "n/a" if some seed has none.
    With ``steps=None``, there is one column: each group's last shared step (see :func:`aggregate`).
    """
    agg = aggregate(runs)
    header = [str(s) for s in steps] if steps else ["last shared step"]
    lines = ["| env | method | " + " | ".join(header) + " |", "|---|---|" + "---|" * len(header)]
    for (env, method), group in _groups(runs).items():
        cells = []
        shared = agg[env, method][0]
        for step in steps or [shared[-1] if len(shared) else None]:  # None: the seeds share no step
            vals = None if step is None else _values_at(group, step)
            if vals is None:
                cells.append("n/a")
                continue
            cells.append(f"{vals.mean():.1f} ± {vals.std():.1f} (n={len(vals)})" + ("" if steps else f" @ {step}"))
        lines.append(f"| {env} | {LABELS.get(method, method)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _values_at(group, step) -> np.ndarray | None:
    """Each seed's last evaluation at or before ``step`` (None if some seed has none)."""
    idx = [_index_at(r, step) for r in group]
    return None if min(idx) < 0 else np.array([r.returns[i] for r, i in zip(group, idx)])


def _index_at(run: Run, step: int) -> int:
    """The index of the run's last evaluation at or before ``step`` (-1 if none)."""
    return int(np.searchsorted(run.steps, step, side="right")) - 1


def comparison(runs, steps) -> str:
    """Markdown table of the paper's three lines (SORS, SAC on the delayed and on the dense reward)
    beside the paper's values (:data:`~torchrl_sors.paper_results.PAPER`), per env, with the ratio
    SORS / SAC-delayed of the means, ours at each of ``steps`` and the paper's at its steps up to
    the last of ``steps``. Cells as in :func:`table`; a ratio is "n/a" where a mean is missing or
    not positive."""
    groups = _groups(runs)
    envs = sorted({env for env, method in groups if method in ("sors", "sac", "sac_dense")})
    paper_steps = sorted({s for (env, _), v in PAPER.items() if env in envs for s in v if s <= max(steps)})
    header = [str(s) for s in steps] + [f"paper {s // 1000}k" for s in paper_steps]
    lines = ["| env | line | " + " | ".join(header) + " |", "|---|---|" + "---|" * len(header)]

    def ratio(a, b):
        return f"{a / b:.2f}x" if a is not None and b is not None and a > 0 and b > 0 else "n/a"

    for env in envs:
        means = {}
        for method in ("sors", "sac", "sac_dense"):
            group = groups.get((env, method))
            if group is None:
                continue
            cells = []
            for step in steps:
                vals = _values_at(group, step)
                means[method, step] = None if vals is None else vals.mean()
                cells.append("n/a" if vals is None else f"{vals.mean():.1f} ± {vals.std():.1f} (n={len(vals)})")
            paper = PAPER.get((env, method), {})
            cells += [f"{paper[s]:g}" if s in paper else "n/a" for s in paper_steps]
            lines.append(f"| {env} | {LABELS[method]} | " + " | ".join(cells) + " |")
        if ("sors", steps[0]) in means and ("sac", steps[0]) in means:
            cells = [ratio(means["sors", s], means["sac", s]) for s in steps]
            cells += [
                ratio(PAPER.get((env, "sors"), {}).get(s), PAPER.get((env, "sac"), {}).get(s)) for s in paper_steps
            ]
            lines.append(f"| {env} | SORS / SAC (delayed) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def per_seed(runs, steps) -> str:
    """Markdown table of every seed's true return (its last evaluation at or before each of ``steps``,
    "n/a" if none), per (env, method), seeds in ascending order: ``a / b / c``."""
    lines = ["| env | method | seeds | " + " | ".join(map(str, steps)) + " |", "|---|---|---|" + "---|" * len(steps)]
    for (env, method), group in _groups(runs).items():
        group = sorted(group, key=lambda r: r.seed)
        cells = []
        for step in steps:
            idx = [_index_at(r, step) for r in group]
            cells.append(" / ".join("n/a" if i < 0 else f"{r.returns[i]:.0f}" for r, i in zip(group, idx)))
        seeds = " / ".join(str(r.seed) for r in group)
        lines.append(f"| {env} | {LABELS.get(method, method)} | {seeds} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _scalar(run: Run, name: str) -> np.ndarray:
    """The values of ``logs/scalars/<name>.csv`` of ``run`` in step order (empty if it has none)."""
    path = run.path / "logs" / "scalars" / f"{name}.csv"
    return _read_csv(path)[1] if path.is_file() else np.empty(0)


def diagnostics(runs) -> str:
    """Markdown table, one row per run: its wall time (``time/wall``, minutes), the pair accuracy
    (each reward round's mean over its pairs) averaged over the run and its minimum, the Kendall tau
    of learned against true episode returns (median and minimum over the run) and the learned
    reward's per-step mean and std at the last log. A cell is "-" where the run logged no such
    quantity: runs without a learned reward (SAC, IRCR) have none, RRD runs have no pair accuracy
    (RRD learns from single episodes, not pairs) but do log Kendall tau and the learned scale."""
    lines = [
        "| env | method | seed | wall (min) | pair accuracy, mean (min) | Kendall tau, median (min) "
        "| learned reward mean / std, last |",
        "|---|---|---|---|---|---|---|",
    ]
    for (env, method), group in _groups(runs).items():
        for run in sorted(group, key=lambda r: r.seed):
            wall, acc, tau, mean, std = (
                _scalar(run, name)
                for name in (
                    "time/wall",
                    "reward/accuracy",
                    "reward/kendall_tau",
                    "reward/learned_mean",
                    "reward/learned_std",
                )
            )
            cells = [
                f"{wall[-1] / 60:.1f}" if len(wall) else "n/a",
                f"{acc.mean():.3f} ({acc.min():.3f})" if len(acc) else "-",
                f"{np.median(tau):.3f} ({tau.min():.3f})" if len(tau) else "-",
                f"{mean[-1]:.3f} / {std[-1]:.3f}" if len(mean) and len(std) else "-",
            ]
            lines.append(f"| {env} | {LABELS.get(method, method)} | {run.seed} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def provenance(runs) -> str:
    """Markdown table, one row per run: the commit(s) and CPU(s) it ran on and each start's end, from its
    ``provenance.jsonl`` (:func:`~torchrl_sors.trainer.provenance.describe`; "MIXED: N commits" / "MIXED: N CPUs"
    where one run has several, "no provenance record ..." for a run made before the file existed)."""
    lines = ["| env | method | seed | commit | CPU | starts |", "|---|---|---|---|---|---|"]
    for (env, method), group in _groups(runs).items():
        for run in sorted(group, key=lambda r: r.seed):
            cells = describe(read_provenance(run.path))
            row = [env, LABELS.get(method, method), str(run.seed), cells["commit"], cells["cpu"], cells["starts"]]
            lines.append("| " + " | ".join(c.replace("|", "/") for c in row) + " |")
    return "\n".join(lines) + "\n"


def plot(runs, out, *, ema: float = 0.0) -> Path:
    """Draws one panel per env (mean +- std over seeds per method) and saves it to ``out`` with the Agg backend."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    agg = aggregate(runs, ema)
    envs = sorted({env for env, _ in agg})
    fig = Figure(figsize=(4.5 * len(envs), 3.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(envs), squeeze=False)[0]
    handles = {}
    colors = line_colors(method for _, method in agg)
    for (env, method), (steps, mean, std, _n) in agg.items():
        ax = axes[envs.index(env)]
        label = LABELS.get(method, method)
        (line,) = ax.plot(steps, mean, color=colors[method], marker="o" if len(steps) == 1 else None)
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2, linewidth=0)
        handles.setdefault(label, line)
    for env, ax in zip(envs, axes):
        ax.set(title=env, xlabel="env steps")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("true eval return" + (f" (EMA {ema:g})" if ema else ""))
    ncol = min(len(handles), max(1, 2 * len(envs)))  # a single panel is too narrow for three labels
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=ncol, frameon=False)
    fig.tight_layout(rect=(0, 0.08 * -(-len(handles) // ncol), 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=150, bbox_inches="tight")
    return out


def _ema_arg(text: str) -> float:
    try:
        alpha = float(text)
    except ValueError:
        alpha = float("nan")
    if not 0 <= alpha < 1:
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: need a number with 0 <= ALPHA < 1")
    return alpha


def _steps_arg(text: str) -> list[int]:
    try:
        steps = [int(s) for s in text.split(",")]
    except ValueError:
        steps = []
    if not steps or min(steps) < 0:
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: need comma-separated non-negative integers")
    return steps


def main(argv=None) -> None:
    """Command-line entry point: ``python -m torchrl_sors.plot RUN_DIR... [options]`` (see the module docstring)."""
    parser = argparse.ArgumentParser(prog="python -m torchrl_sors.plot", description=(__doc__ or "").split("\n")[0])
    parser.add_argument("paths", nargs="+", help="run directories or any directories above them")
    parser.add_argument(
        "--out", type=Path, default=OUT, help=f"PNG to write (default: {OUT}, below the current directory)"
    )
    parser.add_argument("--table", type=Path, help="markdown table to write (default: --out with .md)")
    parser.add_argument("--ema", type=_ema_arg, default=0.0, help="EMA smoothing factor in [0, 1) (default 0)")
    parser.add_argument("--steps", type=_steps_arg, help="comma-separated table steps (default: last shared step)")
    parser.add_argument(
        "--paper", action="store_true", help="also the comparison with the paper's values (needs --steps)"
    )
    parser.add_argument(
        "--details",
        action="store_true",
        help="also each seed's values, the reward diagnostics and provenance (needs --steps)",
    )
    args = parser.parse_args(argv)
    for flag in ("paper", "details"):
        if getattr(args, flag) and not args.steps:
            parser.error(f"--{flag} needs --steps (the steps of our columns)")
    missing = [p for p in args.paths if not Path(p).exists()]
    if missing:
        parser.error(f"no such path: {', '.join(missing)}")
    try:
        runs = load_runs(args.paths)
    except ValueError as err:
        parser.error(str(err))
    if not runs:
        parser.error(f"no run directories (config.yaml + {CSV}) with evaluations under: {', '.join(args.paths)}")
    text = table(runs, args.steps)
    if args.paper:
        text += "\n" + comparison(runs, args.steps)
    if args.details:
        text += "\n" + per_seed(runs, args.steps) + "\n" + diagnostics(runs)
    table_path = args.table or args.out.with_suffix(".md")
    table_path.parent.mkdir(parents=True, exist_ok=True)
    table_path.write_text(text)
    print(text, end="")
    if args.details:  # printed only: the table file keeps the results
        print("\n" + provenance(runs), end="")
    print(f"wrote {plot(runs, args.out, ema=args.ema)} and {table_path} ({len(runs)} runs)")


if __name__ == "__main__":
    main()
