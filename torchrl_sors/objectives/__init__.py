"""Losses: the preference (ranking) loss of SORS and RRD's return decomposition."""

from torchrl_sors.objectives.preference_loss import PreferenceLoss
from torchrl_sors.objectives.ranking import bradley_terry_loss, episode_returns, plackett_luce_loss
from torchrl_sors.objectives.return_decomposition import ReturnDecompositionLoss, TrajectorySubsetSampler

__all__ = [
    "TrajectorySubsetSampler",
    "PreferenceLoss",
    "ReturnDecompositionLoss",
    "bradley_terry_loss",
    "episode_returns",
    "plackett_luce_loss",
]
