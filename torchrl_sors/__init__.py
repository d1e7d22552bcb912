"""torchrl_sors: Self-supervised Online Reward Shaping (SORS) as TorchRL components."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torchrl_sors.data.episode_index import CompleteEpisodes, EpisodeIndex, FlatSteps
    from torchrl_sors.data.group_sampler import TrajectoryGroupSampler
    from torchrl_sors.data.guidance_reward import GuidanceReward, TrajectoryStepSampler
    from torchrl_sors.data.pair_sampler import TrajectoryPairSampler
    from torchrl_sors.data.relabel_cache import RelabelCache
    from torchrl_sors.data.reward_relabel import RewardRelabel
    from torchrl_sors.data.subset_sampler import TrajectorySubsetSampler
    from torchrl_sors.envs.delayed_reward import DelayedReward
    from torchrl_sors.modules.reward_ensemble import REWARD_PRESETS, RewardEnsemble
    from torchrl_sors.objectives.preference_loss import PreferenceLoss
    from torchrl_sors.objectives.ranking import bradley_terry_loss, episode_returns, plackett_luce_loss
    from torchrl_sors.objectives.return_decomposition import ReturnDecompositionLoss
    from torchrl_sors.rewards.reward_learner import RewardLearner

__version__ = "0.1.0"

# Each public name is imported on first use (PEP 562), so `python -m torchrl_sors.train` can refuse a
# bad config before torch and torchrl load (about 4 s), and `import torchrl_sors` stays cheap.
_LAZY = {
    "CompleteEpisodes": "torchrl_sors.data.episode_index",
    "EpisodeIndex": "torchrl_sors.data.episode_index",
    "FlatSteps": "torchrl_sors.data.episode_index",
    "TrajectoryGroupSampler": "torchrl_sors.data.group_sampler",
    "GuidanceReward": "torchrl_sors.data.guidance_reward",
    "TrajectoryStepSampler": "torchrl_sors.data.guidance_reward",
    "TrajectoryPairSampler": "torchrl_sors.data.pair_sampler",
    "RelabelCache": "torchrl_sors.data.relabel_cache",
    "RewardRelabel": "torchrl_sors.data.reward_relabel",
    "DelayedReward": "torchrl_sors.envs.delayed_reward",
    "REWARD_PRESETS": "torchrl_sors.modules.reward_ensemble",
    "RewardEnsemble": "torchrl_sors.modules.reward_ensemble",
    "PreferenceLoss": "torchrl_sors.objectives.preference_loss",
    "bradley_terry_loss": "torchrl_sors.objectives.ranking",
    "episode_returns": "torchrl_sors.objectives.ranking",
    "plackett_luce_loss": "torchrl_sors.objectives.ranking",
    "ReturnDecompositionLoss": "torchrl_sors.objectives.return_decomposition",
    "TrajectorySubsetSampler": "torchrl_sors.data.subset_sampler",
    "RewardLearner": "torchrl_sors.rewards.reward_learner",
}

#: Names of earlier versions, still importable (with a DeprecationWarning): one name per idea now.
RENAMED = {"EpisodeStepSampler": "TrajectoryStepSampler", "EpisodeSubsetSampler": "TrajectorySubsetSampler"}


def __getattr__(name: str):
    if name in RENAMED:
        import warnings

        warnings.warn(f"torchrl_sors.{name} is now {RENAMED[name]}", DeprecationWarning, stacklevel=2)
        return __getattr__(RENAMED[name])
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value  # later lookups skip this function
        return value
    raise AttributeError(f"module 'torchrl_sors' has no attribute {name!r}")


__all__ = [
    "DelayedReward",
    "TrajectoryPairSampler",
    "RewardEnsemble",
    "REWARD_PRESETS",
    "PreferenceLoss",
    "RewardRelabel",
    "RelabelCache",
    "RewardLearner",
    "episode_returns",
    "bradley_terry_loss",
    "EpisodeIndex",
    "CompleteEpisodes",
    "FlatSteps",
    "TrajectoryStepSampler",
    "GuidanceReward",
    "TrajectorySubsetSampler",
    "ReturnDecompositionLoss",
    "TrajectoryGroupSampler",
    "plackett_luce_loss",
]


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
