"""Pairs of whole episodes, labelled by sparse return, drawn from a shared replay storage."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers import Sampler, Storage

__all__ = ["TrajectoryPairSampler"]


@dataclass
class _OpenEpisode:
    """An episode whose last step has not been written yet."""

    uid: int
    length: int = 0
    ret: float = 0.0
    broken: bool = False  # one of its steps was overwritten before it ended
    chunks: list = field(default_factory=list)


def _read(storage: Storage, index: torch.Tensor, keys: list) -> TensorDictBase:
    """Reads only ``keys`` of the rows ``index`` (not every stored entry)."""
    data = getattr(storage, "_storage", None)  # the TensorDict of Lazy(Tensor|Memmap)Storage
    try:
        if isinstance(data, TensorDictBase):
            return data.select(*keys)[index]
        return storage[index].select(*keys)
    except KeyError as err:
        raise KeyError(
            f"TrajectoryPairSampler needs the entries {keys} in the stored data ({err}). Trajectory "
            "ids come from a Collector (track_traj_ids=True, the default) or can be written by hand; "
            "set traj_key=/done_key=/reward_key= if yours are named otherwise."
        ) from None


class TrajectoryPairSampler(Sampler):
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
    written) and extend only one of the buffers. The pair buffer's ``batch_size`` counts pairs and
    must equal ``num_pairs``.

    **Bookkeeping.** Episodes are tracked incrementally in :meth:`mark_update`, which the storage
    calls after each write: steps are grouped by ``traj_key`` (a collector's
    ``("collector", "traj_ids")``), so batched envs may interleave their steps in the storage;
    an episode is complete once its ``done_key`` step is written. Each slot remembers the episode
    that owns it, so an episode that loses a step to the circular overwrite is dropped: an
    incomplete or partly overwritten episode is never sampled. Cost is proportional to the rows
    written (and, per sample, to the steps drawn), never a rescan of the storage. Steps of one
    trajectory must be written in time order, and a trajectory id must not be reused while its
    episode is unfinished.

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

    Keyword Args:
        num_pairs (int): pairs per sample (per member). Defaults to 10, the paper's.
        num_members (int, optional): draw one independent set of pairs per ensemble member (the
            authors' code). ``None``: one set shared by all members. Defaults to ``None``.
        discount (float): discount of the sparse return used for the label. Defaults to 1.0.
        traj_key / done_key / reward_key (NestedKey): stored entries of the trajectory id, the
            episode end and the sparse (delayed) reward.

    Raises:
        RuntimeError: on :meth:`sample` while fewer than two complete episodes are stored; see
            :attr:`ready` and :attr:`num_episodes`.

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
    """

    def __init__(
        self,
        *,
        num_pairs: int = 10,
        num_members: int | None = None,
        discount: float = 1.0,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        reward_key: NestedKey = ("next", "reward"),
    ):
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, int) or num_pairs < 1:
            raise ValueError(f"TrajectoryPairSampler: num_pairs={num_pairs!r} must be a positive integer.")
        if num_members is not None and (
            isinstance(num_members, bool) or not isinstance(num_members, int) or num_members < 1
        ):
            raise ValueError(f"TrajectoryPairSampler: num_members={num_members!r} must be a positive integer or None.")
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"TrajectoryPairSampler: discount={discount!r} must be in (0, 1].")
        self.num_pairs = num_pairs
        self.num_members = num_members
        self.discount = float(discount)
        self.traj_key, self.done_key, self.reward_key = traj_key, done_key, reward_key
        self._empty()

    # ---- bookkeeping ---------------------------------------------------------------------------
    def _empty(self) -> None:
        self._slot_uid: torch.Tensor | None = None  # [max_size] uid of the episode owning a slot
        self._open: dict[int, _OpenEpisode] = {}
        self._next_uid = 0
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
        return int(self._ep_alive[: self._n].sum())

    @property
    def ready(self) -> bool:
        """Whether at least two complete episodes are stored, so that :meth:`sample` can draw."""
        return self.num_episodes >= 2

    def _sampleable_count(self, storage, batch_size):
        return self.num_episodes if self.ready else 0

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        if storage is None:
            raise RuntimeError("TrajectoryPairSampler.mark_update needs the storage that was written.")
        if getattr(storage, "ndim", 1) != 1:
            raise ValueError(f"TrajectoryPairSampler needs a storage with ndim=1, got ndim={storage.ndim}.")
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1)
        if self._slot_uid is None:
            self._slot_uid = torch.full((storage.max_size,), -1, dtype=torch.int64)
        self._alive_rows = None
        # A write larger than the storage overwrote its own first rows: only the last max_size rows
        # are stored, and any episode it touches may have lost its start, so all are dropped.
        self_overwritten = index.numel() > storage.max_size
        if self_overwritten:
            index = index[-storage.max_size :]
        data = _read(storage, index, [self.traj_key, self.done_key, self.reward_key])
        if data.ndim != 1:
            raise ValueError(
                f"TrajectoryPairSampler: written rows have batch shape {tuple(data.batch_size)}; "
                "extend the buffer with flat steps, e.g. rb.extend(batch.reshape(-1))."
            )
        n = index.numel()
        traj = data.get(self.traj_key).reshape(n)
        done = data.get(self.done_key).reshape(n, -1).any(-1)
        reward = data.get(self.reward_key).reshape(n, -1).sum(-1).to(torch.float64)

        # 1. Episodes that just lost a slot to the overwrite can never be sampled again.
        previous = self._slot_uid[index]
        lost = previous[previous >= 0].unique()
        if lost.numel():
            rows = slice(0, self._n)
            self._ep_alive[rows] &= ~torch.isin(self._ep_uid[rows], lost)
            lost_set = set(lost.tolist())
            for episode in self._open.values():
                episode.broken |= episode.uid in lost_set

        # 2. Group the written rows by trajectory, keeping their write order (= time order).
        #    One iteration per trajectory present in this write (about num_envs), not per step.
        uniq, inverse = torch.unique(traj, return_inverse=True)
        order = torch.argsort(inverse, stable=True)
        counts = torch.bincount(inverse, minlength=uniq.numel())
        row_uid = torch.empty(n, dtype=torch.int64)
        for traj_id, rows in zip(uniq.tolist(), order.split(counts.tolist())):
            episode = self._open.get(traj_id)
            if episode is None:
                episode = self._open[traj_id] = _OpenEpisode(uid=self._next_uid)
                self._next_uid += 1
            episode.broken |= self_overwritten
            ends = done[rows]
            if ends[:-1].any():
                raise ValueError(
                    f"TrajectoryPairSampler: trajectory id {traj_id} has a step after its episode's end "
                    "in one write; every episode needs its own trajectory id."
                )
            r = reward[rows]
            if self.discount != 1.0:
                r = r * self.discount ** torch.arange(episode.length, episode.length + r.numel(), dtype=r.dtype)
            episode.ret += float(r.sum())
            episode.length += rows.numel()
            episode.chunks.append(index[rows])
            row_uid[rows] = episode.uid
            if ends[-1]:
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

    def _compact(self) -> None:
        alive = self._ep_alive[: self._n].nonzero().squeeze(-1)
        lengths = self._ep_len[alive]
        self._flat = self._flat[self._gather_steps(self._ep_offset[alive], lengths)[0]].clone()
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

    # ---- sampling ------------------------------------------------------------------------------
    def _alive(self) -> torch.Tensor:
        """Table rows of the sampleable episodes (cached until the next write)."""
        if self._alive_rows is None:
            self._alive_rows = self._ep_alive[: self._n].nonzero().squeeze(-1)
        return self._alive_rows

    def sample(self, storage: Storage, batch_size: int):
        if batch_size != self.num_pairs:
            raise ValueError(
                f"TrajectoryPairSampler: the replay buffer asked for batch_size={batch_size}, but the "
                f"sampler draws num_pairs={self.num_pairs} pairs; a pair buffer's batch_size counts "
                "pairs: build it with batch_size=sampler.num_pairs."
            )
        alive = self._alive()
        if alive.numel() < 2:
            raise RuntimeError(
                f"TrajectoryPairSampler: {alive.numel()} complete episode(s) stored; pairs need at "
                "least 2. Check `sampler.ready` before sampling."
            )
        num_pairs = self.num_pairs * (self.num_members or 1)
        first = torch.randint(alive.numel(), (num_pairs,), generator=self._rng)
        second = torch.randint(alive.numel() - 1, (num_pairs,), generator=self._rng)
        second += second >= first  # distinct from `first`, uniform over the others
        rows = alive[torch.stack([first, second], -1).reshape(-1)]
        flat_pos, episode_id = self._gather_steps(self._ep_offset[rows], self._ep_len[rows])
        returns = self._ep_return[rows].view(-1, 2)
        label = torch.where(returns[:, 0] == returns[:, 1], 0.5, (returns[:, 0] > returns[:, 1]).double())
        info = {
            "episode_id": episode_id,
            "episode_return": returns.reshape(-1)[episode_id].float(),
            "pair_label": label[episode_id // 2].float(),
        }
        if self.num_members is not None:
            info["member_id"] = episode_id // (2 * self.num_pairs)
        return self._flat[flat_pos], info

    def latest_episodes(self, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The ``n`` (or fewer) most recently completed intact episodes, for diagnostics.

        Returns ``(index, episode_id, returns)``: the storage rows of all their steps (episode by
        episode, in time order), each row's episode (0 = oldest of them) and their sparse returns.
        """
        alive = self._alive()[-n:]
        flat_pos, episode_id = self._gather_steps(self._ep_offset[alive], self._ep_len[alive])
        return self._flat[flat_pos], episode_id, self._ep_return[alive].float()

    def drop_open_episodes(self) -> None:
        """Forgets the unfinished episodes: they will never be sampled.

        For a restart whose env no longer continues them, e.g. a resumed run, whose new collector
        hands out trajectory ids from 0 again.
        """
        self._open.clear()

    # ---- persistence ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        self._compact()
        opened = list(self._open.items())
        no_slots = torch.empty(0, dtype=torch.int64)
        return {
            "slot_uid": self._slot_uid,
            "next_uid": self._next_uid,
            "ep_uid": self._ep_uid[: self._n].clone(),
            "ep_len": self._ep_len[: self._n].clone(),
            "ep_return": self._ep_return[: self._n].clone(),
            "flat": self._flat[: self._flat_end].clone(),
            "open_traj": torch.tensor([t for t, _ in opened], dtype=torch.int64),
            "open_uid": torch.tensor([e.uid for _, e in opened], dtype=torch.int64),
            "open_length": torch.tensor([e.length for _, e in opened], dtype=torch.int64),
            "open_return": torch.tensor([e.ret for _, e in opened], dtype=torch.float64),
            "open_broken": torch.tensor([e.broken for _, e in opened], dtype=torch.bool),
            "open_slots": torch.cat([torch.cat(e.chunks) for _, e in opened]) if opened else no_slots,
        }

    def load_state_dict(self, state_dict: dict) -> None:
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

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        tmp = path / "pair_sampler.pt.tmp"
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path / "pair_sampler.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path) / "pair_sampler.pt", weights_only=True))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_pairs={self.num_pairs}, num_members={self.num_members}, "
            f"episodes={self.num_episodes}, open={len(self._open)})"
        )
