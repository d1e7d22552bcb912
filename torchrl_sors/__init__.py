"""torchrl_sors: Self-supervised Online Reward Shaping (SORS) as TorchRL components."""

from torchrl_sors.chunked_reward import chunked_member_rewards
from torchrl_sors.delayed_reward import DelayedReward
from torchrl_sors.episode_index import CompleteEpisodes, EpisodeIndex, FlatSteps
from torchrl_sors.group_sampler import TrajectoryGroupSampler
from torchrl_sors.ircr import EpisodeStepSampler, GuidanceReward
from torchrl_sors.pair_sampler import TrajectoryPairSampler
from torchrl_sors.preference_loss import PreferenceLoss, bradley_terry_loss, episode_returns, plackett_luce_loss
from torchrl_sors.relabel_cache import RelabelCache
from torchrl_sors.reward_ensemble import REWARD_PRESETS, RewardEnsemble
from torchrl_sors.reward_learner import RewardLearner
from torchrl_sors.reward_relabel import RewardRelabel
from torchrl_sors.rrd import EpisodeSubsetSampler, ReturnDecompositionLoss

__version__ = "0.1.0"

__all__ = [
    "DelayedReward",
    "TrajectoryPairSampler",
    "RewardEnsemble",
    "REWARD_PRESETS",
    "PreferenceLoss",
    "RewardRelabel",
    "RelabelCache",
    "RewardLearner",
    "chunked_member_rewards",
    "episode_returns",
    "bradley_terry_loss",
    "EpisodeIndex",
    "CompleteEpisodes",
    "FlatSteps",
    "EpisodeStepSampler",
    "GuidanceReward",
    "EpisodeSubsetSampler",
    "ReturnDecompositionLoss",
    "TrajectoryGroupSampler",
    "plackett_luce_loss",
]
