"""Losses: the preference (ranking) loss of SORS and RRD's return decomposition (its sampler is in data/)."""

from torchrl_sors.objectives.preference_loss import PreferenceLoss
from torchrl_sors.objectives.ranking import bradley_terry_loss, episode_returns, plackett_luce_loss
from torchrl_sors.objectives.return_decomposition import ReturnDecompositionLoss

__all__ = [
    "PreferenceLoss",
    "ReturnDecompositionLoss",
    "bradley_terry_loss",
    "episode_returns",
    "plackett_luce_loss",
]
