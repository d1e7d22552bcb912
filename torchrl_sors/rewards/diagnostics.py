"""Reward-learning diagnostics: does r_theta order trajectories as the true reward does?"""

from __future__ import annotations

import torch
from torchrl.data.replay_buffers import Storage

from torchrl_sors.objectives.preference_loss import episode_returns

__all__ = ["kendall_tau", "latest_episode_steps", "reward_diagnostics"]


def kendall_tau(x: torch.Tensor, y: torch.Tensor) -> float:
    """Kendall's tau-b rank correlation of two 1-D tensors (ties handled); nan if undefined.

    Written by hand (O(n^2), vectorised) because neither torch nor TorchRL has it and SciPy is not
    a dependency; n is a few dozen episodes here.

    Examples:
        >>> kendall_tau(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([10.0, 20.0, 30.0]))
        1.0
        >>> kendall_tau(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([3.0, 2.0, 1.0]))
        -1.0
    """
    if x.shape != y.shape or x.dim() != 1:
        raise ValueError(
            f"kendall_tau: expected two 1-D tensors of equal size, got {tuple(x.shape)} and {tuple(y.shape)}."
        )
    dx = torch.sign(x[:, None] - x[None, :]).triu(1)
    dy = torch.sign(y[:, None] - y[None, :]).triu(1)
    denom = torch.sqrt((dx != 0).sum().double() * (dy != 0).sum().double())
    if denom == 0:
        return float("nan")
    return float((dx * dy).sum() / denom)


def latest_episode_steps(reward, storage: Storage, episodes: int):
    """The steps of the ``episodes`` newest complete stored episodes, gathered under the episode
    bookkeeping's lock: ``(steps, episode_id, n)``, ``episode_id`` (0 = the oldest of the ``n``)
    on the steps' device."""
    (index_of,) = reward.episode_indexes()
    with index_of.lock:
        index, episode_id, _ = index_of.latest_episodes(episodes)
        steps = storage[index]
    n = int(episode_id.max()) + 1
    return steps, episode_id.to(steps.device or "cpu"), n  # the bookkeeping is on the CPU


@torch.no_grad()
def reward_diagnostics(reward, storage: Storage, episodes: int) -> dict[str, float]:
    """Kendall tau between learned and true returns of the ``episodes`` newest complete episodes,
    and the learned reward's per-step mean and std over their steps."""
    steps, episode_id, n = latest_episode_steps(reward, storage, episodes)
    learned = reward.step_rewards(steps)
    true = steps["next", "dense_reward"].reshape(-1)
    tau = kendall_tau(episode_returns(learned, episode_id, n), episode_returns(true, episode_id, n))
    return {
        "reward/kendall_tau": tau,
        "reward/learned_mean": learned.mean().item(),
        "reward/learned_std": learned.std().item(),
    }
