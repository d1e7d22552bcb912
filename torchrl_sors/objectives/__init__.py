"""Losses: the preference (ranking) loss of SORS and RRD's return decomposition."""

from torchrl_sors.objectives.preference_loss import PreferenceLoss
from torchrl_sors.objectives.ranking import bradley_terry_loss, episode_returns, plackett_luce_loss
from torchrl_sors.objectives.return_decomposition import EpisodeSubsetSampler, ReturnDecompositionLoss

__all__ = [
    "EpisodeSubsetSampler",
    "PreferenceLoss",
    "ReturnDecompositionLoss",
    "bradley_terry_loss",
    "episode_returns",
    "plackett_luce_loss",
]
