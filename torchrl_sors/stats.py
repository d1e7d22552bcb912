"""Few-seed statistics of run directories, as rliable computes them (Agarwal et al., NeurIPS 2021).

Usage::

    python -m torchrl_sors.stats RUN_DIR_OR_PARENT... --at hopper=100000,walker2d=200000 [--reps 2000]
                                 [--out stats.md]

Each run's score is its last evaluation at or before its env's ``--at`` step (as the plot's tables
read it; ``python -m torchrl_sors.plot`` finds the runs the same way). Per env and method: the mean
+- the population std over seeds (``ddof=0``, the plot's "+-") and the interquartile mean (IQM)
with a 95 % stratified-bootstrap confidence interval. Scores are then normalised per env as
``(x - mean SAC-delayed) / (mean SAC-dense - mean SAC-delayed)``: SAC on the dense reward is 1, SAC
on the delayed reward 0 (the SORS paper's two baselines; "human-normalised" in rliable's terms).
Over the envs that have both baselines: IQM, mean and median of the normalised scores with CIs,
and the probability of improvement P(SORS > SAC-delayed) per env (on all of its seeds) and overall
with its CI. The aggregates need as many runs per env: they take the lowest ``n`` seeds of each env,
``n`` the fewest any env has, and say so. Needs the ``stats`` extra (rliable): ``pip install ".[stats]"``
in the repository; without it the command stops at once, saying so.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from torchrl_sors.plot import LABELS, _groups, _values_at, load_runs

__all__ = ["aggregate_table", "env_scores", "main"]

METHODS = ("sors", "sac", "sac_dense")  # SORS, SAC on the delayed reward, SAC on the dense reward


def env_scores(runs, at: dict[str, int]) -> dict[str, dict[str, np.ndarray]]:
    """``{env: {method: scores in seed order}}`` of the paper's three lines at each env's step ``at[env]``."""
    out: dict[str, dict[str, np.ndarray]] = {}
    for (env, method), group in _groups(runs).items():
        if method in METHODS and env in at:
            values = _values_at(sorted(group, key=lambda r: r.seed), at[env])
            if values is not None:
                out.setdefault(env, {})[method] = values
    return out


def _ci(point: float, interval: np.ndarray) -> str:
    return f"{point:.2f} [{interval[0]:.2f}, {interval[1]:.2f}]"


def aggregate_table(scores: dict[str, dict[str, np.ndarray]], *, reps: int = 2000, seed: int = 0) -> str:
    """Markdown: per-env mean +- std and IQM [95 % CI]; normalised aggregates; P(SORS > SAC-delayed).

    ``reps`` bootstrap replications per interval (rliable's papers use 2000 for the probability of
    improvement); with 3 seeds an env's IQM is its mean (a quarter of 3 runs trims none).
    """
    import warnings

    from rliable import library as rly
    from rliable import metrics

    # arch, under rliable, warns on every interval that its RandomState argument will change
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)

    def estimates(scores, func):
        # Every interval from the same bootstrap stream, so the table is reproducible. rliable 1.2
        # draws its resampling indices from NumPy's global RNG (``np.random.choice`` in
        # ``StratifiedBootstrap.update_indices``) whatever ``random_state`` says, so the global
        # stream is seeded here too and restored afterwards.
        state = np.random.get_state()
        np.random.seed(seed)
        try:
            return rly.get_interval_estimates(scores, func, reps=reps, random_state=np.random.RandomState(seed))
        finally:
            np.random.set_state(state)

    def iqm(x):
        return np.array([metrics.aggregate_iqm(x)])

    lines = ["| env | method | n | mean ± std | IQM [95 % CI] |", "|---|---|---|---|---|"]
    for env in sorted(scores):
        for method in METHODS:
            if method not in scores[env]:
                continue
            x = scores[env][method]
            point, interval = estimates({method: x[:, None]}, iqm)
            cells = [env, LABELS[method], str(len(x)), f"{x.mean():.1f} ± {x.std():.1f}", ""]
            cells[-1] = f"{point[method][0]:.1f} [{interval[method][0, 0]:.1f}, {interval[method][1, 0]:.1f}]"
            lines.append("| " + " | ".join(cells) + " |")
    envs = sorted(env for env in scores if all(m in scores[env] for m in METHODS))
    if not envs:
        return "\n".join(lines) + "\n\nNo env has all of SORS, SAC (delayed) and SAC (dense): nothing to normalise.\n"
    n = min(len(scores[env][m]) for env in envs for m in METHODS)
    normalised = {}
    for method in METHODS:
        columns = []
        for env in envs:
            low, high = scores[env]["sac"].mean(), scores[env]["sac_dense"].mean()
            columns.append((scores[env][method][:n] - low) / (high - low))
        normalised[method] = np.stack(columns, axis=1)  # [n runs, envs]

    def summary(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), metrics.aggregate_median(x)])

    point, interval = estimates(normalised, summary)
    lines += [
        "",
        f"Normalised (SAC-delayed = 0, SAC-dense = 1; their means per env) over {', '.join(envs)}, "
        f"seeds {n} per env (the lowest {n}):",
        "",
        "| method | IQM [95 % CI] | mean [95 % CI] | median [95 % CI] |",
        "|---|---|---|---|",
    ]
    for method in METHODS:
        cells = [_ci(point[method][i], interval[method][:, i]) for i in range(3)]
        lines.append(f"| {LABELS[method]} | " + " | ".join(cells) + " |")
    # Per env on all of its seeds (an ordering of raw scores: no normalisation needed); over all envs
    # on the lowest n of each, as the aggregates above.
    lines += ["", f"| P(SORS > SAC-delayed): per env on all its seeds, all envs on {n} each | point [95 % CI] |"]
    lines.append("|---|---|")
    pairs = {env: (scores[env]["sors"][:, None], scores[env]["sac"][:, None]) for env in envs}
    pairs["all envs"] = (normalised["sors"], normalised["sac"])
    for name, pair in pairs.items():
        point, interval = estimates({name: pair}, metrics.probability_of_improvement)
        lines.append(f"| {name} | {_ci(float(point[name]), interval[name].reshape(-1))} |")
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
    scores = env_scores(load_runs(args.paths), args.at)
    if not scores:
        parser.error(f"no SORS or SAC runs with an evaluation at or before --at under: {', '.join(args.paths)}")
    text = aggregate_table(scores, reps=args.reps)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
