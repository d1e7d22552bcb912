"""Which steps of a replay storage form complete, intact episodes: the bookkeeping of the episode samplers."""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.replay_buffers import Sampler, Storage
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

__all__ = ["EpisodeIndex", "CompleteEpisodes", "FlatSteps"]


@dataclass
class _OpenEpisode:
    """An episode whose last step has not been written yet."""

    uid: int
    length: int = 0
    ret: float = 0.0
    broken: bool = False  # one of its steps was overwritten before it ended
    chunks: list = field(default_factory=list)


class CompleteEpisodes(NamedTuple):
    """The sampleable episodes of an :class:`EpisodeIndex`, oldest first (new CPU tensors)."""

    lengths: torch.Tensor  #: ``[n]`` int64, steps per episode
    returns: torch.Tensor  #: ``[n]`` float64, sparse return ``sum_t discount**t r_t`` per episode


def _read(storage: Storage, index: torch.Tensor, keys: list, owner: str = "EpisodeIndex") -> TensorDictBase:
    """Reads only ``keys`` of the rows ``index`` (not every stored entry), on the CPU."""
    data = getattr(storage, "_storage", None)  # the TensorDict of Lazy(Tensor|Memmap)Storage
    try:
        if isinstance(data, TensorDictBase):
            return data.select(*keys)[index].to("cpu")
        return storage[index].select(*keys).to("cpu")
    except KeyError as err:
        raise KeyError(
            f"{owner} needs the entries {keys} in the stored data ({err}). Trajectory "
            "ids come from a Collector (track_traj_ids=True, the default) or can be written by hand; "
            "set traj_key=/done_key=/reward_key= if yours are named otherwise."
        ) from None


def _stores(storage: Storage, key: NestedKey) -> bool:
    """Whether the (already written) storage holds the entry ``key``."""
    data = getattr(storage, "_storage", None)
    if isinstance(data, TensorDictBase):
        return unravel_key(key) in data.keys(True, True)
    return False


class _Groups(NamedTuple):
    """The rows of one write grouped by trajectory id (each group in write order)."""

    uniq: torch.Tensor  # [G] the trajectory ids, sorted
    order: torch.Tensor  # [n] the rows, group after group
    counts: torch.Tensor  # [G] rows per group
    first: torch.Tensor  # [n] bool, over `order`: the group's first row
    last: torch.Tensor  # [n] bool, over `order`: the group's last row


def _group_steps(traj: torch.Tensor) -> _Groups:
    uniq, inverse = torch.unique(traj, return_inverse=True)
    order = torch.argsort(inverse, stable=True)
    counts = torch.bincount(inverse, minlength=uniq.numel())
    group = inverse[order]
    first = torch.ones_like(group, dtype=torch.bool)
    first[1:] = group[1:] != group[:-1]
    last = torch.ones_like(first)
    last[:-1] = first[1:]
    return _Groups(uniq, order, counts, first, last)


def _layout_problem(name: str, groups: _Groups, done: torch.Tensor, start: torch.Tensor | None) -> str | None:
    """Why the steps of one write cannot be tracked as episodes, or None: within a write, a
    trajectory id may not start a new episode after its first step nor go on after its end."""
    ids = groups.uniq.repeat_interleave(groups.counts)  # the trajectory id of each row of `order`
    if start is not None:
        late_start = start[groups.order] & ~groups.first
        if late_start.any():
            traj_id = int(ids[late_start][0])
            return (
                f"{name}: trajectory id {traj_id} starts a new episode after its first step in one "
                "write; every episode needs its own trajectory id."
            )
    early_end = done[groups.order] & ~groups.last
    if early_end.any():
        traj_id = int(ids[early_end][0])
        return (
            f"{name}: trajectory id {traj_id} has a step after its episode's end in one write; every "
            "episode needs its own trajectory id."
        )
    return None


def _non_flat_message(name: str, shape: tuple) -> str:
    return (
        f"{name}: written rows have batch shape {shape}, not flat steps. A storage built with ndim=1 stores "
        "each row of a write as one item, so a [num_envs, T] batch (or a batched env's per-step rb.add) became "
        f"{shape[0]} items of {list(shape[1:])} steps, and its first write fixed that layout: this storage can "
        "no longer take flat steps. Build a new storage and write flat steps: give the buffer you extend the "
        "transform torchrl_sors.episode_index.FlatSteps() (e.g. TensorDictReplayBuffer(storage=storage, "
        "transform=FlatSteps())), which flattens every write before it is stored and so takes the batches of "
        "Collector(batched_env, ..., replay_buffer=rb); or extend with rb.extend(batch.reshape(-1)). A "
        "collector's per-step writes (extend_buffer=False) cannot be flattened: keep extend_buffer=True."
    )


def _unseen_rows_message(name: str, rows: int) -> str:
    return (
        f"{name}: the storage already held {rows} rows when this index first saw it. An episode index learns "
        "about episodes as they are written (the storage tells the buffers built over it after each write), "
        "so it would never see those: build its buffer before the first write of the shared storage, or "
        "restore its state saved with the storage's (load_state_dict / loads)."
    )


class FlatSteps(Transform):
    """Replay-buffer transform: what a buffer writes into an episode storage, flattened and checked before it is stored.

    The episode samplers (:class:`EpisodeIndex` and its subclasses, e.g.
    :class:`~torchrl_sors.TrajectoryPairSampler`) share the storage of the buffer that is written
    (the SAC buffer) and need it to hold flat steps. TorchRL tells a buffer's sampler about a write
    only after the storage holds it (the writer writes, then calls ``mark_update`` on every buffer
    of the storage), so a sampler can refuse a write but not undo it; the inverse transforms of the
    buffer that is extended are the step TorchRL runs before the write. Give this transform to that
    buffer (``transform=FlatSteps()`` or ``rb.append_transform(FlatSteps())``):

    - a batch with several batch dims, e.g. the ``[num_envs, T]`` rollouts that
      ``Collector(batched_env, ..., replay_buffer=rb)`` extends the buffer with, is written flat:
      env after env, each env's steps in time order (as TorchRL's ``FlattenTensorDict`` does); the
      collector's trajectory ids keep each env's episodes apart. One step (batch ``[]``, ``rb.add``)
      is written as it is;
    - the steps are checked as an :class:`EpisodeIndex` checks them (the trajectory id, done and
      reward entries present; within the write no trajectory id starts a new episode after its
      first step or goes on after its end): a refused write raises before anything is stored.

    A refused write's steps are never stored: an episode they belonged to is never sampled when the
    index can see the gap (an integer ``start_key`` such as ``StepCounter``'s ``"step_count"``);
    without a start entry, call ``drop_open_episodes()`` on the samplers after catching a refusal.
    A batched env's per-step ``rb.add`` (a collector's ``extend_buffer=False``) cannot be flattened
    here (TorchRL writes an ``add`` as one item); the sampler refuses it after the write. Sampling
    (forward) is the identity.

    Keyword Args:
        traj_key / done_key / reward_key / start_key (NestedKey): as in :class:`EpisodeIndex`;
            ``start_key`` is checked only when the written data holds it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> storage = LazyTensorStorage(100)
        >>> sac_rb = TensorDictReplayBuffer(storage=storage, transform=FlatSteps(), batch_size=4)
        >>> index = EpisodeIndex()
        >>> _ = TensorDictReplayBuffer(storage=storage, sampler=index)
        >>> rollout = TensorDict(  # 2 envs x 3 steps; env 1 ends an episode on its last step
        ...     {"collector": {"traj_ids": torch.tensor([[0, 0, 0], [1, 1, 1]])},
        ...      "next": {"reward": torch.ones(2, 3, 1),
        ...               "done": torch.tensor([[False, False, False], [False, False, True]])[..., None]}},
        ...     batch_size=[2, 3])
        >>> _ = sac_rb.extend(rollout)
        >>> len(storage), index.num_episodes
        (6, 1)
        >>> bad = rollout.clone()
        >>> bad["next", "done"][0, 0] = True  # trajectory 0 goes on after its end
        >>> sac_rb.extend(bad)
        Traceback (most recent call last):
        ...
        ValueError: FlatSteps: trajectory id 0 has a step after its episode's end in one write; ...
        >>> len(storage)  # nothing was written
        6
    """

    def __init__(
        self,
        *,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        reward_key: NestedKey = ("next", "reward"),
        start_key: NestedKey | None = "step_count",
    ):
        super().__init__(in_keys=[], out_keys=[])
        self.traj_key, self.done_key, self.reward_key, self.start_key = traj_key, done_key, reward_key, start_key

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase):
            raise RuntimeError(
                "FlatSteps is a replay-buffer transform (rb.append_transform(...)), not an env transform."
            )
        super().set_container(container)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # sampling: the identity

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        steps = tensordict.reshape(-1) if tensordict.ndim > 1 else tensordict
        n = steps.numel()
        required = [self.traj_key, self.done_key, self.reward_key]
        missing = [key for key in required if steps.get(key, None) is None]
        if missing:
            raise KeyError(
                f"FlatSteps: the written data lacks {', '.join(map(str, missing))}, which the episode samplers "
                f"read. Trajectory ids come from a Collector (track_traj_ids=True, the default). Entries "
                f"present: {', '.join(sorted(map(str, steps.keys(True, True))))}."
            )
        start = None if self.start_key is None else steps.get(self.start_key, None)
        if start is not None:
            start = start.reshape(n, -1)[:, 0]
            start = start if start.dtype == torch.bool else start == 0
        done = steps.get(self.done_key).reshape(n, -1).any(-1)
        problem = _layout_problem("FlatSteps", _group_steps(steps.get(self.traj_key).reshape(n)), done, start)
        if problem is not None:
            raise ValueError(problem)
        return steps


class EpisodeIndex(Sampler):
    """Tracks which steps of a replay storage form complete, intact episodes, and their sparse returns.

    The bookkeeping shared by the episode samplers (:class:`~torchrl_sors.TrajectoryPairSampler`,
    :class:`~torchrl_sors.EpisodeStepSampler`, :class:`~torchrl_sors.EpisodeSubsetSampler`): for
    every complete episode still whole in the storage, the storage rows of its steps (in time
    order), its length and its sparse return ``sum_t discount**t r_t`` of ``reward_key``. It draws
    nothing itself (:meth:`sample` raises); as the sampler of a buffer it learns about episodes as
    they are written, so build that buffer before the first write of the storage it shares (or
    restore its saved state with the storage's): over a storage that already holds rows it sees
    for the first time, its first write or draw raises a ``RuntimeError``.

    **Writes.** The storage must hold flat steps (``ndim=1``, one row a step). TorchRL tells a
    buffer's sampler about a write only after the storage holds it, so a refused write is stored
    but tracked by no episode (an open episode under one of its ids is never completed); the
    buffer that is extended can refuse before anything is stored with :class:`FlatSteps`, which
    also writes a collector's ``[num_envs, T]`` rollouts flat (``Collector(batched_env, ...,
    replay_buffer=rb)``). A ``[num_envs, T]`` write to a storage without it is refused, and, as
    the storage's first write, leaves it holding ``[T]`` items: the error says how to rebuild.

    **Bookkeeping.** Episodes are tracked incrementally in :meth:`mark_update`, which the storage
    calls after each write: steps are grouped by ``traj_key`` (a collector's
    ``("collector", "traj_ids")``), so batched envs may interleave their steps in the storage;
    an episode is complete once its ``done_key`` step is written. Each slot remembers the episode
    that owns it, so an episode that loses a step to the circular overwrite is dropped: an
    incomplete or partly overwritten episode is never sampled. Cost is proportional to the rows
    written (and, per sample, to the steps drawn), never a rescan of the storage. Steps of one
    trajectory must be written in time order. The bookkeeping lives on the CPU whatever the
    storage's device; samples come back on the storage's device.

    **Episode starts.** A new collector numbers its trajectories from 0 again, so an id can come
    back while an episode under it is still open. When the storage holds ``start_key`` (the
    ``"step_count"`` of TorchRL's ``StepCounter``, 0 on an episode's first step; or a boolean such
    as ``InitTracker``'s ``"is_init"``), a step that starts an episode closes any open episode under
    its id for good (it is never sampled), and an episode whose first step was never seen is
    never complete; an integer step counter also shows steps that were never written (a write
    whose first step of an open episode is not its next count breaks that episode). Without that
    entry, call :meth:`drop_open_episodes` whenever the collector or env is replaced (the trainer
    does so at every ``train()``) or after a refused write.

    **Threads.** :attr:`lock` (a re-entrant lock) guards the bookkeeping: :meth:`mark_update`,
    :meth:`sample`, :meth:`state_dict`, :meth:`load_state_dict` and the queries below take it, and
    saving never changes the index. For samples drawn on one thread while another writes, a write
    must not overwrite rows between a draw and its gather: draw with :meth:`draw` (draw and gather
    under the lock) and write under it, ``with index.lock: rb.extend(data)``, or call
    :meth:`share_lock` once so that the buffers take it themselves in ``extend`` and ``sample``.

    **Queries** (positions ``0..n-1`` name the :attr:`num_episodes` sampleable episodes, oldest
    first, until the next write; hold :attr:`lock` across a query and its use if another thread
    writes): :meth:`complete_episodes` (lengths and returns), :meth:`episode_steps` (the storage
    rows of whole episodes), :meth:`step_rows` (the rows of chosen steps), :meth:`latest_episodes`.

    **Samples.** A sampling subclass returns per-step entries (``"episode_return"``, ...) with the
    rows it draws; they are in the batch already when the buffer's transforms run (TorchRL adds a
    sampler's info only after them), so a transform such as :class:`~torchrl_sors.GuidanceReward`
    can read them.

    Keyword Args:
        discount (float): discount of the sparse return. Defaults to 1.0.
        generator (torch.Generator, optional): the generator of the draws of a sampling subclass;
            ``None`` uses the buffer's, else torch's global one. Kept in :meth:`state_dict`.
            Defaults to ``None``.
        traj_key / done_key / reward_key (NestedKey): stored entries of the trajectory id, the
            episode end and the sparse (delayed) reward.
        start_key (NestedKey, optional): stored entry that marks an episode's first step (see
            *Episode starts*); ``None`` turns start detection off. Defaults to ``"step_count"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> index = EpisodeIndex()
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=index)
        >>> steps = TensorDict(  # an episode of 2 steps (return 1.0), then one still open
        ...     {"collector": {"traj_ids": torch.tensor([0, 0, 1])},
        ...      "next": {"reward": torch.tensor([[0.0], [1.0], [5.0]]),
        ...               "done": torch.tensor([[False], [True], [False]])}},
        ...     batch_size=[3])
        >>> _ = rb.extend(steps)
        >>> index.num_episodes, index.complete_episodes()
        (1, CompleteEpisodes(lengths=tensor([2]), returns=tensor([1.], dtype=torch.float64)))
        >>> index.episode_steps(torch.tensor([0]))   # (storage rows, episode of each row)
        (tensor([0, 1]), tensor([0, 0]))
    """

    #: Complete episodes a sample needs (:attr:`ready`).
    min_episodes: ClassVar[int] = 1
    #: File name of :meth:`dumps` / :meth:`loads`.
    _file_name: ClassVar[str] = "episode_index.pt"

    def __init__(
        self,
        *,
        discount: float = 1.0,
        generator: torch.Generator | None = None,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        reward_key: NestedKey = ("next", "reward"),
        start_key: NestedKey | None = "step_count",
    ):
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"{type(self).__name__}: discount={discount!r} must be in (0, 1].")
        self.discount = float(discount)
        self.generator = generator
        self.traj_key, self.done_key, self.reward_key, self.start_key = traj_key, done_key, reward_key, start_key
        #: Guards the bookkeeping; see *Threads* in the class docstring.
        self.lock = threading.RLock()
        self._pending = threading.local()  # the info of this thread's last sample: see _set_sample_names
        self._empty()

    @property
    def generator(self) -> torch.Generator | None:
        """The generator of the draws, kept in :meth:`state_dict`.

        Held apart from TorchRL's ``Sampler._rng``, which every replay buffer sets on its sampler
        (``None`` unless the buffer was built with a generator), so that a generator given here
        survives being put in a buffer; when this is ``None`` the buffer's generator is used.
        """
        return self._generator

    @generator.setter
    def generator(self, value: torch.Generator | None) -> None:
        if value is not None and not isinstance(value, torch.Generator):
            raise TypeError(f"{type(self).__name__}: generator={value!r} must be a torch.Generator or None.")
        self._generator = value

    def _draw_generator(self) -> torch.Generator | None:
        """The generator a draw uses: :attr:`generator`, else the buffer's (``None``: torch's global one)."""
        return self._generator if self._generator is not None else self._rng

    def share_lock(self, *buffers) -> None:
        """Makes each replay buffer take :attr:`lock` in its own ``extend`` and ``sample``.

        For pipelines that write on one thread and draw on another: every write to the shared
        storage then excludes every draw and gather. TorchRL has no public way to give a buffer a
        lock, so this replaces the buffer's ``_replay_lock`` (a ``threading.RLock`` that its
        ``extend``, ``sample`` and ``state_dict`` already take).
        """
        for rb in buffers:
            if not hasattr(rb, "_replay_lock"):
                raise TypeError(f"{type(self).__name__}.share_lock: {type(rb).__name__} is not a TorchRL ReplayBuffer.")
            rb._replay_lock = self.lock

    # ---- bookkeeping ---------------------------------------------------------------------------
    def _empty(self) -> None:
        self._slot_uid: torch.Tensor | None = None  # [max_size] uid of the episode owning a slot
        self._open: dict[int, _OpenEpisode] = {}
        self._next_uid = 0
        self._reads_start: bool | None = None  # whether start_key is stored (known after the first write)
        # complete episodes: rows 0..n-1 of these tensors; their slots are _flat[offset:offset+len]
        self._n = 0
        self._ep_uid = torch.empty(0, dtype=torch.int64)
        self._ep_len = torch.empty(0, dtype=torch.int64)
        self._ep_offset = torch.empty(0, dtype=torch.int64)
        self._ep_return = torch.empty(0, dtype=torch.float64)
        self._ep_alive = torch.empty(0, dtype=torch.bool)
        self._flat = torch.empty(0, dtype=torch.int64)
        self._flat_end = 0
        self._alive_rows: torch.Tensor | None = None  # cache of alive rows, reset by every write

    @property
    def num_episodes(self) -> int:
        """Number of complete, intact episodes that can be sampled."""
        with self.lock:
            return int(self._ep_alive[: self._n].sum())

    @property
    def ready(self) -> bool:
        """Whether at least :attr:`min_episodes` complete episodes are stored, so that :meth:`sample` can draw."""
        return self.num_episodes >= self.min_episodes

    def _sampleable_count(self, storage, batch_size):
        return self.num_episodes if self.ready else 0

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        if storage is None:
            raise RuntimeError(f"{type(self).__name__}.mark_update needs the storage that was written.")
        if getattr(storage, "ndim", 1) != 1:
            raise ValueError(f"{type(self).__name__} needs a storage with ndim=1, got ndim={storage.ndim}.")
        # The write index lives on the storage's device; the bookkeeping on the CPU.
        index = torch.as_tensor(index).to("cpu", torch.int64).reshape(-1)
        with self.lock:
            self._mark(index, storage)

    def _read_rows(self, storage: Storage, index: torch.Tensor, keys: list) -> TensorDictBase:
        """The one read of the storage the bookkeeping makes: ``keys`` of the written rows."""
        return _read(storage, index, keys, type(self).__name__)

    def _mark(self, index: torch.Tensor, storage: Storage) -> None:
        name = type(self).__name__
        reads_start = self._reads_start
        if reads_start is None:  # known after the first write
            reads_start = self.start_key is not None and _stores(storage, self.start_key)
        # A write larger than the storage overwrote its own first rows: only the last max_size rows
        # are stored, and any episode it touches may have lost its start, so all are dropped.
        self_overwritten = index.numel() > storage.max_size
        if self_overwritten:
            index = index[-storage.max_size :]
        keys = [self.traj_key, self.done_key, self.reward_key] + ([self.start_key] if reads_start else [])
        data = self._read_rows(storage, index, keys)
        if data.ndim != 1:
            raise ValueError(_non_flat_message(name, tuple(data.batch_size)))
        if self._slot_uid is None:  # the first write this index sees
            stored, written = len(storage), index.unique().numel()
            if stored > written:
                raise RuntimeError(_unseen_rows_message(name, stored - written))
            self._slot_uid = torch.full((storage.max_size,), -1, dtype=torch.int64)
            self._reads_start = reads_start
        self._alive_rows = None
        n = index.numel()
        traj = data.get(self.traj_key).reshape(n)
        done = data.get(self.done_key).reshape(n, -1).any(-1)
        reward = data.get(self.reward_key).reshape(n, -1).sum(-1).to(torch.float64)
        start = count = None
        if reads_start:
            start = data.get(self.start_key).reshape(n, -1)[:, 0]
            # an integer step counter (StepCounter's step_count) also shows steps that were never written
            count, start = (None, start) if start.dtype == torch.bool else (start, start == 0)

        # 1. Episodes that just lost a slot to the overwrite can never be sampled again (whether
        #    or not this write is refused below: its rows are stored either way).
        previous = self._slot_uid[index]
        lost = previous[previous >= 0].unique()
        if lost.numel():
            rows = slice(0, self._n)
            self._ep_alive[rows] &= ~torch.isin(self._ep_uid[rows], lost)
            lost_set = set(lost.tolist())
            for episode in self._open.values():
                episode.broken |= episode.uid in lost_set

        # 2. Group the written rows by trajectory, keeping their write order (= time order), and
        #    check the whole write before any episode changes.
        groups = _group_steps(traj)
        problem = _layout_problem(name, groups, done, start)
        if problem is not None:
            # Refused, but already stored (TorchRL tells a sampler about a write after it): its rows
            # belong to no episode, and an open episode under one of its ids misses these steps.
            self._slot_uid[index] = -1
            for traj_id in groups.uniq.tolist():
                if traj_id in self._open:
                    self._open[traj_id].broken = True
            raise ValueError(problem)

        # 3. Extend the open episodes: one iteration per trajectory present in this write (about
        #    num_envs), not per step.
        row_uid = torch.empty(n, dtype=torch.int64)
        for traj_id, rows in zip(groups.uniq.tolist(), groups.order.split(groups.counts.tolist())):
            episode = self._open.get(traj_id)
            if episode is not None and start is not None and start[rows[0]]:
                episode = None  # a stale open episode (e.g. a replaced collector): it never ends
            elif episode is not None and count is not None and int(count[rows[0]]) != episode.length:
                episode.broken = True  # steps between its last write and this one were never written
            if episode is None:
                # Without its first step (start_key stored but not set), an episode is never complete.
                episode = self._open[traj_id] = _OpenEpisode(uid=self._next_uid)
                episode.broken = start is not None and not bool(start[rows[0]])
                self._next_uid += 1
            episode.broken |= self_overwritten
            r = reward[rows]
            if self.discount != 1.0:
                r = r * self.discount ** torch.arange(episode.length, episode.length + r.numel(), dtype=r.dtype)
            episode.ret += float(r.sum())
            episode.length += rows.numel()
            episode.chunks.append(index[rows])
            row_uid[rows] = episode.uid
            if done[rows[-1]]:
                del self._open[traj_id]
                if not episode.broken:
                    self._add_complete(episode)
        self._slot_uid[index] = row_uid

    def _add_complete(self, episode: _OpenEpisode) -> None:
        slots = torch.cat(episode.chunks)
        self._reserve(1, slots.numel())
        row, start = self._n, self._flat_end
        self._flat[start : start + slots.numel()] = slots
        self._ep_uid[row], self._ep_len[row], self._ep_offset[row] = episode.uid, slots.numel(), start
        self._ep_return[row], self._ep_alive[row] = episode.ret, True
        self._n, self._flat_end = row + 1, start + slots.numel()

    def _reserve(self, rows: int, steps: int) -> None:
        """Makes room for more episodes: first drop dead ones, then grow geometrically."""
        if self._n + rows <= self._ep_uid.numel() and self._flat_end + steps <= self._flat.numel():
            return
        self._compact()
        n_cap = max(2 * (self._n + rows), 64)
        f_cap = max(2 * (self._flat_end + steps), 4096)
        if n_cap > self._ep_uid.numel():
            for name in ("_ep_uid", "_ep_len", "_ep_offset", "_ep_return", "_ep_alive"):
                old = getattr(self, name)
                new = old.new_zeros(n_cap)
                new[: self._n] = old[: self._n]
                setattr(self, name, new)
        if f_cap > self._flat.numel():
            new = self._flat.new_zeros(f_cap)
            new[: self._flat_end] = self._flat[: self._flat_end]
            self._flat = new

    def _compacted(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows of the alive episodes and their slots, episode after episode (new tensors)."""
        alive = self._ep_alive[: self._n].nonzero().squeeze(-1)
        return alive, self._flat[self._gather_steps(self._ep_offset[alive], self._ep_len[alive])[0]]

    def _compact(self) -> None:
        alive, self._flat = self._compacted()
        lengths = self._ep_len[alive]
        self._flat_end = self._flat.numel()
        self._ep_offset[: alive.numel()] = lengths.cumsum(0) - lengths
        for name in ("_ep_uid", "_ep_len", "_ep_return", "_ep_alive"):
            getattr(self, name)[: alive.numel()] = getattr(self, name)[alive]
        self._n = alive.numel()
        self._alive_rows = None

    @staticmethod
    def _gather_steps(offsets: torch.Tensor, lengths: torch.Tensor):
        """Flat positions of all steps of the episodes ``(offsets, lengths)``, and their episode."""
        episode = torch.repeat_interleave(torch.arange(lengths.numel()), lengths)
        starts = lengths.cumsum(0) - lengths
        within = torch.arange(episode.numel()) - starts[episode]
        return offsets[episode] + within, episode

    def _alive(self) -> torch.Tensor:
        """Table rows of the sampleable episodes (cached until the next write)."""
        if self._alive_rows is None:
            self._alive_rows = self._ep_alive[: self._n].nonzero().squeeze(-1)
        return self._alive_rows

    # ---- queries -------------------------------------------------------------------------------
    def complete_episodes(self) -> CompleteEpisodes:
        """Lengths and sparse returns of the sampleable episodes, oldest first (position ``i`` = episode ``i``)."""
        with self.lock:
            alive = self._alive()
            return CompleteEpisodes(self._ep_len[alive], self._ep_return[alive])

    def _episodes_to_draw(self, storage: Storage, use: str) -> CompleteEpisodes:
        """:meth:`complete_episodes` for a draw that makes ``use`` of the returns (under :attr:`lock`).

        Refuses a storage that holds rows this index never saw written, and a non-finite sparse
        return (a NaN env reward would compare false in every label), naming the episode.
        """
        name = type(self).__name__
        if self._slot_uid is None and len(storage):
            raise RuntimeError(_unseen_rows_message(name, len(storage)))
        stored = self.complete_episodes()
        bad = ~torch.isfinite(stored.returns)
        if bad.any():
            position = int(bad.nonzero()[0])
            rows, _ = self.episode_steps(torch.tensor([position]))
            steps = _read(storage, rows, [self.traj_key, self.reward_key], name)
            reward = steps.get(self.reward_key).reshape(rows.numel(), -1)
            at = (~torch.isfinite(reward)).any(-1).nonzero().squeeze(-1).tolist()
            traj = int(steps.get(self.traj_key).reshape(-1)[0])
            raise ValueError(
                f"{name}: stored episode {position} (trajectory id {traj}, {rows.numel()} steps at storage rows "
                f"{rows[:3].tolist()}...) has the sparse return {float(stored.returns[position])}: its "
                f"{self.reward_key!r} is not finite at step(s) {at[:5]}. {use} compares returns, which a "
                "non-finite return cannot take part in (NaN compares false): fix the env's reward."
            )
        return stored

    def episode_steps(self, episodes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Storage rows of all steps of the episodes at positions ``episodes`` (``[E]`` int64, repeats allowed).

        Returns ``(index, episode_id)``, on the CPU: the rows episode after episode, each in time
        order, and each row's position ``0..E-1`` in ``episodes``.
        """
        with self.lock:
            rows = self._alive()[torch.as_tensor(episodes, dtype=torch.int64).cpu()]
            flat_pos, episode_id = self._gather_steps(self._ep_offset[rows], self._ep_len[rows])
            return self._flat[flat_pos], episode_id

    def step_rows(self, episodes: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """Storage row of step ``steps[k]`` (0 = first) of the episode at position ``episodes[k]``, on the CPU."""
        with self.lock:
            rows = self._alive()[torch.as_tensor(episodes, dtype=torch.int64).cpu()]
            steps = torch.as_tensor(steps, dtype=torch.int64).cpu()
            lengths = self._ep_len[rows]
            bad = (steps < 0) | (steps >= lengths)
            if bad.any():
                k = int(bad.nonzero()[0])
                raise IndexError(
                    f"{type(self).__name__}.step_rows: step {int(steps[k])} of an episode of {int(lengths[k])} steps."
                )
            return self._flat[self._ep_offset[rows] + steps]

    def latest_episodes(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The ``n`` (or fewer) most recently completed intact episodes, for diagnostics.

        Returns ``(index, episode_id, returns)``, on the CPU: the storage rows of all their steps
        (episode by episode, in time order), each row's episode (0 = oldest of them) and their
        sparse returns. Gather the rows under :attr:`lock` if another thread writes.
        """
        with self.lock:
            alive = self._alive()[-n:]
            flat_pos, episode_id = self._gather_steps(self._ep_offset[alive], self._ep_len[alive])
            return self._flat[flat_pos], episode_id, self._ep_return[alive].float()

    def drop_open_episodes(self) -> None:
        """Forgets the unfinished episodes: they will never be sampled.

        Call it when the env no longer continues them: a new collector (which hands out trajectory
        ids from 0 again), a reset env, a resumed run. The trainer calls it at every ``train()``.
        """
        with self.lock:
            self._open.clear()

    # ---- sampling ------------------------------------------------------------------------------
    def sample(self, storage: Storage, batch_size: int):
        raise NotImplementedError(
            f"{type(self).__name__} only tracks episodes; draw with a subclass: TrajectoryPairSampler "
            "(pairs of episodes), EpisodeStepSampler (steps, IRCR) or EpisodeSubsetSampler (step subsets, RRD)."
        )

    def _sample_info(self, info: dict, storage: Storage) -> dict:
        """The per-step entries a :meth:`sample` returns: moved to the storage's device, and kept
        (per thread) for :meth:`_set_sample_names`, which puts them in the batch before transforms."""
        device = getattr(storage, "device", None)
        if isinstance(device, torch.device) and device.type != "cpu":
            info = {key: value.to(device) for key, value in info.items()}
        self._pending.info = info
        return info

    def _set_sample_names(self, data):
        # A replay buffer merges the sampler's info into the batch only after its transforms ran,
        # and has no public hook between gather and transforms; this Sampler hook, which the buffer
        # calls right after gathering the rows its sample() drew (same call, same thread), puts the
        # per-step entries in first, so a transform (e.g. GuidanceReward) can read them.
        info, self._pending.info = getattr(self._pending, "info", None), None
        fits = info is not None and isinstance(data, TensorDictBase) and data.ndim == 1
        if fits and all(value.shape[:1] == data.shape for value in info.values()):
            with data.unlock_():
                data.update(info)
        return data

    def draw(self, storage: Storage, batch_size: int, *, keys: list[NestedKey] | None = None) -> TensorDictBase:
        """One sample, drawn and gathered under :attr:`lock` (safe beside writes that hold it).

        What the buffer's ``sample()`` returns (without its ``"index"`` entry and transforms), but
        gathering only ``keys`` of each step when given (much cheaper than every entry when the
        sample holds many steps).
        """
        with self.lock:
            index, info = self.sample(storage, batch_size)
            self._pending.info = None  # no buffer gathers this sample: see _set_sample_names
            data = getattr(storage, "_storage", None)
            if isinstance(data, TensorDictBase):  # select first: gathers only those entries
                steps = (data if keys is None else data.select(*keys))[index.to(data.device or "cpu")]
            else:
                steps = storage[index]
                steps = steps if keys is None else steps.select(*keys)
        return steps.update(info)

    # ---- persistence ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The bookkeeping (alive episodes only) and the generator's state; the index is unchanged."""
        with self.lock:
            alive, flat = self._compacted()
            opened = list(self._open.items())
            no_slots = torch.empty(0, dtype=torch.int64)
            state = {
                "slot_uid": None if self._slot_uid is None else self._slot_uid.clone(),
                "next_uid": self._next_uid,
                "ep_uid": self._ep_uid[alive],
                "ep_len": self._ep_len[alive],
                "ep_return": self._ep_return[alive],
                "flat": flat,
                "open_traj": torch.tensor([t for t, _ in opened], dtype=torch.int64),
                "open_uid": torch.tensor([e.uid for _, e in opened], dtype=torch.int64),
                "open_length": torch.tensor([e.length for _, e in opened], dtype=torch.int64),
                "open_return": torch.tensor([e.ret for _, e in opened], dtype=torch.float64),
                "open_broken": torch.tensor([e.broken for _, e in opened], dtype=torch.bool),
                "open_slots": torch.cat([torch.cat(e.chunks) for _, e in opened]) if opened else no_slots,
            }
            if self._generator is not None:
                state["generator"] = self._generator.get_state()
            return state

    def load_state_dict(self, state_dict: dict) -> None:
        with self.lock:
            self._load(state_dict)

    def _load(self, state_dict: dict) -> None:
        # the bookkeeping stays on the CPU, wherever the checkpoint was mapped
        state_dict = {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in state_dict.items()}
        self._empty()
        self._slot_uid = None if state_dict["slot_uid"] is None else state_dict["slot_uid"].clone()
        self._next_uid = int(state_dict["next_uid"])
        n = state_dict["ep_uid"].numel()
        lengths = state_dict["ep_len"]
        self._reserve(n, int(lengths.sum()))
        self._ep_uid[:n], self._ep_len[:n], self._ep_return[:n] = state_dict["ep_uid"], lengths, state_dict["ep_return"]
        self._ep_offset[:n] = lengths.cumsum(0) - lengths
        self._ep_alive[:n] = True
        self._n, self._flat_end = n, int(lengths.sum())
        self._flat[: self._flat_end] = state_dict["flat"]
        slots = state_dict["open_slots"].split(state_dict["open_length"].tolist())
        for i, traj in enumerate(state_dict["open_traj"].tolist()):
            self._open[traj] = _OpenEpisode(
                uid=int(state_dict["open_uid"][i]),
                length=int(state_dict["open_length"][i]),
                ret=float(state_dict["open_return"][i]),
                broken=bool(state_dict["open_broken"][i]),
                chunks=[slots[i]],
            )
        if "generator" in state_dict:
            if self._generator is None:
                self._generator = torch.Generator()
            self._generator.set_state(state_dict["generator"])

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        tmp = path / f"{self._file_name}.tmp"
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path / self._file_name)

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path) / self._file_name, weights_only=True))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(episodes={self.num_episodes}, open={len(self._open)})"
