"""Which steps of a replay storage form complete, intact episodes: the bookkeeping of the episode samplers.

:class:`EpisodeIndex` is the episode samplers' base: its write-side bookkeeping (the episode
tables) is :class:`~torchrl_sors.data.episode_table.EpisodeTable`; :class:`FlatSteps`, the transform
that writes flat steps into its storage, lives in :mod:`torchrl_sors.data.flat_steps`.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import ClassVar, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers import Storage

from torchrl_sors.data._episode_layout import _read, _unseen_rows_message, _WrittenRows
from torchrl_sors.data.episode_table import EpisodeTable, _OpenEpisode
from torchrl_sors.data.flat_steps import FlatSteps

__all__ = ["EpisodeIndex", "CompleteEpisodes", "FlatSteps"]


class CompleteEpisodes(NamedTuple):
    """The sampleable episodes of an :class:`EpisodeIndex`, oldest first (new CPU tensors)."""

    lengths: torch.Tensor  #: ``[n]`` int64, steps per episode
    returns: torch.Tensor  #: ``[n]`` float64, sparse return ``sum_t discount**t r_t`` per episode


class EpisodeIndex(_WrittenRows, EpisodeTable):
    """Tracks which steps of a replay storage form complete, intact episodes, and their sparse returns.

    The bookkeeping shared by the episode samplers (:class:`~torchrl_sors.TrajectoryPairSampler`,
    :class:`~torchrl_sors.TrajectoryStepSampler`, :class:`~torchrl_sors.TrajectorySubsetSampler`): for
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

    **Without trajectory ids** (a buffer filled with ``rb.extend(env.rollout(...))`` of one env,
    no collector): when the storage holds no ``traj_key``, an episode is a run of consecutive
    written steps that ends at a ``done_key`` step (or before a start step); the steps after the
    last done are the open episode, which the next write goes on with. The written steps must be
    one env's, in time order (several envs' steps cannot be told apart, and a ``[num_envs, T]``
    write is refused), and a start entry is needed: without it, a rollout cut short without done
    would be joined to the next one (refused, unless ``start_key=None``).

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

    # ---- counts --------------------------------------------------------------------------------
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
            keys = [self.reward_key] if self._ids_from_done else [self.traj_key, self.reward_key]
            steps = _read(storage, rows, keys, name)
            reward = steps.get(self.reward_key).reshape(rows.numel(), -1)
            at = (~torch.isfinite(reward)).any(-1).nonzero().squeeze(-1).tolist()
            traj = "" if self._ids_from_done else f"trajectory id {int(steps.get(self.traj_key).reshape(-1)[0])}, "
            raise ValueError(
                f"{name}: stored episode {position} ({traj}{rows.numel()} steps at storage rows "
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
            "(pairs of episodes), TrajectoryStepSampler (steps, IRCR) or TrajectorySubsetSampler (step subsets, RRD)."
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
            if self._ids_from_done:  # no trajectory ids stored: the number the next write goes on with
                state["stream_id"] = self._stream_id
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
        self._stream_id = int(state_dict.get("stream_id", 0))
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
