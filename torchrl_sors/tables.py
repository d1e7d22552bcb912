"""The markdown tables of :mod:`torchrl_sors.plot`: the true return per line at chosen steps (the untrained
policy and fixed reference policies first), the comparison with the paper, each seed's values, the
reward diagnostics and each run's provenance."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from torchrl_sors.paper_results import PAPER
from torchrl_sors.runs import Reference, Run, _groups, _index_at, _label, _name, _read_csv, aggregate
from torchrl_sors.trainer.provenance import describe, read_provenance

__all__ = ["UNTRAINED", "comparison", "diagnostics", "per_seed", "provenance", "table"]

UNTRAINED = "untrained (step 0)"  # the first column of every table: each run's evaluation before any update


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
