"""Pairs of whole episodes, labelled by sparse return, drawn from a shared replay storage."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers import Storage

from torchrl_sors.data import episode_index as episode_index
from torchrl_sors.data._episode_layout import _check_steps_per_episode, _check_subset_draw, _episode_steps, _subset_repr
from torchrl_sors.data.episode_index import EpisodeIndex

__all__ = ["TrajectoryPairSampler"]


def _read(storage: Storage, index: torch.Tensor, keys: list) -> TensorDictBase:
    """Reads only ``keys`` of the rows ``index``, on the CPU: the sampler's one read of the storage.

    The pair sampler reads through this module-level name (see ``_read_stored``), so that code
    which wraps it here, e.g. to count the rows its bookkeeping reads, keeps working.
    """
    return episode_index._read(storage, index, keys, "TrajectoryPairSampler")


class TrajectoryPairSampler(EpisodeIndex):
    """Draws pairs of distinct complete episodes from a storage, labelled by their sparse return.

    This is the data side of SORS (Memarian, Goo et al., IROS 2021, Sec. V): every episode the agent
    experienced is kept, and pairs of whole episodes are labelled by which one has the higher
    sparse (environment) return. It shares its storage with the SAC transition buffer, so each step
    is held once in memory::

        storage = LazyTensorStorage(N)
        sac_rb = TensorDictReplayBuffer(storage=storage, batch_size=100)
        sampler = TrajectoryPairSampler(num_pairs=10, num_members=4)
        pair_rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=sampler.num_pairs)

    Build ``pair_rb`` before the first write (its sampler learns about episodes as they are
    written; over a storage already written it raises) and extend only one of the buffers, with
    flat steps: ``sac_rb.extend(batch.reshape(-1))``, or build the buffer you extend with
    ``transform=FlatSteps()`` (:class:`~torchrl_sors.data.episode_index.FlatSteps`), which writes a
    batched env's ``[num_envs, T]`` rollouts flat, e.g. from ``Collector(..., replay_buffer=sac_rb)``,
    and refuses a bad write before anything is stored. The pair buffer's ``batch_size`` counts
    pairs and must equal ``num_pairs``.

    Which episodes count (complete, intact, seen from their first step), the threading rules and
    the saved state are those of :class:`~torchrl_sors.EpisodeIndex`, the bookkeeping this class
    adds pair drawing to. For pairs drawn on one thread while another writes, draw with
    :meth:`sample_pairs` (draw and gather under :attr:`lock`) and write under that lock, or call
    :meth:`share_lock` once.

    **Layout of a sample** (flat, ``[T]`` with ``T`` the total number of real steps; no padding):
    ``num_members`` blocks (one if ``num_members=None``), each of ``num_pairs`` pairs, each of two
    episodes, each of all its steps in time order. Besides every stored entry of each step
    (observation, action, ...), the sampler adds per step:

    - ``"episode_id"`` (int64): the episode's position in the sample, ``0..2 * pairs - 1``; pair
      ``i`` is episodes ``2i`` (first) and ``2i + 1`` (second).
    - ``"episode_return"`` (float32): that episode's sparse return, ``sum_t discount**t r_t`` of
      ``reward_key``.
    - ``"pair_label"`` (float32): 1 if the pair's first episode has the higher return, 0 if lower,
      0.5 on a tie.
    - ``"member_id"`` (int64, only with ``num_members``): the ensemble member whose block it is.

    With ``steps_per_episode=K`` each episode contributes ``min(K, T)`` distinct steps drawn
    uniformly (in time order) instead of all ``T``, and every step carries ``"return_scale"``
    (float32) ``T / min(K, T)``: :class:`~torchrl_sors.PreferenceLoss` then predicts each return as
    that scale times the subset's reward sum, an unbiased estimate of the full sum (RRD's estimator,
    Ren et al., ICLR 2022; T-REX trains on snippets). A pair sample then has at most ``2 K`` steps
    per pair instead of two whole episodes.

    With ``subset_draw="stratified"`` (and ``steps_per_episode=K``) each episode of ``T > K`` steps
    is cut into ``K`` equal strata (boundaries ``floor(i T / K)``), one uniform step is drawn in each,
    and ``"return_scale"`` is that step's stratum length: the weights add up to ``T`` and the
    weighted sum is again unbiased, with less variance than ``K`` uniform steps when the reward
    changes smoothly along the episode; an episode of at most ``K`` steps gives all its steps,
    weight 1. ``common_offsets=True`` draws one uniform ``u_i`` per stratum index for both
    episodes of a pair (step ``start_i + floor(u_i len_i)`` of each), so their estimates err together.

    Keyword Args:
        num_pairs (int): pairs per sample (per member). Defaults to 10, the paper's.
        num_members (int, optional): draw one independent set of pairs per ensemble member (the
            authors' code). ``None``: one set shared by all members. Defaults to ``None``.
        discount (float): discount of the sparse return used for the label: 1 in the authors'
            code; the paper orders trajectories by their discounted return (Sec. III, Eq. 1), so
            ``preset=paper`` uses ``agent.gamma`` here and in :class:`~torchrl_sors.PreferenceLoss`.
            Defaults to 1.0.
        generator (torch.Generator, optional): the generator of the pair draws; ``None`` uses
            torch's global one. Kept in :meth:`state_dict`. Defaults to ``None``.
        steps_per_episode (int, optional): draw this many random steps of each episode (see
            above); needs ``discount=1``. ``None`` (default): whole episodes, the paper's.
        subset_draw (str): how those steps are drawn: ``"uniform"`` (default: ``K`` distinct
            uniform steps, scale ``T / K``) or ``"stratified"`` (one step per stratum, weighted by
            its length); ``"stratified"`` needs ``steps_per_episode``.
        common_offsets (bool): with ``subset_draw="stratified"``, the same in-stratum fractions
            for both episodes of a pair. Defaults to ``False``.
        traj_key / done_key / reward_key (NestedKey): stored entries of the trajectory id, the
            episode end and the sparse (delayed) reward.
        start_key (NestedKey, optional): stored entry that marks an episode's first step (see
            :class:`~torchrl_sors.EpisodeIndex`); ``None`` turns start detection off. Defaults to
            ``"step_count"``.

    Raises:
        RuntimeError: on :meth:`sample` while fewer than two complete episodes are stored; see
            :attr:`ready` and :attr:`num_episodes`.
        ValueError: on :meth:`sample` when a stored episode's sparse return is not finite (a NaN
            env reward would compare false in every label), naming the episode.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> storage = LazyTensorStorage(100)
        >>> sampler = TrajectoryPairSampler(num_pairs=3)
        >>> rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=3)
        >>> steps = TensorDict(  # episodes of 2 and 3 steps, with returns 1.0 and 3.0
        ...     {"collector": {"traj_ids": torch.tensor([0, 0, 1, 1, 1])},
        ...      "next": {"reward": torch.tensor([[0.0], [1.0], [1.0], [1.0], [1.0]]),
        ...               "done": torch.tensor([[False], [True], [False], [False], [True]])}},
        ...     batch_size=[5])
        >>> _ = rb.extend(steps)
        >>> sampler.num_episodes
        2
        >>> sample = rb.sample()
        >>> sample.batch_size   # 3 pairs x (2 + 3) steps
        torch.Size([15])
        >>> first = sample["episode_id"] % 2 == 0      # steps of each pair's first episode
        >>> bool(((sample["episode_return"][first] == 3.0) == (sample["pair_label"][first] == 1.0)).all())
        True
        >>> sampler.sample_pairs(storage, keys=[("next", "reward")]).batch_size   # thread-safe draw
        torch.Size([15])
    """

    min_episodes = 2
    _file_name = "pair_sampler.pt"  # the name checkpoints were written under

    def __init__(
        self,
        *,
        num_pairs: int = 10,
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
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, int) or num_pairs < 1:
            raise ValueError(f"TrajectoryPairSampler: num_pairs={num_pairs!r} must be a positive integer.")
        if num_members is not None and (
            isinstance(num_members, bool) or not isinstance(num_members, int) or num_members < 1
        ):
            raise ValueError(f"TrajectoryPairSampler: num_members={num_members!r} must be a positive integer or None.")
        self.num_pairs = num_pairs
        self.num_members = num_members
        super().__init__(
            discount=discount,
            generator=generator,
            traj_key=traj_key,
            done_key=done_key,
            reward_key=reward_key,
            start_key=start_key,
        )

    def _read_stored(self, storage: Storage, index: torch.Tensor, keys: list) -> TensorDictBase:
        return _read(storage, index, keys)

    def sample(self, storage: Storage, batch_size: int):
        if batch_size != self.num_pairs:
            raise ValueError(
                f"TrajectoryPairSampler: the replay buffer asked for batch_size={batch_size}, but the "
                f"sampler draws num_pairs={self.num_pairs} pairs; a pair buffer's batch_size counts "
                "pairs: build it with batch_size=sampler.num_pairs."
            )
        with self.lock:
            stored = self._episodes_to_draw(storage, "A pair label")
            n = stored.lengths.numel()
            if n < 2:
                raise RuntimeError(
                    f"TrajectoryPairSampler: {n} complete episode(s) stored; pairs need at "
                    "least 2. Check `sampler.ready` before sampling."
                )
            num_pairs = self.num_pairs * (self.num_members or 1)
            gen = self._draw_generator()
            first = torch.randint(n, (num_pairs,), generator=gen, device=gen.device if gen else "cpu")
            second = torch.randint(n - 1, (num_pairs,), generator=gen, device=first.device)
            second += second >= first  # distinct from `first`, uniform over the others
            episodes = torch.stack([first, second], -1).reshape(-1).cpu()
            index, episode_id, scale = _episode_steps(self, episodes, stored.lengths, gen)
        returns = stored.returns[episodes].view(-1, 2)
        label = torch.where(returns[:, 0] == returns[:, 1], 0.5, (returns[:, 0] > returns[:, 1]).double())
        info = {
            "episode_id": episode_id,
            "episode_return": returns.reshape(-1)[episode_id].float(),
            "pair_label": label[episode_id // 2].float(),
        }
        if scale is not None:
            info["return_scale"] = scale
        if self.num_members is not None:
            info["member_id"] = episode_id // (2 * self.num_pairs)
        return index, self._sample_info(info, storage)

    def sample_pairs(self, storage: Storage, *, keys: list[NestedKey] | None = None) -> TensorDictBase:
        """One sample of pairs, drawn and gathered under :attr:`lock` (safe beside writes that hold it).

        What ``pair_rb.sample()`` returns (without its ``"index"`` entry and transforms), but
        gathering only ``keys`` of each step when given (a pair sample of 20 whole 1000-step
        episodes is 20,000 rows: gathering what the loss reads is much cheaper than every entry).
        """
        return self.draw(storage, self.num_pairs, keys=keys)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_pairs={self.num_pairs}, num_members={self.num_members}{_subset_repr(self)}, "
            f"episodes={self.num_episodes}, open={len(self._open)})"
        )
