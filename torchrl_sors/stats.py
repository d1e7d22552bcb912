"""Few-seed statistics of run directories, as rliable computes them (Agarwal et al., NeurIPS 2021).

Usage::

    python -m torchrl_sors.stats RUN_DIR_OR_PARENT... --at hopper=100000,walker2d=200000 [--reps 2000]
                                 [--out stats.md]

Each run's score is its last evaluation at or before its env's ``--at`` step. The runs are found as
``python -m torchrl_sors.plot`` finds them, and refused as it refuses them: the runs of one line must
differ only in their seed (:func:`~torchrl_sors.plot.check_groups`). The ``--out`` file's first line
is the command that made it. The paper's three lines are
read: SORS, SAC on the delayed reward (SAC-delayed) and SAC on the dense reward (SAC-dense). The rules:

* Per task (env) and method, on all its seeds: mean +- the population std (``ddof=0``, the plot's
  "+-") and the interquartile mean (IQM) with its 95 % percentile bootstrap interval. With 4 seeds or
  fewer (``FEW``) that interval is marked ``‡``: it is about the seed range (with 3 seeds it is
  [min, max] itself), not a confidence interval.
* The aggregates need as many runs per task: they take the lowest ``n`` seeds of each task, ``n`` the
  fewest any task with all three lines has, and list them. A task's scores are normalised as
  ``(x - a) / (b - a)``, ``a`` and ``b`` the means of SAC-delayed and SAC-dense over those same seeds
  (SAC-delayed = 0, SAC-dense = 1: the SORS paper's two baselines, "human-normalised" in rliable's
  terms); the anchors are printed per task.
* Where ``b <= a`` the normalised score is undefined: the task says "undefined" and is left out of
  the normalised aggregate, which names it.
* IQM, mean and median of the normalised scores over the remaining tasks, each with a 95 % interval
  from rliable's ``StratifiedBootstrap``: runs are resampled within each task (never across tasks,
  and tasks are not resampled).
* P(SORS > SAC-delayed) is on raw returns, so it never depends on the normalisation: per task on all
  its seeds, the fraction of seed pairs (i, j) with SORS_i > SAC_j, a tie counting half (rliable's
  ``probability_of_improvement``); over all tasks with the three lines (undefined ones included), the
  mean of the per-task P on the aggregate's seeds. P = 1 is written "all N seed pairs favour SORS",
  P = 0 "no seed pair favours SORS"; otherwise the count follows the P and its interval.
* Every interval is drawn from its own stream seeded by ``aggregate_table``'s ``seed`` (0 from the command
  line), so the tables are reproducible and one interval does not depend on the others.

Needs the ``stats`` extra (rliable): ``pip install ".[stats]"`` in the repository; without it the
command stops at once, saying so.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from torchrl_sors.plot import generated_header
from torchrl_sors.runs import LABELS, _groups, _values_at, check_groups, load_runs

__all__ = ["FEW", "aggregate_table", "env_scores", "env_seeds", "main"]

METHODS = ("sors", "sac", "sac_dense")  # SORS, SAC on the delayed reward, SAC on the dense reward
FEW = 4  # seeds at or below which a task's bootstrap interval is its seed range, not a confidence interval
MARK = "‡"
FOOTNOTE = (
    f"{MARK} {FEW} seeds or fewer: the bootstrap interval is about the seed range (for an IQM of 3 seeds it is "
    "exactly their [min, max]), not a 95 % confidence interval."
)


def _collect(runs, at):
    scores: dict[str, dict[str, np.ndarray]] = {}
    seeds: dict[str, dict[str, list[int]]] = {}
    for (env, method), group in _groups(runs).items():
        if method in METHODS and env in at:
            group = sorted(group, key=lambda r: r.seed)
            values = _values_at(group, at[env])
            if values is not None:
                scores.setdefault(env, {})[method] = values
                seeds.setdefault(env, {})[method] = [int(r.seed) for r in group]
    return scores, seeds


def env_scores(runs, at: dict[str, int]) -> dict[str, dict[str, np.ndarray]]:
    """``{env: {method: scores in seed order}}`` of the paper's three lines at each env's step ``at[env]``."""
    return _collect(runs, at)[0]


def env_seeds(runs, at: dict[str, int]) -> dict[str, dict[str, list[int]]]:
    """``{env: {method: seeds in order}}``, the seeds of :func:`env_scores`' scores."""
    return _collect(runs, at)[1]


def _seed_text(ids) -> str:
    """``0-2`` for consecutive seeds, else ``3, 5, 7``."""
    ids = list(ids)
    if len(ids) > 2 and ids == list(range(ids[0], ids[0] + len(ids))):
        return f"{ids[0]}-{ids[-1]}"
    return ", ".join(map(str, ids))


def _num(value: float, digits: int = 2) -> str:
    text = f"{value:.{digits}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text  # no "-0.00"


def _interval(lo: float, hi: float, digits: int = 2) -> str:
    return f"[{_num(lo, digits)}, {_num(hi, digits)}]"


def _pairs(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    """(seed pairs with a_i > b_j, ties)."""
    diff = a[:, None] - b[None, :]
    return int((diff > 0).sum()), int((diff == 0).sum())


def _p_cell(p: float, interval, wins: int, ties: int, total: int, mark: str) -> str:
    if wins == total:
        return f"all {total} seed pairs favour SORS"
    if wins == 0 and ties == 0:
        return "no seed pair favours SORS"
    tie = f", {ties} tie{'s' * (ties > 1)}" if ties else ""
    return f"{_num(p)} {_interval(*interval)}{' ' * bool(mark)}{mark}: {wins} of {total} seed pairs favour SORS{tie}"


def untrained_scores(runs) -> dict[str, np.ndarray]:
    """``{env: step-0 evaluations}``: the untrained policy of each seed (the same for the paper's three
    lines of a seed), read from the SORS runs, in seed order."""
    out = {}
    for (env, method), group in _groups(runs).items():
        if method == "sors":
            values = _values_at(sorted(group, key=lambda r: r.seed), 0)
            if values is not None:
                out[env] = values
    return out


def aggregate_table(
    scores: dict[str, dict[str, np.ndarray]], *, seeds=None, reps: int = 2000, seed: int = 0, untrained=None
) -> str:
    """Markdown: per-task mean +- std and IQM; the anchors; normalised aggregates; P(SORS > SAC-delayed).

    ``scores[env][method]`` in seed order; ``seeds`` the same shape with each score's seed (default:
    its position). ``reps`` bootstrap replications per interval (rliable's papers use 2000 for the
    probability of improvement); with 3 seeds a task's IQM is its mean (a quarter of 3 runs trims
    none). ``untrained`` (``{env: step-0 scores}``, :func:`untrained_scores`) adds each task's
    untrained row and names every line whose mean is not above it. The rules are the module's docstring.
    """
    untrained = untrained or {}
    import warnings

    from rliable import library as rly
    from rliable import metrics

    # arch, under rliable, warns on every interval that its RandomState argument will change
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
    if seeds is None:
        seeds = {env: {m: list(range(len(x))) for m, x in methods.items()} for env, methods in scores.items()}

    def estimate(x, func):
        """(point, [2, ...] interval) of ``func`` on ``x`` (a [runs, tasks] array or a tuple of them),
        rliable's stratified bootstrap over runs within each task. Each interval on its own stream:
        rliable 1.2 draws its resampling indices from NumPy's global RNG (``np.random.choice`` in
        ``update_indices``) whatever ``random_state`` says, so the global stream is seeded here too
        and restored afterwards."""
        state = np.random.get_state()
        np.random.seed(seed)
        try:
            point, interval = rly.get_interval_estimates(
                {"x": x}, func, reps=reps, task_bootstrap=False, random_state=np.random.RandomState(seed)
            )
        finally:
            np.random.set_state(state)
        return point["x"], interval["x"]

    def iqm(x):
        return np.array([metrics.aggregate_iqm(x)])

    def few(env, *methods):
        return MARK if min(len(scores[env][m]) for m in methods) <= FEW else ""

    lines = ["| env | method | n (seeds) | mean ± std | IQM [95 % CI] |", "|---|---|---|---|---|"]
    below = []
    for env in sorted(scores):
        if env in untrained:
            u = untrained[env]
            lines.append(f"| {env} | untrained (step 0) | {len(u)} | {_num(u.mean(), 1)} ± {u.std():.1f} | - |")
            below += [
                f"{env} {LABELS[m]} ({_num(scores[env][m].mean(), 1)} against {_num(u.mean(), 1)})"
                for m in METHODS
                if m in scores[env] and scores[env][m].mean() <= u.mean()
            ]
        for method in METHODS:
            if method not in scores[env]:
                continue
            x = scores[env][method]
            point, interval = estimate(x[:, None], iqm)
            cells = [env, LABELS[method], f"{len(x)} ({_seed_text(seeds[env][method])})"]
            cells += [f"{_num(x.mean(), 1)} ± {x.std():.1f}", f"{_num(point[0], 1)} {_interval(*interval[:, 0], 1)}"]
            cells[-1] += f" {MARK}" if few(env, method) else ""
            lines.append("| " + " | ".join(cells) + " |")
    if any(few(env, m) for env in scores for m in scores[env]):
        lines += ["", FOOTNOTE]
    if below:
        lines += ["", f"Not above the untrained policy (mean at the step against step 0): {'; '.join(below)}."]
    envs = sorted(env for env in scores if all(m in scores[env] for m in METHODS))
    if not envs:
        return "\n".join(lines) + "\n\nNo env has all of SORS, SAC (delayed) and SAC (dense): nothing to normalise.\n"

    # The aggregates' runs: the lowest n seeds of each task; the anchors are those same runs' means.
    n = min(len(scores[env][m]) for env in envs for m in METHODS)
    runs = {env: {m: scores[env][m][:n] for m in METHODS} for env in envs}
    anchors = {env: (runs[env]["sac"].mean(), runs[env]["sac_dense"].mean()) for env in envs}
    defined = [env for env in envs if anchors[env][1] > anchors[env][0]]
    undefined = [env for env in envs if env not in defined]
    lines += [
        "",
        f"Normalised score per task: (x − a) / (b − a), a = SAC-delayed mean (SAC-delayed = 0), b = SAC-dense "
        f"mean (SAC-dense = 1), both over the seeds below: the lowest {n} of each task, the runs the aggregate uses.",
        "",
        "| env | seeds | SAC-delayed mean (= 0) | SAC-dense mean (= 1) | SORS, normalised mean |",
        "|---|---|---|---|---|",
    ]
    for env in envs:
        ids = {m: _seed_text(seeds[env][m][:n]) for m in METHODS}
        used = ids["sors"] if len(set(ids.values())) == 1 else "; ".join(f"{LABELS[m]} {ids[m]}" for m in METHODS)
        (low, high), sors = anchors[env], runs[env]["sors"]
        if env in defined:
            last = _num(((sors - low) / (high - low)).mean())
        else:
            last = "undefined (SAC-dense mean not above SAC-delayed mean): left out of the aggregate"
        lines.append(f"| {env} | {used} | {low:.1f} | {high:.1f} | {last} |")

    if defined:
        normalised = {
            m: np.stack([(runs[env][m] - anchors[env][0]) / (anchors[env][1] - anchors[env][0]) for env in defined], 1)
            for m in METHODS
        }  # [n runs, tasks]

        def summary(x):
            return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), metrics.aggregate_median(x)])

        left_out = f"; {' and '.join(undefined)} left out: normalised score undefined" if undefined else ""
        lines += [
            "",
            f"Aggregate over {', '.join(defined)} ({len(defined)} tasks × {n} seeds{left_out}), "
            f"normalised as above; 95 % intervals from a bootstrap of the seeds within each task ({reps} replicates):",
            "",
            "| method | IQM [95 % CI] | mean [95 % CI] | median [95 % CI] |",
            "|---|---|---|---|",
        ]
        for method in METHODS:
            point, interval = estimate(normalised[method], summary)
            cells = [f"{_num(point[i])} {_interval(*interval[:, i])}" for i in range(3)]
            lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
    else:
        lines += ["", "No task has a SAC-dense mean above its SAC-delayed mean: no normalised aggregate."]

    # On raw returns: per task on all its seeds; over all tasks on the aggregate's seeds.
    lines += [
        "",
        "P(SORS > SAC-delayed) on raw returns: the fraction of (SORS seed, SAC-delayed seed) pairs in which "
        "SORS's return is higher, a tie counting half. Per task on all its seeds; all tasks: the mean of "
        f"the per-task P on the lowest {n} seeds of each.",
        "",
        "| env | seed pairs | P(SORS > SAC-delayed) [95 % CI] |",
        "|---|---|---|",
    ]
    totals = [0, 0, 0]
    for env in envs:
        a, b = scores[env]["sors"], scores[env]["sac"]
        point, interval = estimate((a[:, None], b[:, None]), metrics.probability_of_improvement)
        wins, ties = _pairs(a, b)
        cell = _p_cell(float(point), interval.reshape(-1), wins, ties, len(a) * len(b), few(env, "sors", "sac"))
        lines.append(f"| {env} | {len(a)} × {len(b)} | {cell} |")
        for i, count in enumerate(_pairs(runs[env]["sors"], runs[env]["sac"]) + (n * n,)):
            totals[i] += count
    a, b = (np.stack([runs[env][m] for env in envs], 1) for m in ("sors", "sac"))
    point, interval = estimate((a, b), metrics.probability_of_improvement)
    cell = _p_cell(float(point), interval.reshape(-1), *totals, "")
    lines.append(f"| all tasks | {len(envs)} tasks × {n} × {n} | {cell} |")
    return "\n".join(lines) + "\n"


def _at_arg(text: str) -> dict[str, int]:
    try:
        at = {env: int(step) for env, step in (item.split("=") for item in text.split(","))}
    except ValueError:
        at = {}
    if not at or min(at.values()) < 0:
        raise argparse.ArgumentTypeError(f"invalid value {text!r}: need ENV=STEP[,ENV=STEP...]")
    return at


def main(argv=None) -> None:
    """Command-line entry point: ``python -m torchrl_sors.stats RUN_DIR... --at ENV=STEP,...``."""
    parser = argparse.ArgumentParser(prog="python -m torchrl_sors.stats", description=(__doc__ or "").split("\n")[0])
    parser.add_argument("paths", nargs="+", help="run directories or any directories above them")
    parser.add_argument("--at", type=_at_arg, required=True, help="each env's step, e.g. hopper=100000")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap replications (default 2000)")
    parser.add_argument("--out", type=Path, help="markdown file to write (also printed)")
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    args = parser.parse_args(argv)
    try:  # the optional dependency, before any run is read
        import rliable.library  # noqa: F401
        import rliable.metrics  # noqa: F401
    except ImportError as err:  # not installed, or rliable's arch failing under pandas 3
        parser.exit(
            2,
            f'{parser.prog}: error: needs the stats extra (rliable); pip install ".[stats]" in the repository, '
            f'or pip install "rliable>=1.2" "pandas<3" ({type(err).__name__}: {err})\n',
        )
    missing = [p for p in args.paths if not Path(p).exists()]
    if missing:
        parser.error(f"no such path: {', '.join(missing)}")
    try:  # a line's runs must differ only in their seed, as in the plot's tables
        runs = check_groups(load_runs(args.paths))
    except ValueError as err:
        parser.error(str(err))
    scores, seeds = _collect(runs, args.at)
    if not scores:
        parser.error(f"no SORS or SAC runs with an evaluation at or before --at under: {', '.join(args.paths)}")
    steps = ", ".join(f"{env} {args.at[env]}" for env in sorted(scores))
    text = f"Scores: each run's last evaluation of the true return at or before step {steps}.\n\n"
    text += aggregate_table(scores, seeds=seeds, reps=args.reps, untrained=untrained_scores(runs))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(generated_header("torchrl_sors.stats", argv) + text)
    print(text, end="")


if __name__ == "__main__":
    main()
