"""The agent protocol: what the trainer asks of the learner it trains on a reward source's batches.

An agent has a deterministic ``actor`` (evaluation), a ``collect_policy`` (exploration; the
collectors call it), counts its ``updates`` and runs one round of updates on batches it draws
through ``sample(batch_size)``. The trainer calls these and never asks which agent it holds; a
new agent is a subclass in its own module (see ``CONTRIBUTING.md``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase

__all__ = ["Agent", "check_finite"]

Sample = Callable[[int], TensorDictBase]


def check_finite(what: str, params) -> None:
    """Raises ``FloatingPointError`` naming ``what`` if a parameter holds a NaN or an infinity."""
    if not all(torch.isfinite(p).all() for p in params):
        raise FloatingPointError(f"non-finite {what}")


class Agent:
    """The learner of a run: :class:`~torchrl_sors.agents.SACAgent` or :class:`~torchrl_sors.agents.TD3Agent`.

    Attributes: ``actor`` (deterministic policy, for evaluation), ``collect_policy`` (the
    exploring policy that collects), ``updates`` (updates so far; checkpointed as ``agent_updates``).
    """

    actor: torch.nn.Module
    collect_policy: torch.nn.Module
    updates: int = 0

    def update_round(self, sample: Sample) -> dict[str, float]:
        """One round of updates, each on a batch from ``sample(batch_size)``; returns metrics."""
        raise NotImplementedError

    def begin_session(self) -> None:
        """Called when training (re)starts in this process; SAC times its first, compiling update apart."""

    def parameters(self):
        raise NotImplementedError

    def checkpoint_state(self) -> dict:
        """Entries merged into the trainer's checkpoint."""
        raise NotImplementedError

    def load_checkpoint_state(self, state: dict) -> None:
        """Restores from the trainer's checkpoint (the whole checkpoint dict)."""
        raise NotImplementedError
