"""The reward network r_theta (an ensemble of small nets) and its CPU kernels (private)."""

from torchrl_sors.modules.reward_ensemble import REWARD_PRESETS, RewardEnsemble

__all__ = ["REWARD_PRESETS", "RewardEnsemble"]
