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
import csv
import dataclasses
import shlex
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from functools import reduce
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from torchrl_sors.config import run_label
from torchrl_sors.paper_results import PAPER
from torchrl_sors.saved_config import load_saved
from torchrl_sors.trainer.provenance import describe, read_provenance

__all__ = [
    "Run", "Reference", "IGNORED", "load_runs", "check_groups", "load_reference", "aggregate", "table", "comparison",
    "per_seed", "diagnostics", "provenance", "line_colors", "plot", "main",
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
UNTRAINED = "untrained (step 0)"  # the first column of every table: each run's evaluation before any update

#: Config keys that runs of one line may differ in (with every key below them): the seed; bookkeeping
#: (``resume`` is where a run was continued from, ``logger.*`` what it logged to, ``checkpoint_interval``
#: how often it saved: none changes the updates); the thread count; the implementation-only keys, which
#: choose how the same updates are computed, not what is learned (``sac.impl``/``td3.impl``: compiled or
#: TorchRL's loss, the same losses to float summation order; ``collection``: lean or TorchRL's collector of
#: the same env steps; ``reward.kernel``/``reward.precision``: how the reward net's SGD step runs, bf16 or
#: fp32 products; ``reward.concurrent``: reward rounds on a thread, as the resume rules treat them); and
#: ``algo``, ``reward.source``, ``agent.name``, which the line's method already fixes (an old config without
#: ``reward.source`` names the same pair). Everything else counts: ``total_steps`` (another budget is another
#: line), ``eval_episodes`` (another measurement), ``reward.steps_per_episode`` (another estimator), ...
IGNORED = (
    "seed", "resume", "logger", "num_threads", "checkpoint_interval",
    "sac.impl", "td3.impl", "collection", "reward.kernel", "reward.precision", "reward.concurrent",
    "algo", "reward.source", "agent.name",
)  # fmt: skip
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
    #: its config flattened (``"reward.num_pairs": 10``), as this version names the keys, less ``IGNORED``
    settings: dict = field(default_factory=dict, repr=False)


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


def _ignored(key: str) -> bool:
    return any(key == k or key.startswith(k + ".") for k in IGNORED)


def _flatten(node, prefix: str = "") -> dict:
    out = {}
    for key, value in node.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = tuple(value) if isinstance(value, list) else value
    return out


def _settings(path: Path) -> dict:
    """The run's config, flattened, as :func:`~torchrl_sors.saved_config.load_saved` reads it into this
    version's names (old layouts compare in today's names; a removed option's note is about how, not what),
    less the ``IGNORED`` keys."""
    try:
        cfg, _notes = load_saved(path)
    except Exception as err:  # noqa: BLE001 - a config this schema cannot read: compared as saved
        warnings.warn(f"{path}: not readable into this version's config ({err}); compared as saved", stacklevel=3)
        cfg = OmegaConf.load(path)
    flat = _flatten(OmegaConf.to_container(cfg, resolve=False, throw_on_missing=False, enum_to_str=True))
    return {key: value for key, value in flat.items() if not _ignored(key)}


def load_runs(paths) -> list[Run]:
    """Finds and loads every run directory at or below ``paths`` (runs without any evaluation are skipped;
    a run whose last evaluation is short of its ``total_steps`` is loaded with a warning). Loading checks
    nothing across runs: :func:`check_groups` does."""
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
        if subset is not None:  # returns from K steps: a line of its own (sors_k100; stratified sors_s100, +c)
            stratified = OmegaConf.select(cfg, "reward.subset_draw", default="uniform") == "stratified"
            common = "c" if OmegaConf.select(cfg, "reward.common_offsets", default=False) else ""
            meta["method"] += f"_s{subset}{common}" if stratified else f"_k{subset}"
        steps, returns = _read_csv(d / CSV)
        if len(steps) == 0:
            warnings.warn(f"skipping {d}: no evaluations in {CSV} yet", stacklevel=2)
            continue
        total = OmegaConf.select(cfg, "total_steps", default=None)
        if total is not None and steps[-1] < total:  # e.g. a sweep stopped mid-run: say so, tables still read it
            warnings.warn(
                f"{d} is unfinished: its last evaluation is at step {steps[-1]} of total_steps={total}; "
                "a table at a later step refuses it (--nearest-before reads that evaluation)",
                stacklevel=2,
            )
        settings = _settings(d / "config.yaml")
        runs.append(Run(str(meta["env.name"]), str(meta["method"]), int(meta["seed"]), steps, returns, d, settings))
    return runs


def _label(method: str) -> str:
    """The line's name: ``LABELS`` of the method, and a split line's settings (``sors [total_steps=1500]``)."""
    base, sep, variant = method.partition(" [")
    return LABELS.get(base, base) + (f" [{variant}" if sep else "")


def _name(run: Run) -> str:
    """The run directory, relative to the current directory where it is below it."""
    try:
        return str(run.path.relative_to(Path.cwd()))
    except ValueError:
        return str(run.path)


_UNSET = "(unset)"


def check_groups(runs, *, split: bool = False) -> list[Run]:
    """``runs``, checked that the runs of each (env, method) line differ only in their seed.

    Runs whose settings (:attr:`Run.settings`: every config key but ``IGNORED``) differ are refused with a
    ``ValueError`` naming the runs and the differing keys; with ``split=True`` they become one line per
    setting instead, the method suffixed by the differing keys (``sors [total_steps=1500]``). Two runs of
    one line with the same seed are refused either way (a line averages one run per seed)."""
    replaced = {}
    for (env, method), group in _groups(runs).items():
        keys = sorted({key for run in group for key in run.settings})
        differing = [k for k in keys if len({repr(r.settings.get(k, _UNSET)) for r in group}) > 1]
        lines = defaultdict(list)  # one line per setting of the differing keys
        for run in group:
            variant = ", ".join(f"{k}={_shown(run.settings.get(k, _UNSET))}" for k in differing)
            lines[f"{method} [{variant}]" if variant else method].append(run)
        if differing and not split:
            shown = "; ".join(
                f"[{line.partition(' [')[2]} in {', '.join(map(_name, rs))}" for line, rs in lines.items()
            )
            raise ValueError(
                f"{env}/{_label(method)}: runs of one line must differ only in their seed, but these differ in "
                f"{', '.join(differing)}: {shown}. Pass the run directories of one setting, "
                "or --split-settings for one line per setting"
            )
        for line, members in lines.items():
            seeds = defaultdict(list)
            for run in members:
                seeds[run.seed].append(run)
            for seed, same in seeds.items():
                if len(same) > 1:
                    raise ValueError(
                        f"{env}/{_label(line)}: {len(same)} runs have seed {seed} ({', '.join(map(_name, same))}) "
                        "and the same settings; a line averages one run per seed: pass only one of them"
                    )
            if line != method:
                replaced.update({id(run): dataclasses.replace(run, method=line) for run in members})
    return [replaced.get(id(run), run) for run in runs]


def _shown(value) -> str:
    if isinstance(value, tuple):
        return "[" + ",".join(map(_shown, value)) + "]"
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


@dataclass
class Reference:
    """A fixed policy's returns on an env's eval envs (a ``--reference`` CSV's rows of one env and policy)."""

    env: str
    policy: str
    returns: dict[int, np.ndarray]  # seed -> its episodes' returns
    source: str  # the CSV it came from

    @property
    def label(self) -> str:
        return self.policy.replace("_", " ")

    def seed_means(self) -> np.ndarray:
        """Per seed (ascending) the mean over its episodes."""
        return np.array([self.returns[s].mean() for s in sorted(self.returns)])


def load_reference(paths) -> list[Reference]:
    """The rows of CSVs with the columns ``env,policy,seed,episode,return,length`` (``benchmarks/untrained.py``),
    one :class:`Reference` per (env, policy). A ``ValueError`` names a file that lacks a column."""
    refs = []
    for path in map(Path, paths or ()):
        rows = defaultdict(lambda: defaultdict(list))
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            missing = {"env", "policy", "seed", "return"} - set(reader.fieldnames or ())
            if missing:
                raise ValueError(f"--reference {path}: lacks the column(s) {', '.join(sorted(missing))}")
            for row in reader:
                rows[row["env"], row["policy"]][int(row["seed"])].append(float(row["return"]))
        for (env, policy), seeds in rows.items():
            refs.append(Reference(env, policy, {s: np.array(v) for s, v in seeds.items()}, str(path)))
    return refs


def _ema(x: np.ndarray, alpha: float) -> np.ndarray:
    out = np.array(x, dtype=np.float64)
    for t in range(1, len(out)):
        out[t] = alpha * out[t - 1] + (1 - alpha) * out[t]
    return out


def _order(key):
    env, method = key
    base = method.partition(" [")[0]
    return env, list(LABELS).index(base) if base in LABELS else len(LABELS), method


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


def _k(step: int) -> str:
    """A step as a column names it: 20k, 2.5k, 500."""
    if step >= 1000 and step % 100 == 0:
        return f"{step / 1000:g}k"
    return str(step)


def _exact(run: Run, step: int) -> int:
    """The index of the run's evaluation at ``step`` (-1 if it has none there)."""
    i = _index_at(run, step)
    return i if i >= 0 and run.steps[i] == step else -1


def _check_steps(groups: dict, steps, nearest_before: bool) -> None:
    """Refuses (``ValueError``) a step that some run of ``groups`` did not evaluate, unless ``nearest_before``."""
    if nearest_before:
        return
    for step in steps or ():
        lacking = [run for group in groups.values() for run in group if _exact(run, step) < 0]
        if not lacking:
            continue
        run = lacking[0]
        i = int(np.searchsorted(run.steps, step))
        nearest = ", ".join(str(s) for s in run.steps[max(i - 1, 0) : i + 1].tolist())
        more = f"; {len(lacking) - 1} other run(s) lack it too" if len(lacking) > 1 else ""
        raise ValueError(
            f"--steps {step}: no evaluation at {step} in {run.env}/{_label(run.method)} seed {run.seed} "
            f"({_name(run)}); nearest: {nearest}{more}. Choose evaluated steps, or pass --nearest-before "
            "for each seed's last evaluation at or before the step (the header then names the step used)"
        )


def _column(groups: dict, step: int, nearest_before: bool) -> tuple[str, dict]:
    """The header of ``step``'s column and, per group, each seed's index there (-1: none at or before)."""
    index = {key: [_index_at(r, step) if nearest_before else _exact(r, step) for r in g] for key, g in groups.items()}
    used = {int(r.steps[i]) for key, g in groups.items() for r, i in zip(g, index[key]) if i >= 0}
    header = _k(step) + (f" (eval at {', '.join(map(_k, sorted(used)))})" if used and used != {step} else "")
    return header, index


def _cell(group, index) -> str:
    if not index or min(index) < 0:
        return "n/a"
    vals = np.array([r.returns[i] for r, i in zip(group, index)])
    return f"{vals.mean():.1f} ± {vals.std():.1f} (n={len(vals)})"


def _seed_cells(group, index) -> str:
    return " / ".join("n/a" if i < 0 else f"{r.returns[i]:.0f}" for r, i in zip(group, index))


def _untrained(group) -> list[int]:
    return [_exact(r, 0) for r in group]


def _references(reference, envs) -> dict[str, list[Reference]]:
    out = defaultdict(list)
    for ref in reference or ():
        if ref.env in envs:
            out[ref.env].append(ref)
    return out


def _ref_cell(ref: Reference) -> str:
    means = ref.seed_means()
    return f"{means.mean():.1f} ± {means.std():.1f} (n={len(means)})"


def _episodes(runs) -> str:
    """How many evaluation episodes each point averages, from the runs' ``eval_episodes``."""
    counts = defaultdict(int)
    for run in runs:
        counts[run.settings.get("eval_episodes")] += 1
    if len(counts) == 1:
        return f"each point the mean of {next(iter(counts))} deterministic evaluation episodes"
    shown = ", ".join(f"{n} in {c} runs" for n, c in sorted(counts.items(), key=lambda kv: str(kv[0])))
    return f"each point the mean of a run's eval_episodes deterministic evaluation episodes ({shown})"


def _ref_note(refs: dict, *, per_seed: bool = False) -> str:
    shown = defaultdict(set)  # (label, source) -> episodes per seed
    for ref in (ref for rs in refs.values() for ref in rs):
        shown[ref.label, ref.source].update(len(v) for v in ref.returns.values())
    then = "" if per_seed else ", then mean ± std over seeds"
    return "".join(
        f"; {label} ({src}): each seed's mean over its {'/'.join(map(str, sorted(n)))} episodes{then}"
        for (label, src), n in sorted(shown.items())
    )


def _note(runs, steps, nearest_before: bool, refs: dict) -> str:
    if steps:
        at = f"at {', '.join(map(_k, steps))}" + (
            " (each seed's last evaluation at or before the step; the header names the steps used)"
            if nearest_before
            else " (each seed's evaluation at that step)"
        )
    else:
        at = "at each line's last step evaluated by all of its seeds (@ step)"
    return (
        f"True return, mean ± population std over n seeds, {at}, {_episodes(runs)}; "
        f"{UNTRAINED}: that evaluation before any update{_ref_note(refs)}."
    )


def table(runs, steps=None, *, nearest_before: bool = False, reference=None) -> str:
    """Markdown table of the true return, mean +- std (n seeds), per (env, method) at ``steps``, and a note.

    Each seed contributes its evaluation at a step; a step some run did not evaluate is refused
    (``ValueError``) unless ``nearest_before``, which takes each seed's last evaluation at or before it
    ("n/a" if some seed has none) and names the steps used in the header. With ``steps=None``, there is one
    column: each group's last shared step (see :func:`aggregate`). The first column is each line's step-0
    evaluation ("n/a" if some seed has none); ``reference`` (:func:`load_reference`) adds its policies' rows
    first in each of their envs, their value in that column.
    """
    groups = _groups(runs)
    _check_steps(groups, steps, nearest_before)
    agg = aggregate(runs)
    columns = [_column(groups, step, nearest_before) for step in steps or ()]
    header = [UNTRAINED] + ([h for h, _ in columns] if steps else ["last shared step"])
    refs = _references(reference, {env for env, _ in groups})
    lines = ["| env | method | " + " | ".join(header) + " |", "|---|---|" + "---|" * len(header)]
    seen = set()
    for (env, method), group in groups.items():
        for ref in refs[env] if env not in seen else ():  # first in its env
            lines.append(f"| {env} | {ref.label} | {_ref_cell(ref)} | " + " | ".join(["-"] * (len(header) - 1)) + " |")
        seen.add(env)
        cells = [_cell(group, _untrained(group))]
        if steps:
            cells += [_cell(group, index[env, method]) for _, index in columns]
        else:
            shared = agg[env, method][0]
            step = int(shared[-1]) if len(shared) else None  # None: the seeds share no step
            cells.append("n/a" if step is None else f"{_cell(group, [_exact(r, step) for r in group])} @ {step}")
        lines.append(f"| {env} | {_label(method)} | " + " | ".join(cells) + " |")
    return "\n".join([*lines, "", _note(runs, steps, nearest_before, refs)]) + "\n"


def _values_at(group, step) -> np.ndarray | None:
    """Each seed's last evaluation at or before ``step`` (None if some seed has none)."""
    idx = [_index_at(r, step) for r in group]
    return None if min(idx) < 0 else np.array([r.returns[i] for r, i in zip(group, idx)])


def _index_at(run: Run, step: int) -> int:
    """The index of the run's last evaluation at or before ``step`` (-1 if none)."""
    return int(np.searchsorted(run.steps, step, side="right")) - 1


PAPER_METHODS = ("sors", "sac", "sac_dense")


def comparison(runs, steps, *, nearest_before: bool = False, reference=None) -> str:
    """Markdown table of the paper's three lines (SORS, SAC on the delayed and on the dense reward)
    beside the paper's values (:data:`~torchrl_sors.paper_results.PAPER`), per env, with the ratio
    SORS / SAC-delayed of the means, ours at each of ``steps`` and the paper's at its steps up to
    the last of ``steps``. Cells, steps and the untrained column and ``reference`` rows as in :func:`table`;
    a ratio is "n/a" where a mean is missing or not positive."""
    groups = {k: g for k, g in _groups(runs).items() if k[1].partition(" [")[0] in PAPER_METHODS}
    _check_steps(groups, steps, nearest_before)
    envs = sorted({env for env, _ in groups})
    paper_steps = sorted({s for (env, _), v in PAPER.items() if env in envs for s in v if s <= max(steps)})
    columns = [_column(groups, step, nearest_before) for step in steps]
    header = [UNTRAINED] + [h for h, _ in columns] + [f"paper {s // 1000}k" for s in paper_steps]
    refs = _references(reference, envs)
    lines = ["| env | line | " + " | ".join(header) + " |", "|---|---|" + "---|" * len(header)]

    def ratio(a, b):
        return f"{a / b:.2f}x" if a is not None and b is not None and a > 0 and b > 0 else "n/a"

    def mean(key, index):
        index = index[key]
        return None if min(index) < 0 else float(np.mean([r.returns[i] for r, i in zip(groups[key], index)]))

    for env in envs:
        for ref in refs[env]:
            lines.append(f"| {env} | {ref.label} | {_ref_cell(ref)} | " + " | ".join(["-"] * (len(header) - 1)) + " |")
        for (e, method), group in groups.items():
            if e != env:
                continue
            cells = [_cell(group, _untrained(group))] + [_cell(group, index[env, method]) for _, index in columns]
            paper = PAPER.get((env, method), {})
            cells += [f"{paper[s]:g}" if s in paper else "n/a" for s in paper_steps]
            lines.append(f"| {env} | {_label(method)} | " + " | ".join(cells) + " |")
        if (env, "sors") in groups and (env, "sac") in groups:
            cells = ["-"] + [ratio(mean((env, "sors"), index), mean((env, "sac"), index)) for _, index in columns]
            cells += [
                ratio(PAPER.get((env, "sors"), {}).get(s), PAPER.get((env, "sac"), {}).get(s)) for s in paper_steps
            ]
            lines.append(f"| {env} | SORS / SAC (delayed) | " + " | ".join(cells) + " |")
    note = (
        "Ours as in the first table; paper: its values read off the paper's figure (mean of 5 seeds, one "
        "evaluation episode, EMA-smoothed, gym -v3; treat them as ± 10 %); SORS / SAC (delayed): the ratio of "
        "the means."
    )
    return "\n".join([*lines, "", note]) + "\n"


def per_seed(runs, steps, *, nearest_before: bool = False, reference=None) -> str:
    """Markdown table of every seed's true return (its evaluation at each of ``steps``; steps and the
    untrained column as in :func:`table`), per (env, method), seeds in ascending order: ``a / b / c``;
    ``reference`` rows give each seed's mean over its episodes."""
    groups = {key: sorted(group, key=lambda r: r.seed) for key, group in _groups(runs).items()}
    _check_steps(groups, steps, nearest_before)
    columns = [_column(groups, step, nearest_before) for step in steps]
    header = [UNTRAINED] + [h for h, _ in columns]
    refs = _references(reference, {env for env, _ in groups})
    lines = ["| env | method | seeds | " + " | ".join(header) + " |", "|---|---|---|" + "---|" * len(header)]
    seen = set()
    for (env, method), group in groups.items():
        for ref in refs[env] if env not in seen else ():  # first in its env
            seeds = " / ".join(map(str, sorted(ref.returns)))
            values = " / ".join(f"{v:.0f}" for v in ref.seed_means())
            lines.append(f"| {env} | {ref.label} | {seeds} | {values} | " + " | ".join(["-"] * len(steps)) + " |")
        seen.add(env)
        cells = [_seed_cells(group, _untrained(group))] + [
            _seed_cells(group, index[env, method]) for _, index in columns
        ]
        seeds = " / ".join(str(r.seed) for r in group)
        lines.append(f"| {env} | {_label(method)} | {seeds} | " + " | ".join(cells) + " |")
    note = (
        "Per seed, in the order of the seeds column: the true return at each step as in the first table "
        f"({_episodes(runs)}){_ref_note(refs, per_seed=True)}."
    )
    return "\n".join([*lines, "", note]) + "\n"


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
            lines.append(f"| {env} | {_label(method)} | {run.seed} | " + " | ".join(cells) + " |")
    note = (
        "One row per run, over the whole run: wall time at its end; pair accuracy and Kendall tau per reward "
        "round; the learned reward's per-step mean and std at the last log."
    )
    return "\n".join([*lines, "", note]) + "\n"


def provenance(runs) -> str:
    """Markdown table, one row per run: the commit(s) and CPU(s) it ran on and each start's end, from its
    ``provenance.jsonl`` (:func:`~torchrl_sors.trainer.provenance.describe`; "MIXED: N commits" / "MIXED: N CPUs"
    where one run has several, "no provenance record ..." for a run made before the file existed)."""
    lines = ["| env | method | seed | commit | CPU | starts |", "|---|---|---|---|---|---|"]
    for (env, method), group in _groups(runs).items():
        for run in sorted(group, key=lambda r: r.seed):
            cells = describe(read_provenance(run.path))
            row = [env, _label(method), str(run.seed), cells["commit"], cells["cpu"], cells["starts"]]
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
