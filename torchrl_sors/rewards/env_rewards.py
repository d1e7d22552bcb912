"""The env's own rewards as reward sources: the delayed reward the agent is paid, and the dense one (an oracle)."""

from __future__ import annotations

from torchrl_sors.rewards.base import RewardSource

__all__ = ["DelayedEnvReward", "DenseEnvReward"]


class DelayedEnvReward(RewardSource):
    """``reward=delayed``: the env's delayed reward (``"reward"``), the paper's SAC baseline.

    Examples:
        >>> DelayedEnvReward().key
        'reward'
    """

    key = "reward"


class DenseEnvReward(RewardSource):
    """``reward=dense``: the true per-step reward that :class:`~torchrl_sors.DelayedReward` keeps
    under ``"dense_reward"``, the paper's oracle line.

    Examples:
        >>> DenseEnvReward().key
        'dense_reward'
    """

    key = "dense_reward"
