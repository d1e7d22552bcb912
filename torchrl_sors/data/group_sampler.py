"""Groups of k distinct whole episodes, with their sparse returns, drawn from a shared replay storage."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers import Storage

from torchrl_sors.data._episode_layout import _check_steps_per_episode, _check_subset_draw, _episode_steps, _subset_repr
from torchrl_sors.data.episode_index import EpisodeIndex

__all__ = ["TrajectoryGroupSampler"]


def _positive_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"TrajectoryGroupSampler: {name}={value!r} must be an integer >= {minimum}.")
    return value


class TrajectoryGroupSampler(EpisodeIndex):
    """Draws groups of ``group_size`` distinct complete episodes, for a listwise (Plackett-Luce) loss.

    The k-episode generalisation of :class:`~torchrl_sors.TrajectoryPairSampler`: each group holds
    ``group_size`` distinct episodes drawn uniformly among the stored complete episodes (a uniform
    random k-subset, in random order), and :class:`~torchrl_sors.PreferenceLoss` with
    ``group_size=k`` fits the order of each group by sparse return (Plackett 1975, Luce 1959).
    With ``group_size=2`` and the same generator it draws exactly the pairs of
    :class:`~torchrl_sors.TrajectoryPairSampler`. Bookkeeping (which episodes count), threading
    rules and saved state are those of :class:`~torchrl_sors.EpisodeIndex`; draw on another thread
    with :meth:`sample_groups` (draw and gather under :attr:`lock`).

    **Layout of a sample** (flat ``[T]``, all real steps, no padding): ``num_members`` blocks (one
    if ``num_members=None``), each of ``num_groups`` groups, each of ``group_size`` episodes, each of
    all its steps in time order. Besides the stored entries, per step:

    - ``"episode_id"`` (int64): the episode's position in the sample; group ``g`` is episodes
      ``g * k .. g * k + k - 1`` (``k`` = :attr:`group_size`).
    - ``"episode_return"`` (float32): its sparse return ``sum_t discount**t r_t`` of ``reward_key``.
    - ``"member_id"`` (int64, only with ``num_members``): the ensemble member whose block it is.

    Keyword Args:
        num_groups (int): groups per sample (per member); the buffer's ``batch_size`` counts groups
            and must equal it. Defaults to 10.
        group_size (int): distinct episodes per group, k >= 2. Defaults to 4.
        num_members (int, optional): one independent set of groups per ensemble member; ``None``:
            one set shared by all members. Defaults to ``None``.
        steps_per_episode (int, optional): random steps of each episode, with ``"return_scale"``
            per step, as in :class:`~torchrl_sors.TrajectoryPairSampler`. ``None`` (default): whole episodes.
        subset_draw (str): ``"uniform"`` (default) or ``"stratified"`` (one step per stratum,
            weighted by its length), as in :class:`~torchrl_sors.TrajectoryPairSampler`.
        common_offsets (bool): with ``subset_draw="stratified"``, the same in-stratum fractions
            for all ``group_size`` episodes of a group. Defaults to ``False``.
        discount, generator, traj_key, done_key, reward_key, start_key: as in
            :class:`~torchrl_sors.EpisodeIndex`.

    Raises:
        RuntimeError: on :meth:`sample` while fewer than ``group_size`` complete episodes are
            stored; see :attr:`ready`.
        ValueError: on :meth:`sample` when a stored episode's sparse return is not finite, naming it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> storage = LazyTensorStorage(100)
        >>> sampler = TrajectoryGroupSampler(num_groups=2, group_size=3)
        >>> rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=2)
        >>> steps = TensorDict(  # episodes of 1, 2 and 3 steps, with returns 1.0, 2.0 and 3.0
        ...     {"collector": {"traj_ids": torch.tensor([0, 1, 1, 2, 2, 2])},
        ...      "next": {"reward": torch.ones(6, 1),
        ...               "done": torch.tensor([[True], [False], [True], [False], [False], [True]])}},
        ...     batch_size=[6])
        >>> _ = rb.extend(steps)
        >>> sampler.ready, sampler.group_size
        (True, 3)
        >>> sample = rb.sample()
        >>> sample.batch_size   # 2 groups x (1 + 2 + 3) steps
        torch.Size([12])
        >>> returns = torch.zeros(6).scatter_(0, sample["episode_id"], sample["episode_return"])
        >>> returns.view(2, 3).sort(-1).values   # each group: the three episodes once each
        tensor([[1., 2., 3.],
                [1., 2., 3.]])
        >>> sampler.sample_groups(storage, keys=[("next", "reward")]).batch_size   # thread-safe draw
        torch.Size([12])
    """

    _file_name = "group_sampler.pt"

    def __init__(
        self,
        *,
        num_groups: int = 10,
        group_size: int = 4,
        num_members: int | None = None,
        discount: float = 1.0,
        generator: torch.Generator | None = None,
        steps_per_episode: int | None = None,
        subset_draw: str = "uniform",
        common_offsets: bool = False,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        reward_key: NestedKey = ("next", "reward"),
        start_key: NestedKey | None = "step_count",
    ):
        self.steps_per_episode = _check_steps_per_episode(type(self).__name__, steps_per_episode, discount)
        self.subset_draw, self.common_offsets = _check_subset_draw(
            type(self).__name__, steps_per_episode, subset_draw, common_offsets
        )
        self.num_groups = _positive_int("num_groups", num_groups)
        self.group_size = _positive_int("group_size", group_size, 2)
        self.num_members = None if num_members is None else _positive_int("num_members", num_members)
        super().__init__(
            discount=discount,
            generator=generator,
            traj_key=traj_key,
            done_key=done_key,
            reward_key=reward_key,
            start_key=start_key,
        )

    @property
    def min_episodes(self) -> int:  # what `ready` asks for: one group's worth
        return self.group_size

    def _draw_distinct(self, n: int, groups: int) -> torch.Tensor:
        """``[groups, k]`` positions in ``0..n-1``, distinct within a row, uniform over ordered k-subsets."""
        gen = self._draw_generator()
        device = gen.device if gen is not None else "cpu"
        chosen = torch.empty(groups, 0, dtype=torch.int64, device=device)
        for j in range(self.group_size):
            # uniform among the n - j positions not chosen yet: the x-th of them, skipping the
            # chosen ones in increasing order (for k = 2, TrajectoryPairSampler's draw)
            x = torch.randint(n - j, (groups,), generator=gen, device=device)
            for taken in chosen.sort(-1).values.unbind(-1):
                x += x >= taken
            chosen = torch.cat([chosen, x[:, None]], -1)
        return chosen.cpu()

    def sample(self, storage: Storage, batch_size: int):
        name, k = type(self).__name__, self.group_size
        if batch_size != self.num_groups:
            raise ValueError(
                f"{name}: the replay buffer asked for batch_size={batch_size}, but the sampler draws "
                f"num_groups={self.num_groups} groups; build the buffer with batch_size=sampler.num_groups."
            )
        with self.lock:
            stored = self._episodes_to_draw(storage, "A group's order")
            n = stored.lengths.numel()
            if n < k:
                raise RuntimeError(
                    f"{name}: {n} complete episode(s) stored; groups of group_size={k} distinct episodes "
                    f"need at least {k}. Check `sampler.ready` before sampling."
                )
            episodes = self._draw_distinct(n, self.num_groups * (self.num_members or 1)).reshape(-1)
            index, episode_id, scale = _episode_steps(self, episodes, stored.lengths, self._draw_generator(), k)
        info = {"episode_id": episode_id, "episode_return": stored.returns[episodes][episode_id].float()}
        if scale is not None:
            info["return_scale"] = scale
        if self.num_members is not None:
            info["member_id"] = episode_id // (k * self.num_groups)
        return index, self._sample_info(info, storage)

    def sample_groups(self, storage: Storage, *, keys: list[NestedKey] | None = None) -> TensorDictBase:
        """One sample of groups, drawn and gathered under :attr:`lock` (only ``keys`` of each step if given)."""
        return self.draw(storage, self.num_groups, keys=keys)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_groups={self.num_groups}, group_size={self.group_size}, "
            f"num_members={self.num_members}{_subset_repr(self)}, episodes={self.num_episodes}, open={len(self._open)})"
        )
