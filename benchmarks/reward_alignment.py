"""How well a finished SORS run's learned reward matches the true dense reward, from its checkpoint.

Usage::

    python benchmarks/reward_alignment.py RUN_DIR [RUN_DIR ...] [--episodes 200]

For each run directory of ``algo=sors`` (``config.yaml`` + ``checkpoints/latest``) this loads the
latest checkpoint through the trainer (the stored episodes and r_theta exactly as the run left them)
and prints, over the newest ``--episodes`` complete stored episodes:

- ``tau``: Kendall tau of learned against true episode returns (what the pair labels ask for; the
  run's ``reward/kendall_tau`` is the same over its 50 newest episodes);
- ``step r``: the Pearson correlation of r_theta(s, a) with the dense per-step reward over all their
  steps;
- ``within r``: the same after subtracting each episode's mean from both, i.e. whether r_theta ranks
  the steps *inside* an episode like the dense reward does (the shaping SAC benefits from, beyond
  the episode ordering the loss trains);
- the learned reward's mean and std per step, against the dense reward's.

Nothing is trained and nothing in the run directory is written (the checkpoint is loaded from a
temporary copy of it). This is an analysis of committed results, not a speed benchmark.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import torch
from omegaconf import OmegaConf

from torchrl_sors.config import RewardSource, apply_preset
from torchrl_sors.rewards.diagnostics import latest_episode_steps
from torchrl_sors.rewards.offline import quality
from torchrl_sors.saved_config import load_saved
from torchrl_sors.trainer import Trainer
from torchrl_sors.trainer.checkpoint import latest_checkpoint


def restore(run_dir: Path, tmp: Path, *, sors_only: bool = True) -> Trainer:
    """The run's trainer, restored from a copy of its latest checkpoint (the run dir stays untouched)."""
    cfg = apply_preset(OmegaConf.to_object(load_saved(run_dir / "config.yaml")[0]))
    if sors_only and cfg.reward.source != RewardSource.sors:
        raise SystemExit(f"{run_dir}: reward source {cfg.reward.source.value}, not sors: no learned reward to align")
    checkpoint = latest_checkpoint(run_dir / "checkpoints")
    if checkpoint is None:
        raise SystemExit(f"{run_dir}: no checkpoint under {run_dir / 'checkpoints'}")
    shutil.copytree(checkpoint, tmp / "checkpoints" / checkpoint.name)
    (tmp / "checkpoints" / "latest").write_text(checkpoint.name)
    cfg.logger.wandb, cfg.num_threads = "disabled", 1
    return Trainer(cfg, tmp)


@torch.no_grad()
def alignment(trainer: Trainer, episodes: int) -> dict[str, float]:
    """Kendall tau of episode returns and step / within-episode correlations of r_theta with the dense reward."""
    steps, episode_id, n = latest_episode_steps(trainer.reward, trainer.storage, episodes)
    learned = trainer.reward.step_rewards(steps).double()
    true = steps["next", "dense_reward"].reshape(-1).double()
    return {
        "episodes": n,
        "steps": int(learned.numel()),
        **quality(learned, true, episode_id),  # tau, step_r, within_r, scale (as the offline benchmark)
        "learned_mean": float(learned.mean()),
        "learned_std": float(learned.std()),
        "true_mean": float(true.mean()),
        "true_std": float(true.std()),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories of algo=sors with checkpoints")
    parser.add_argument("--episodes", type=int, default=200, help="newest complete episodes to use (default 200)")
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error(f"--episodes {args.episodes}: need at least 2 episodes to rank")
    torch.set_num_threads(1)
    print("| run | env steps | episodes | steps | tau | step r | within r | learned mean / std | dense mean / std |")
    print("|---|---|---|---|---|---|---|---|---|")
    for run_dir in args.runs:
        with tempfile.TemporaryDirectory() as tmp:
            trainer = restore(run_dir, Path(tmp))
            a = alignment(trainer, args.episodes)
            trainer.reward.learner.close()
        print(
            f"| {run_dir.name} | {trainer.env_steps} | {a['episodes']} | {a['steps']} | {a['tau']:.3f} "
            f"| {a['step_r']:.3f} | {a['within_r']:.3f} | {a['learned_mean']:.3f} / {a['learned_std']:.3f} "
            f"| {a['true_mean']:.2f} / {a['true_std']:.2f} |"
        )


if __name__ == "__main__":
    main()
