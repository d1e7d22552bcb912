"""The reward-source protocol: what the trainer asks of whatever gives the agent its reward.

A reward source decides the agent's buffer over the run's one storage (its sampler and
transforms), which ``("next", key)`` entry the agent's batches carry, when the agent may start
updating, and what it learns itself on its schedule. The trainer calls these methods and never
asks which source it holds; a new source is a subclass in its own module and a YAML in
``conf/reward/`` (see ``CONTRIBUTING.md``). The methods' defaults are those of an env reward, which
learns nothing.
"""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import Storage

__all__ = ["RewardSource", "crossed"]


def crossed(before: int, after: int, interval: int) -> bool:
    """Whether a multiple of ``interval`` lies in ``(before, after]``."""
    return after // interval > before // interval


class RewardSource:
    """What an agent learns from, and how it is kept up to date (the base: an env reward entry).

    Subclasses set the class attribute ``key`` (known before the source is built: the agent,
    built first, reads it) and override what they need. ``updates`` counts the source's own SGD
    steps (0 for an env reward); it is checkpointed by the trainer as ``reward_updates``.

    Examples:
        >>> from torchrl.data import LazyTensorStorage
        >>> from torchrl_sors.rewards import DenseEnvReward
        >>> source = DenseEnvReward()
        >>> buffer = source.agent_buffer(LazyTensorStorage(10))
        >>> source.key, source.ready, source.update(0, 50), source.state_dict()
        ('dense_reward', True, {}, {})
    """

    key: str = "reward"
    updates: int = 0

    def agent_buffer(self, storage: Storage) -> TensorDictReplayBuffer:
        """The agent's buffer over ``storage``: uniform transitions unless the source needs more."""
        return TensorDictReplayBuffer(storage=storage)  # batch sizes given per sample

    def write_lock(self):
        """Taken around every write to the storage (a reward learner on another thread reads it)."""
        return contextlib.nullcontext()

    def written(self, index: torch.Tensor) -> None:
        """The storage rows ``index`` were just written (replaced, once the storage is full)."""

    @property
    def ready(self) -> bool:
        """Whether the agent's batches carry a usable reward, so that the agent may update."""
        return True

    def update(self, before: int, after: int) -> dict[str, float]:
        """Called after each collected batch past warm-up (env steps ``before`` -> ``after``): the
        source's own learning on its schedule. Returns metrics to log (``reward/...``)."""
        return {}

    def sample(self, buffer: TensorDictReplayBuffer, batch_size: int) -> TensorDictBase:
        """``batch_size`` transitions for the agent, with the reward under ``("next", key)``."""
        return buffer.sample(batch_size=batch_size)

    def episode_indexes(self) -> list:
        """The episode bookkeepings over the storage (their open episodes are dropped on restarts)."""
        return []

    def counters(self) -> dict[str, float]:
        """Counters logged with the training metrics (``counters/...``)."""
        return {}

    def state_dict(self) -> dict:
        """Entries merged into the trainer's checkpoint."""
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Restores from the trainer's checkpoint (the whole checkpoint dict)."""

    def close(self) -> None:
        """Ends background work (a reward learner's thread)."""
