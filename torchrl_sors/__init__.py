"""torchrl_sors: Self-supervised Online Reward Shaping (SORS) as TorchRL components."""

from torchrl_sors.data.episode_index import CompleteEpisodes, EpisodeIndex, FlatSteps
from torchrl_sors.data.group_sampler import TrajectoryGroupSampler
from torchrl_sors.data.guidance_reward import GuidanceReward, TrajectoryStepSampler
from torchrl_sors.data.pair_sampler import TrajectoryPairSampler
from torchrl_sors.data.relabel_cache import RelabelCache
from torchrl_sors.data.reward_relabel import RewardRelabel
from torchrl_sors.envs.delayed_reward import DelayedReward
from torchrl_sors.modules.reward_ensemble import REWARD_PRESETS, RewardEnsemble
from torchrl_sors.objectives.preference_loss import PreferenceLoss
from torchrl_sors.objectives.ranking import bradley_terry_loss, episode_returns, plackett_luce_loss
from torchrl_sors.objectives.return_decomposition import ReturnDecompositionLoss, TrajectorySubsetSampler
from torchrl_sors.rewards.reward_learner import RewardLearner

__version__ = "0.1.0"

#: Names of earlier versions, still importable (with a DeprecationWarning): one name per idea now.
RENAMED = {"EpisodeStepSampler": "TrajectoryStepSampler", "EpisodeSubsetSampler": "TrajectorySubsetSampler"}


def __getattr__(name: str):
    if name in RENAMED:
        import warnings

        warnings.warn(f"torchrl_sors.{name} is now {RENAMED[name]}", DeprecationWarning, stacklevel=2)
        return globals()[RENAMED[name]]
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
