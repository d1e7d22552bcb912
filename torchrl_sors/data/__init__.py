"""Replay-buffer pieces over the one shared storage: the episode index and its samplers (pairs,
groups, IRCR's steps, RRD's step subsets), and the transforms that give a batch the learned reward."""

from torchrl_sors.data.episode_index import CompleteEpisodes, EpisodeIndex, FlatSteps
from torchrl_sors.data.group_sampler import TrajectoryGroupSampler
from torchrl_sors.data.guidance_reward import GuidanceReward, TrajectoryStepSampler
from torchrl_sors.data.pair_sampler import TrajectoryPairSampler
from torchrl_sors.data.relabel_cache import RelabelCache
from torchrl_sors.data.reward_relabel import RewardRelabel
from torchrl_sors.data.subset_sampler import TrajectorySubsetSampler

__all__ = [
    "CompleteEpisodes",
    "EpisodeIndex",
    "TrajectoryStepSampler",
    "FlatSteps",
    "GuidanceReward",
    "RelabelCache",
    "RewardRelabel",
    "TrajectoryGroupSampler",
    "TrajectoryPairSampler",
    "TrajectorySubsetSampler",
]
