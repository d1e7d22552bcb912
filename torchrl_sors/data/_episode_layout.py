"""Storage-layout helpers shared by :class:`~torchrl_sors.FlatSteps` and :class:`~torchrl_sors.EpisodeIndex`.

Private: the one read of stored rows, the grouping of a write's steps by trajectory id (or, without
ids, by the done flags), the check that a write's steps can be tracked as episodes, and the
messages of refused layouts.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.replay_buffers import Storage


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


def _run_ids(done: torch.Tensor, start: torch.Tensor | None) -> torch.Tensor:
    """Episode numbers ``0, 1, ...`` of flat steps written without trajectory ids, in write order.

    A new number begins after each done step and, where the start entry is known, at each start
    step after the first row (the first row goes on with the open episode or starts anew, as the
    episode index decides from its start entry, exactly as for a trajectory id).
    """
    new = torch.zeros_like(done)
    new[1:] = done[:-1]
    if start is not None:
        new[1:] |= start[1:]
    return new.long().cumsum(0)


def _no_start_message(name: str, traj_key: NestedKey, start_key: NestedKey) -> str:
    return (
        f"{name}: the written steps hold no {traj_key!r} (trajectory ids) and no {start_key!r} (each episode's "
        "first step), so their episodes could be read from the done flags only, and a rollout that ends without "
        "done (env.rollout(max_steps=...) cut short) would be joined to the next one. Add StepCounter() to the "
        "env (start_key='step_count', the default) or InitTracker() (start_key='is_init'), fill the buffer with a "
        "Collector (it writes trajectory ids), or pass start_key=None to take episodes as the runs of written "
        "steps that end at a done step, going on across writes."
    )


class _WrittenRows:
    """The read of the written rows of :class:`~torchrl_sors.EpisodeIndex` (a base class of it).

    ``_read_rows`` reads the entries the bookkeeping needs of each write. When the storage holds
    no ``traj_key`` (a buffer filled with ``rb.extend(env.rollout(...))``, no collector), it
    numbers the steps itself: episode ``_stream_id`` goes on from the last write, and a new number
    begins after each done step and at each start step (:func:`_run_ids`), so that the bookkeeping
    sees one trajectory id per episode. The written steps must be one env's, in time order: the
    steps of several envs (a collector with ``track_traj_ids=False``) cannot be told apart.
    Without a start entry it refuses (a rollout cut short without done would be joined to the
    next one), unless ``start_key=None``.
    """

    def _empty(self) -> None:
        super()._empty()
        self._ids_from_done: bool | None = None  # the storage holds no traj_key (known at the first write)
        self._stream_id = 0  # without trajectory ids: the number of the steps that go on with the open episode

    def _read_stored(self, storage: Storage, index: torch.Tensor, keys: list) -> TensorDictBase:
        return _read(storage, index, keys, type(self).__name__)

    def _read_rows(self, storage: Storage, index: torch.Tensor, keys: list) -> TensorDictBase:
        if self._ids_from_done is None:
            by_tensordict = isinstance(getattr(storage, "_storage", None), TensorDictBase)
            self._ids_from_done = by_tensordict and not _stores(storage, self.traj_key)
        if not self._ids_from_done:
            return self._read_stored(storage, index, keys)
        traj_key = unravel_key(self.traj_key)
        data = self._read_stored(storage, index, [key for key in keys if unravel_key(key) != traj_key])
        n = data.numel()
        if data.ndim != 1 or n == 0:
            return data  # a non-flat write, which the bookkeeping refuses
        reads_start = self.start_key is not None and unravel_key(self.start_key) in map(unravel_key, keys)
        if self.start_key is not None and not reads_start:
            raise ValueError(_no_start_message(type(self).__name__, self.traj_key, self.start_key))
        for traj_id in [t for t in self._open if t != self._stream_id]:
            del self._open[traj_id]  # closed by a start in an earlier write: no write goes on with it
        done = data.get(self.done_key).reshape(n, -1).any(-1)
        start = data.get(self.start_key).reshape(n, -1)[:, 0] if reads_start else None
        start = start if start is None or start.dtype == torch.bool else start == 0
        ids = self._stream_id + _run_ids(done, start)
        self._stream_id = int(ids[-1]) + int(done[-1])
        data.set(self.traj_key, ids)
        return data


def _non_flat_message(name: str, shape: tuple) -> str:
    return (
        f"{name}: written rows have batch shape {shape}, not flat steps. A storage built with ndim=1 stores "
        "each row of a write as one item, so a [num_envs, T] batch (or a batched env's per-step rb.add) became "
        f"{shape[0]} items of {list(shape[1:])} steps, and its first write fixed that layout: this storage can "
        "no longer take flat steps. Build a new storage and write flat steps: give the buffer you extend the "
        "transform torchrl_sors.data.episode_index.FlatSteps() (e.g. TensorDictReplayBuffer(storage=storage, "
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


def _subset_steps(
    length: torch.Tensor, subset_size: int, generator: torch.Generator | None, device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For episodes of ``length`` steps, a uniform random subset of ``min(subset_size, T)`` distinct
    steps of each, drawn all at once; returns ``(episode_id, step, size)``: each chosen step's episode
    (position in ``length``) and step number (time order within each episode), and each subset's size.

    Every step gets a uniform key and each episode keeps the ``size`` steps with the smallest keys:
    one ``topk`` over an ``[episodes, T_max]`` table of keys instead of sorting every step of every
    episode (80 x 1000 steps, K=100: 4.1 against 20.9 ms on one AVX2 core, for the same subsets but
    where two keys tie at the boundary).
    """
    size = length.clamp(max=subset_size)
    num = length.numel()
    if num == 0:
        return length.new_empty(0), length.new_empty(0), size
    owner = torch.repeat_interleave(torch.arange(num), length)
    start = length.cumsum(0) - length
    keys = torch.rand(owner.numel(), generator=generator, device=device).cpu()
    table = keys.new_full((num, int(length.max())), 2.0)  # the padding's keys come after every step's (< 1)
    table[owner, torch.arange(owner.numel()) - start[owner]] = keys
    smallest = table.topk(int(size.max()), dim=1, largest=False, sorted=False).indices.sort(dim=1).values
    keep = smallest < length[:, None]  # an episode shorter than the widest subset keeps all its steps
    episode_id = torch.arange(num)[:, None].expand_as(smallest)[keep]
    return episode_id, smallest[keep], size


def _stratified_steps(
    length: torch.Tensor, num_strata: int, generator: torch.Generator | None, device, common: int | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For episodes of ``length`` steps, one uniform step in each of ``S = min(num_strata, T)`` equal
    strata of each; returns ``(episode_id, step, weight)``: each chosen step's episode (position in
    ``length``), its step number (time order within each episode) and the length of its stratum.

    Stratum ``i`` of an episode of ``T`` steps is the steps ``floor(i T / S) .. floor((i + 1) T / S) - 1``
    and its step is ``start_i + floor(u_i * len_i)`` for a uniform ``u_i`` in [0, 1): each step of the
    stratum is drawn with probability ``1 / len_i`` and weighted by ``len_i``, so the weighted sum of
    the drawn rewards is an unbiased estimate of the episode's sum, and the weights add up to ``T``
    exactly. An episode of at most ``num_strata`` steps has strata of one step each: all its steps,
    weight 1. ``common=k``: the episodes ``g k .. g k + k - 1`` (a pair, ``k = 2``, or a group) share
    ``u_i`` for each stratum index ``i`` (common random numbers: the episodes' estimates err together).
    """
    size = length.clamp(max=num_strata)
    num = length.numel()
    if num == 0:
        return length.new_empty(0), length.new_empty(0), length.new_empty(0, dtype=torch.float32)
    episode_id = torch.repeat_interleave(torch.arange(num), size)
    stratum = torch.arange(episode_id.numel()) - (size.cumsum(0) - size)[episode_id]
    T, S = length[episode_id], size[episode_id]
    first = stratum * T // S
    width = (stratum + 1) * T // S - first
    if common is None:
        u = torch.rand(episode_id.numel(), generator=generator, device=device, dtype=torch.float64).cpu()
    else:
        if num % common:
            raise ValueError(f"_stratified_steps: {num} episodes are not groups of common={common}.")
        table = torch.rand(num // common, int(size.max()), generator=generator, device=device, dtype=torch.float64)
        u = table.cpu()[episode_id // common, stratum]
    # u * width can round up to width for u just below 1: the clamp keeps the step in its stratum
    offset = torch.minimum((u * width).long(), width - 1)
    return episode_id, first + offset, width.float()


SUBSET_DRAWS = ("uniform", "stratified")


def _check_steps_per_episode(owner: str, steps: int | None, discount: float) -> int | None:
    if steps is None:
        return None
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"{owner}: steps_per_episode={steps!r} must be a positive integer or None.")
    if discount != 1.0:
        raise ValueError(
            f"{owner}: steps_per_episode={steps} scales a subset's reward sum to the whole episode's, "
            f"which is the return only without discounting; got discount={discount} (use discount=1.0)."
        )
    return steps


def _check_subset_draw(owner: str, steps: int | None, draw: str, common_offsets: bool) -> tuple[str, bool]:
    """The samplers' ``(subset_draw, common_offsets)``, checked against ``steps_per_episode``."""
    if draw not in SUBSET_DRAWS:
        raise ValueError(f"{owner}: subset_draw={draw!r}; expected 'uniform' or 'stratified'.")
    if not isinstance(common_offsets, bool):
        raise ValueError(f"{owner}: common_offsets={common_offsets!r} must be True or False.")
    if draw == "stratified" and steps is None:
        raise ValueError(
            f"{owner}: subset_draw='stratified' cuts each episode into steps_per_episode=K strata, but "
            "steps_per_episode=None (whole episodes); set steps_per_episode=K or leave subset_draw='uniform'."
        )
    if common_offsets and draw != "stratified":
        raise ValueError(
            f"{owner}: common_offsets=True shares the in-stratum offsets of subset_draw='stratified', "
            f"but subset_draw={draw!r}; use subset_draw='stratified' or common_offsets=False."
        )
    return draw, common_offsets


def _subset_repr(index) -> str:
    """The subset draw's part of a sampler's repr: empty for whole episodes."""
    if index.steps_per_episode is None:
        return ""
    text = f", steps_per_episode={index.steps_per_episode}"
    if index.subset_draw != "uniform":
        text += f", subset_draw={index.subset_draw!r}, common_offsets={index.common_offsets}"
    return text


def _episode_steps(index, episodes: torch.Tensor, lengths: torch.Tensor, gen, group: int = 2) -> tuple:
    """``(rows, episode_id, return_scale)`` of the steps of the stored episodes at ``episodes``:
    all steps (scale ``None``), or ``index.steps_per_episode`` of each: uniform random ones scaled by
    ``T / |I|``, or with ``index.subset_draw == "stratified"`` one of each stratum weighted by its
    length (:func:`_stratified_steps`; ``index.common_offsets``: shared within each ``group``
    consecutive episodes, a pair or a group)."""
    if index.steps_per_episode is None:
        return (*index.episode_steps(episodes), None)
    length = lengths[episodes]
    device = gen.device if gen else "cpu"
    if getattr(index, "subset_draw", "uniform") == "stratified":
        common = group if index.common_offsets else None
        episode_id, step, weight = _stratified_steps(length, index.steps_per_episode, gen, device, common)
        return index.step_rows(episodes[episode_id], step), episode_id, weight
    episode_id, step, size = _subset_steps(length, index.steps_per_episode, gen, device)
    rows = index.step_rows(episodes[episode_id], step)
    return rows, episode_id, (length / size)[episode_id].float()
