"""The episode tables of a replay storage: the write-side bookkeeping of :class:`~torchrl_sors.EpisodeIndex`."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers import Sampler, Storage

from torchrl_sors.data._episode_layout import (
    _group_steps,
    _layout_problem,
    _non_flat_message,
    _read,
    _stores,
    _unseen_rows_message,
)

__all__ = ["EpisodeTable"]


@dataclass
class _OpenEpisode:
    """An episode whose last step has not been written yet."""

    uid: int
    length: int = 0
    ret: float = 0.0
    broken: bool = False  # one of its steps was overwritten before it ended
    chunks: list = field(default_factory=list)


class EpisodeTable(Sampler):
    """The storage bookkeeping of :class:`~torchrl_sors.EpisodeIndex`: which rows form which episodes.

    :class:`~torchrl_sors.EpisodeIndex` splits into two parts. This base class is the write side:
    :meth:`mark_update` (which the storage calls after each write) reads the written rows, groups
    them by trajectory id, extends the open episodes and records each episode completed intact in
    the episode tables; it also owns the tables' memory (growing, compacting) and the slot-to-episode
    map that drops an episode when the circular overwrite takes one of its steps. The subclass
    :class:`~torchrl_sors.EpisodeIndex` is the read side: its constructor, queries, sampling API and
    persistence (``state_dict`` / ``load_state_dict``, whose layout is these tables).

    The tables (CPU tensors, rebuilt by ``_empty``): rows ``0.._n-1`` of ``_ep_uid`` / ``_ep_len`` /
    ``_ep_offset`` / ``_ep_return`` / ``_ep_alive`` are the complete episodes in completion order
    (dead ones stay until a compaction); the storage rows of episode ``i``'s steps, in time order,
    are ``_flat[_ep_offset[i] : _ep_offset[i] + _ep_len[i]]``; ``_slot_uid[row]`` is the uid of the
    episode that owns a storage row (``-1``: none); ``_open`` maps a trajectory id to its unfinished
    episode. The subclass sets ``discount``, ``lock`` and the ``*_key`` entries before ``_empty()``.

    Examples:
        >>> import torch
        >>> # the flat positions of the steps of two episodes (offsets 10 and 3, lengths 2 and 3)
        >>> EpisodeTable._gather_steps(torch.tensor([10, 3]), torch.tensor([2, 3]))
        (tensor([10, 11,  3,  4,  5]), tensor([0, 0, 1, 1, 1]))
    """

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
