"""Paper-style SORS figure and results table from training run directories.

Usage::

    python -m torchrl_sors.plot RUN_DIR_OR_PARENT... [--out outputs/plots/sors_figure.png] [--table PATH.md]
                                [--ema 0.9] [--steps 20000,50000,70000,100000] [--nearest-before]
                                [--split-settings] [--reference benchmarks/results/untrained_returns.csv]
                                [--paper] [--details]

Every directory below the given paths that holds ``config.yaml`` (with ``env.name`` and ``seed``) and
``logs/scalars/eval/true_return.csv`` (``step,value`` lines, no header) is one run. The figure and its table
go to ``outputs/plots/sors_figure.png`` and ``.md`` below the current directory (git ignores ``outputs/``)
unless ``--out`` and ``--table`` say otherwise; the paths written are printed. A duplicated step keeps its
last value. A run's method is its :func:`~torchrl_sors.config.run_label` (``sors``, ``sac``, ``sac_dense``, or
``SOURCE_AGENT`` such as ``rrd_sac``). The runs of one (env, method) line must differ only in their seed
(:func:`check_groups`): two runs of one seed, or runs whose configs (read with
:func:`~torchrl_sors.saved_config.load_saved`) differ in any key but ``IGNORED`` (the seed, resume, logging,
threads, checkpointing and the implementation-only keys), are refused naming the runs and keys, or, with
``--split-settings``, drawn as one line per setting, labelled by the differing keys (``SORS [total_steps=1500]``).

The figure has one panel per env and one line per method: the mean over seeds with a +- std band (population
std, ``ddof=0``). Curves are drawn only at the steps evaluated by *every* seed of an (env, method) group (the
intersection of their steps), so a group stops at its shortest seed. ``--ema ALPHA`` smooths each seed's curve
first (``s_0 = x_0``, ``s_t = ALPHA * s_{t-1} + (1 - ALPHA) * x_t``). The markdown table (also printed) gives
the unsmoothed mean +- std (n seeds) at each ``--steps`` value, by default at each group's last shared step.
A ``--steps`` value that some run did not evaluate is refused, naming the run and its nearest evaluated steps;
``--nearest-before`` takes each seed's last evaluation at or before it instead and the column header names the
steps used (``25k (eval at 20k)``). Every table has a first column "untrained (step 0)": the evaluation every
run makes before its first update. ``--reference CSV`` (``env,policy,seed,episode,return,length``, as
``benchmarks/untrained.py`` writes) adds a row per policy, first in each env of the CSV (``zero action``): per
seed the mean over its episodes, then mean +- std over seeds, in the "untrained" column. A line under each
table says how it was made (steps, statistic, evaluation episodes per point from the runs' ``eval_episodes``).
``--paper`` adds a second table: SORS and SAC (delayed, dense) beside the paper's values, with the ratio SORS /
SAC-delayed. ``--details`` adds each seed's value at ``--steps`` and, per run that learned a reward (SORS or RRD),
its diagnostics over the run (pair accuracy, SORS only; Kendall tau; the learned reward's scale) and its wall time,
read from the same ``logs/scalars``; it also prints (not into the table file) per run the commit(s) and CPU(s) it ran
on and how each start stopped, read from ``provenance.jsonl`` ("MIXED: 2 commits" where a resumed run changed code
or machine; see docs/run_directory.md, "Provenance").
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from torchrl_sors.runs import (  # noqa: F401  (re-exported: plot is where users and tests import them from)
    CSV,
    IGNORED,
    LABELS,
    Reference,
    Run,
    _groups,
    _label,
    _values_at,
    aggregate,
    check_groups,
    load_reference,
    load_runs,
)
from torchrl_sors.tables import UNTRAINED, comparison, diagnostics, per_seed, provenance, table  # noqa: F401

__all__ = [
    "Run", "Reference", "IGNORED", "load_runs", "check_groups", "load_reference", "aggregate", "table", "comparison",
    "per_seed", "diagnostics", "provenance", "line_colors", "plot", "main",
]  # fmt: skip

OUT = Path("outputs", "plots", "sors_figure.png")  # the default --out: git ignores outputs/
COLORS = {
    "sors": "tab:red",
    "sac": "tab:blue",
    "sac_dense": "tab:green",
    "rrd_sac": "tab:purple",
    "ircr_sac": "tab:orange",
    "sors_td3": "tab:brown",
    "delayed_td3": "tab:gray",
}
SPARE_COLORS = ("tab:pink", "tab:olive", "tab:cyan", "black", "gold", "navy", "lime", "maroon")


def line_colors(methods) -> dict[str, str]:
    """One colour per method: ``COLORS`` for the known ones, then ``SPARE_COLORS`` in sorted order."""
    methods = set(methods)
    others = sorted(m for m in methods if m not in COLORS)
    spare = {m: SPARE_COLORS[i % len(SPARE_COLORS)] for i, m in enumerate(others)}
    return {m: COLORS.get(m) or spare[m] for m in methods}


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
        label = _label(method)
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


def generated_header(module: str, argv: list[str]) -> str:
    """The first line of a file that ``python -m MODULE ARGV`` wrote: the command that makes it again
    (``benchmarks/check_results.py`` reruns it and compares).

    Examples:
        >>> generated_header("torchrl_sors.plot", ["runs", "--steps", "100000"])
        '<!-- generated: python -m torchrl_sors.plot runs --steps 100000 -->\\n'
    """
    return f"<!-- generated: python -m {module} {shlex.join(argv)} -->\n"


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
    parser.add_argument(
        "--nearest-before",
        action="store_true",
        help="a --steps value that some run did not evaluate takes each seed's last evaluation at or before it "
        "(the column header names the steps used) instead of being refused",
    )
    parser.add_argument(
        "--split-settings",
        action="store_true",
        help="runs of one (env, method) whose configs differ in more than the seed: one line per setting, "
        "labelled by the differing keys, instead of being refused",
    )
    parser.add_argument(
        "--reference",
        type=Path,
        action="append",
        metavar="CSV",
        help="a fixed policy's returns (env,policy,seed,episode,return,length; benchmarks/untrained.py): "
        "a row per policy in the tables of its envs (repeatable)",
    )
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    args = parser.parse_args(argv)
    for flag in ("paper", "details"):
        if getattr(args, flag) and not args.steps:
            parser.error(f"--{flag} needs --steps (the steps of our columns)")
    missing = [str(p) for p in [*args.paths, *(args.reference or ())] if not Path(p).exists()]
    if missing:
        parser.error(f"no such path: {', '.join(missing)}")
    try:
        runs = load_runs(args.paths)
    except ValueError as err:
        parser.error(str(err))
    if not runs:
        parser.error(f"no run directories (config.yaml + {CSV}) with evaluations under: {', '.join(args.paths)}")
    try:  # every refusal before anything is written
        runs = check_groups(runs, split=args.split_settings)
        options = {"nearest_before": args.nearest_before, "reference": load_reference(args.reference)}
        text = table(runs, args.steps, **options)
        if args.paper:
            text += "\n" + comparison(runs, args.steps, **options)
        if args.details:
            text += "\n" + per_seed(runs, args.steps, **options) + "\n" + diagnostics(runs)
    except ValueError as err:
        parser.error(str(err))
    table_path = args.table or args.out.with_suffix(".md")
    table_path.parent.mkdir(parents=True, exist_ok=True)
    table_path.write_text(generated_header("torchrl_sors.plot", argv) + text)  # the file says how it was made
    print(text, end="")
    if args.details:  # printed only: the table file keeps the results
        print("\n" + provenance(runs), end="")
    print(f"wrote {plot(runs, args.out, ema=args.ema)} and {table_path} ({len(runs)} runs)")


if __name__ == "__main__":
    main()
