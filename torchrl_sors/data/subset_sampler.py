"""RRD's sampler: episodes of the shared storage, and for each a random subset of its steps.

Ren, Guo, Zhou, Peng: "Learning Long-Term Reward Redistribution via Randomized Return
Decomposition", ICLR 2022. What it draws feeds :class:`~torchrl_sors.ReturnDecompositionLoss`
(``objectives/return_decomposition.py``). The paper's draw: episodes uniformly, subsets without
replacement (the authors' code differs; see that module).
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers import Storage

from torchrl_sors.data._episode_layout import _subset_steps
from torchrl_sors.data.episode_index import EpisodeIndex

__all__ = ["TrajectorySubsetSampler"]


class TrajectorySubsetSampler(EpisodeIndex):
    """Draws episodes, and for each a random subset of its steps, for the RRD loss.

    Each sample (Ren, Guo, Zhou, Peng, ICLR 2022) is ``batch_size`` episodes drawn
    uniformly, with replacement, among the complete, intact episodes of the storage (the
    bookkeeping of :class:`~torchrl_sors.EpisodeIndex`), and for each a subset ``I`` of
    ``min(subset_size, T)`` of its ``T`` steps drawn uniformly without replacement: all its steps
    when it is shorter. The buffer's ``batch_size`` counts episodes.

    **Layout of a sample** (flat, ``[sum |I|]``; no padding): the drawn episodes one after the
    other, each subset in time order. Besides every stored entry of each step, the sampler adds:

    - ``"episode_id"`` (int64): the episode's position in the sample, ``0..batch_size - 1``.
    - ``"episode_return"`` (float32): the episode's (undiscounted) return of ``reward_key``.
    - ``"episode_length"`` (int64): ``T``, the episode's number of steps.
    - ``"subset_size"`` (int64): ``|I|``, the number of its steps in the sample.

    Keyword Args:
        subset_size (int): ``K``, the steps drawn per episode. Defaults to 64, the paper's.
        generator (torch.Generator, optional): the generator of the draws; ``None`` uses the
            buffer's, else torch's global one. Kept in :meth:`state_dict`. Defaults to ``None``.
        traj_key / done_key / reward_key / start_key (NestedKey): the bookkeeping entries, as in
            :class:`~torchrl_sors.EpisodeIndex`.

    Raises:
        RuntimeError: on :meth:`sample` while no complete episode is stored; see :attr:`ready`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> sampler = TrajectorySubsetSampler(subset_size=3)
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler, batch_size=4)
        >>> steps = TensorDict(  # episodes of 2 and 5 steps, returns 1.0 and 5.0
        ...     {"collector": {"traj_ids": torch.tensor([0, 0, 1, 1, 1, 1, 1])},
        ...      "next": {"reward": torch.tensor([[0.0], [1.0], [1.0], [1.0], [1.0], [1.0], [1.0]]),
        ...               "done": torch.tensor([[False], [True], [False], [False], [False], [False], [True]])}},
        ...     batch_size=[7])
        >>> _ = rb.extend(steps)
        >>> batch = rb.sample()                                   # 4 episodes, drawn with replacement
        >>> sizes = torch.bincount(batch["episode_id"], minlength=4)  # |I| of each
        >>> first_steps = batch["episode_id"].diff(prepend=torch.tensor([-1])) != 0
        >>> torch.equal(sizes, batch["episode_length"][first_steps].clamp(max=3))  # 3 of 5 steps, both of 2
        True
        >>> all(batch["index"][batch["episode_id"] == e].unique().numel() == sizes[e] for e in range(4))  # distinct
        True
    """

    _file_name = "episode_subset_sampler.pt"

    def __init__(
        self,
        *,
        subset_size: int = 64,
        generator: torch.Generator | None = None,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        reward_key: NestedKey = ("next", "reward"),
        start_key: NestedKey | None = "step_count",
    ):
        if isinstance(subset_size, bool) or not isinstance(subset_size, int) or subset_size < 1:
            raise ValueError(f"TrajectorySubsetSampler: subset_size={subset_size!r} must be a positive integer.")
        self.subset_size = subset_size
        super().__init__(
            generator=generator, traj_key=traj_key, done_key=done_key, reward_key=reward_key, start_key=start_key
        )

    def sample(self, storage: Storage, batch_size: int):
        with self.lock:
            lengths, returns = self.complete_episodes()
            if lengths.numel() == 0:
                raise RuntimeError(
                    f"{type(self).__name__}: no complete episode is stored; subsets are drawn only from "
                    "complete episodes. Check `sampler.ready` before sampling."
                )
            gen = self._draw_generator()
            device = gen.device if gen else "cpu"
            episodes = torch.randint(lengths.numel(), (batch_size,), generator=gen, device=device).cpu()
            length = lengths[episodes]
            episode_id, step, size = _subset_steps(length, self.subset_size, gen, device)  # without replacement
            index = self.step_rows(episodes[episode_id], step)
        info = {
            "episode_id": episode_id,
            "episode_return": returns[episodes][episode_id].float(),
            "episode_length": length[episode_id],
            "subset_size": size[episode_id],
        }
        return index, self._sample_info(info, storage)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(subset_size={self.subset_size}, episodes={self.num_episodes}, "
            f"open={len(self._open)})"
        )
