"""``reward=ircr``: IRCR's guidance reward as a reward source (Gangwani, Zhou, Peng, NeurIPS 2020)."""

from __future__ import annotations

from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import Storage

from torchrl_sors.data.guidance_reward import GuidanceReward, TrajectoryStepSampler
from torchrl_sors.rewards.base import RewardSource

__all__ = ["IRCRReward"]


class IRCRReward(RewardSource):
    """The agent samples steps of complete stored episodes only (:class:`~torchrl_sors.TrajectoryStepSampler`),
    each credited with its episode's min-max normalised return (:class:`~torchrl_sors.GuidanceReward`).
    Nothing is learned; the agent may update once a complete episode is stored. The sampler's
    state is part of the agent buffer's, so it needs no entry of its own in the checkpoint.

    Examples:
        >>> from torchrl.data import LazyTensorStorage
        >>> source = IRCRReward()
        >>> buffer = source.agent_buffer(LazyTensorStorage(10))
        >>> source.key, source.ready  # no complete episode stored yet
        ('guidance_reward', False)
    """

    key = "guidance_reward"

    def __init__(self):
        self.sampler = TrajectoryStepSampler()

    def agent_buffer(self, storage: Storage) -> TensorDictReplayBuffer:
        buffer = TensorDictReplayBuffer(storage=storage, sampler=self.sampler)
        buffer.append_transform(GuidanceReward(self.sampler))
        return buffer

    @property
    def ready(self) -> bool:
        return self.sampler.ready

    def episode_indexes(self) -> list:
        return [self.sampler]
