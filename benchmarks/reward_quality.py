"""Offline reward benchmark: reward learners compared on the same frozen delayed-MuJoCo episodes.

Usage::

    # the complete episodes a run stored, from its latest checkpoint (float16 observations and actions)
    python benchmarks/reward_quality.py dataset RUN_DIR --out benchmarks/results/reward_quality/data/hopper_50k.npz
    # train each setting on 70 % of the episodes, score on the other 30 %; appends to CSV, skipping done rows
    # (one CSV per dataset: runs on two cores write two files)
    python benchmarks/reward_quality.py run DATA.npz [DATA.npz ...] --settings fp32,bf16,k100 --seeds 0,1,2,3,4 \\
        --rounds 3 --csv benchmarks/results/reward_quality/hopper_50k.csv
    # markdown tables: mean +- std over seeds (ddof=0), which metrics leave the fp32 seeds' range, the
    # rule per setting; --rule adds the verdict over the data sets given
    python benchmarks/reward_quality.py table benchmarks/results/reward_quality/*.csv [--rule]

Each setting (``torchrl_sors.rewards.offline.SETTINGS``) is trained with the trainer's own reward
source, sampler and schedule (``--rounds`` rounds of 100 SGD steps on fresh pairs), then scored on
the held-out episodes: Kendall tau of episode returns against the true return, per-step and
within-episode Pearson r with the dense reward, the learned reward's scale (std per step), and the
wall time of one SGD step (pair draw included; one thread, pin the process with ``taskset -c 1``).
"""

from __future__ import annotations

import argparse
import csv
import platform
import tempfile
from collections import defaultdict
from pathlib import Path

import torch

from torchrl_sors.rewards.offline import SETTINGS, EpisodeDataset, quality, train_offline

FIELDS = ["env", "data", "setting", "seed", "tau", "step_r", "within_r", "scale", "ms_per_step"]
METRICS = ["tau", "step_r", "within_r", "scale"]


def dataset(args) -> None:
    from reward_alignment import restore  # benchmarks/reward_alignment.py, beside this script

    with tempfile.TemporaryDirectory() as tmp:
        trainer = restore(args.run_dir, Path(tmp), sors_only=False)
        steps = trainer.storage[: len(trainer.storage)]
        data = EpisodeDataset.from_steps(steps, trainer.cfg.env.name, trainer.cfg.env.id)
        env_steps = trainer.env_steps
        trainer.reward.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    data.save(args.out)
    returns = data.dense_returns
    print(
        f"{args.out}: {data.num_episodes} complete episodes, {int(data.lengths.sum())} steps of {len(steps)} stored "
        f"at env step {env_steps}; true return min / median / max {returns.min():.0f} / "
        f"{returns.median():.0f} / {returns.max():.0f}"
    )


def _cpu() -> str:
    """The CPU model and its bf16 / AMX flags (``/proc/cpuinfo``), for the record of every figure."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    model = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "?")
    flags = next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), [])
    wanted = [f for f in flags if f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")]
    return f"{model} ({' '.join(wanted) or 'no avx2'})"


def _done(path: Path) -> set[tuple[str, str, int]]:
    if not path.is_file():
        return set()
    with path.open() as f:
        return {(r["data"], r["setting"], int(r["seed"])) for r in csv.DictReader(f)}


def run(args) -> None:
    torch.set_num_threads(args.threads)
    settings = args.settings.split(",")
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        raise SystemExit(f"--settings: unknown {unknown}; choose from {', '.join(SETTINGS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    done = _done(args.csv)
    new = not args.csv.is_file()
    args.csv.parent.mkdir(parents=True, exist_ok=True)
    print(f"# {_cpu()}, torch {torch.__version__}, {args.threads} thread(s)")
    with args.csv.open("a", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        if new:
            writer.writeheader()
        for path in args.data:
            train, test = EpisodeDataset.load(path).split(args.held_out, seed=0)
            steps = test.steps()
            for setting in settings:
                for seed in seeds:
                    if (path.stem, setting, seed) in done:
                        continue
                    reward, ms = train_offline(
                        train, setting, seed=seed, rounds=args.rounds, steps_per_round=args.steps_per_round
                    )
                    with torch.no_grad():
                        learned = reward.step_rewards(steps)
                    reward.close()
                    row = {
                        "env": train.env_name,
                        "data": path.stem,
                        "setting": setting,
                        "seed": seed,
                        "ms_per_step": ms,
                    }
                    row.update(quality(learned, test.dense_reward, test.episode_id))
                    writer.writerow({k: f"{v:.4f}" if isinstance(v, float) else v for k, v in row.items()})
                    f.flush()  # a stopped sweep keeps every finished row
                    print(
                        " ".join(f"{k}={row[k]:.3f}" if isinstance(row[k], float) else f"{k}={row[k]}" for k in FIELDS)
                    )


def _held_out(csv_path: Path, data: str, fraction: float = 0.3) -> int | None:
    """Held-out episodes of a data set (``data/<name>.npz`` beside the CSV), split as ``run`` splits it."""
    path = csv_path.parent / "data" / f"{data}.npz"
    if not path.is_file():
        return None
    return EpisodeDataset.load(path).split(fraction, seed=0)[1].num_episodes


def table(args) -> None:
    """Per data set: mean +- std over seeds, which metrics leave fp32's [min, max], and the issue-37
    rule (each of tau, step r and within-episode r at least fp32's mean minus one fp32 std); with
    ``--rule``, the settings that pass it on every data set, with their ms per SGD step on the
    HalfCheetah data set against fp32's (at most a third to win)."""
    rows = defaultdict(lambda: defaultdict(list))  # data -> setting -> rows
    where = {}
    for path in args.csv:
        with path.open() as f:
            for r in csv.DictReader(f):
                rows[r["data"]][r["setting"]].append({k: float(r[k]) for k in [*METRICS, "ms_per_step"]})
                where[r["data"]] = path
    passes = defaultdict(dict)  # setting -> data -> passes the rule
    speed = {}  # setting -> ms / fp32's ms, on the HalfCheetah data
    for data, by_setting in rows.items():
        base = by_setting.get("fp32", [])
        lo = {m: min(r[m] for r in base) for m in METRICS} if base else {}
        hi = {m: max(r[m] for r in base) for m in METRICS} if base else {}
        floor = {m: _mean_std([r[m] for r in base])[0] - _mean_std([r[m] for r in base])[1] for m in METRICS[:3]}
        n = _held_out(where[data], data)
        pair = f"; one discordant pair moves tau by {4 / (n * (n - 1)):.4f}" if n and n > 1 else ""
        held = f"{n} held-out episodes{pair}" if n else "held-out episodes"
        print(f"\n**{data}** ({held}; mean +- std over seeds, ddof=0)\n")
        header = ["setting", "seeds", "Kendall tau", "step r", "within-episode r", "scale", "ms / SGD step"]
        print("| " + " | ".join([*header, "outside fp32's range", "rule"]) + " |")
        print("|---|---|---|---|---|---|---|---|---|")
        for setting in [s for s in SETTINGS if s in by_setting]:
            group = by_setting[setting]
            cells = []
            for m in [*METRICS, "ms_per_step"]:
                mean, std = _mean_std([r[m] for r in group])
                cells.append(f"{mean:.3f} +- {std:.3f}" if m != "ms_per_step" else f"{mean:.0f}")
            outside = [m for m in METRICS if lo and not lo[m] <= sum(r[m] for r in group) / len(group) <= hi[m]]
            below = [m for m in METRICS[:3] if base and _mean_std([r[m] for r in group])[0] < floor[m]]
            if base and setting != "fp32":
                passes[setting][data] = not below
                if data.startswith("halfcheetah"):
                    speed[setting] = (
                        _mean_std([r["ms_per_step"] for r in group])[0] / _mean_std([r["ms_per_step"] for r in base])[0]
                    )
            flag = "(the reference)" if setting == "fp32" else (", ".join(outside) or "none")
            rule = "-" if setting == "fp32" or not base else ("passes" if not below else "below: " + ", ".join(below))
            print(f"| {setting} | {len(group)} | " + " | ".join(cells) + f" | {flag} | {rule} |")
    if not args.rule:
        return
    datasets = sorted(rows)
    print(f"\n**The rule over {', '.join(datasets)}** (and ms per SGD step on HalfCheetah at most 1/3 of fp32's)\n")
    print("| setting | passes on | ms / fp32's ms (HalfCheetah) | verdict |")
    print("|---|---|---|---|")
    for setting in [s for s in SETTINGS if s in passes]:
        ok = [d for d in datasets if passes[setting].get(d)]
        ratio = speed.get(setting)
        wins = len(ok) == len(datasets) and ratio is not None and ratio <= 1 / 3
        ratio_text = f"{ratio:.3f}" if ratio is not None else "not measured"
        print(f"| {setting} | {len(ok)} of {len(datasets)} | {ratio_text} | {'wins' if wins else 'does not win'} |")


def _mean_std(values) -> tuple[float, float]:
    v = torch.tensor(values, dtype=torch.float64)
    return float(v.mean()), float(v.std(unbiased=False))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("dataset", help="a run's stored complete episodes, from its latest checkpoint")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("run", help="train and score settings x seeds on datasets, appending to --csv")
    p.add_argument("data", type=Path, nargs="+")
    p.add_argument("--settings", default=",".join(SETTINGS))
    p.add_argument("--seeds", default="0,1,2,3,4")
    p.add_argument("--rounds", type=int, default=3, help="reward rounds (default 3)")
    p.add_argument("--steps-per-round", type=int, default=100, help="SGD steps per round (default 100, the paper's)")
    p.add_argument("--held-out", type=float, default=0.3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--csv", type=Path, required=True)
    p = sub.add_parser("table", help="markdown tables of results CSVs")
    p.add_argument("csv", type=Path, nargs="+")
    p.add_argument("--rule", action="store_true", help="also the verdict of issue 37's rule over these data sets")
    args = parser.parse_args(argv)
    {"dataset": dataset, "run": run, "table": table}[args.command](args)


if __name__ == "__main__":
    main()
