"""The return of a policy that always outputs zero actions, on each run's own evaluation envs.

Usage::

    python benchmarks/untrained.py [--runs RUN_DIR ...] [--seeds 0 1 2] [--out benchmarks/results/untrained_returns.csv]

The survival-bonus tasks (Hopper, Walker2d, Ant, Humanoid) pay a bonus for every step the body stays
"healthy", so a policy that does nothing scores well above zero: Ant, which a zero action leaves standing
for the whole episode, about 1000. This is the floor a learned policy must beat to have learned anything;
the runs' step-0 evaluation (the random-init policy) is the other, and is in every run already.

For each run directory (default: the committed SORS seed-0 run of each survival-bonus task, whose env
config every run of that task shares) and each ``--seeds`` value, this builds the trainer's eval env
(``make_env`` with the run's ``EnvConfig`` and seed ``seed + 1_000_003``, as ``Trainer`` does) and rolls
out the run's ``eval_episodes`` episodes one after another on it (as ``Trainer._evaluate``: the same
initial states as that seed's step-0 evaluation), each up to ``env.max_episode_steps`` steps, with the
action always 0. It writes one CSV row per episode (``env,policy,seed,episode,return,length``; the return
on the dense, true reward), which ``python -m torchrl_sors.plot --reference CSV`` adds to its tables, and
prints each env's mean over seeds. Nothing is trained; about a minute in all on one core.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from torchrl_sors.envs import make_env
from torchrl_sors.saved_config import load_saved

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DEFAULT_RUNS = [
    RESULTS / "hopper_100k" / "runs" / "hopper_sors_seed0",
    *(RESULTS / f"{env}_200k" / "runs" / f"{env}_sors_seed0" for env in ("walker2d", "ant", "humanoid")),
]
DEFAULT_OUT = RESULTS / "untrained_returns.csv"
EVAL_SEED_OFFSET = 1_000_003  # Trainer: eval_env = make_env(cfg.env, seed=cfg.seed + 1_000_003, num_envs=1)
POLICY = "zero_action"
FIELDS = ("env", "policy", "seed", "episode", "return", "length")


def zero_action_episodes(env_cfg, seed: int, episodes: int) -> list[tuple[float, int]]:
    """(true return, length) of ``episodes`` zero-action episodes on the eval env of a run of ``seed``."""
    env = make_env(env_cfg, seed=seed + EVAL_SEED_OFFSET, num_envs=1)
    zero = env.action_spec.zero()

    def policy(td):
        return td.set("action", zero.clone())

    out = []
    try:
        for _ in range(episodes):
            td = env.rollout(env_cfg.max_episode_steps, policy, break_when_any_done=True)
            out.append((td["next", "dense_reward"].sum().item(), td.numel()))
    finally:
        env.close()
    return out


def rows_of(run_dir: Path, seeds) -> list[dict]:
    cfg, _notes = load_saved(Path(run_dir) / "config.yaml")
    env_cfg = OmegaConf.to_object(cfg.env)
    rows = []
    for seed in seeds:
        for episode, (ret, length) in enumerate(zero_action_episodes(env_cfg, seed, cfg.eval_episodes)):
            rows.append(
                {"env": cfg.env.name, "policy": POLICY, "seed": seed, "episode": episode, "return": f"{ret:.4f}",
                 "length": length}
            )  # fmt: skip
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--runs", nargs="+", type=Path, default=DEFAULT_RUNS, help="run directories (config.yaml)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="run seeds (default 0 1 2)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"CSV to write (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    missing = [str(r) for r in args.runs if not (r / "config.yaml").is_file()]
    if missing:
        parser.error(f"no config.yaml in: {', '.join(missing)}")
    rows = [row for run in args.runs for row in rows_of(run, args.seeds)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    for env in dict.fromkeys(row["env"] for row in rows):
        mine = [row for row in rows if row["env"] == env]
        per_seed = [np.mean([float(r["return"]) for r in mine if r["seed"] == s]) for s in args.seeds]
        lengths = [r["length"] for r in mine]
        print(
            f"{env}: zero action {np.mean(per_seed):.1f} ± {np.std(per_seed):.1f} over seeds "
            f"({' / '.join(f'{v:.1f}' for v in per_seed)}), episode length {min(lengths)}-{max(lengths)}"
        )
    print(f"wrote {args.out} ({len(rows)} episodes)")


if __name__ == "__main__":
    main()
