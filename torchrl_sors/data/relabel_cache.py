"""The learned reward of each stored transition, computed once per reward update (SORS's relabelling, cached)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_sors.data.reward_relabel import RewardRelabel

__all__ = ["RelabelCache"]


class RelabelCache:
    """Relabels sampled transitions like :class:`~torchrl_sors.RewardRelabel`, computing each stored
    row's reward once per reward-network update instead of once per batch.

    SORS trains SAC on r_theta "evaluated afresh" on every sampled batch (Memarian, Goo et al.,
    IROS 2021, Alg. 1). r_theta only changes at reward rounds (every ``reward.update_every`` env
    steps), so between two rounds a stored step has the same learned reward in every batch that
    draws it. The cache keeps one reward per storage row and a flag that says whether it is
    current: a batch computes (through the wrapped ``RewardRelabel``, so with its checks and its
    numbers) only the rows not computed since the last change, and reads the others. The numbers
    equal per-batch relabelling up to the float rounding of the product's row count (measured:
    rows computed in batches of 1-17 differ by at most 3e-8 from the same rows in a batch of 5000,
    larger batches by nothing).

    The owner must say when the cached values go stale, as TorchRL's buffer does not tell
    transforms where it writes: :meth:`invalidate` with the storage indices that ``extend``
    returned, and :meth:`invalidate` with no argument whenever the relabelling network's weights
    change (the trainer does both: after each ``extend`` and each collected reward round). Early
    in training, with a few thousand stored steps and 100,000 draws per reward round, this removes
    nearly all the relabelling; with a store of 100k-200k steps, 37-21 % of it (the distinct rows
    of a round's draws, ``N (1 - exp(-100000 / N))``).

    Args:
        relabel (RewardRelabel): computes the reward of the rows that need it.
        capacity (int): the storage's size (the largest index + 1).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sors import RewardEnsemble, RewardRelabel
        >>> _ = torch.manual_seed(0)
        >>> net = RewardEnsemble(3 + 1)
        >>> cache = RelabelCache(RewardRelabel(net), capacity=10)
        >>> stored = TensorDict(observation=torch.randn(10, 3), action=torch.randn(10, 1), batch_size=[10])
        >>> index = torch.tensor([2, 7, 7, 0])
        >>> batch = cache(stored[index], index)
        >>> expected = net.reward(torch.cat([stored["observation"], stored["action"]], -1))[index]
        >>> torch.allclose(batch["next", "learned_reward"], expected, atol=1e-6), cache.computed_rows  # row 7 once
        (True, 3)
        >>> _ = cache(stored[index], index)  # the same rows again: read, not computed
        >>> cache.computed_rows
        3
        >>> with torch.no_grad():
        ...     _ = net.layers[0].weight.add_(1.0)
        >>> cache.invalidate()  # the weights changed
        >>> torch.allclose(cache(stored[index], index)["next", "learned_reward"],
        ...                net.reward(torch.cat([stored["observation"], stored["action"]], -1))[index])
        True
    """

    def __init__(self, relabel: RewardRelabel, capacity: int):
        if not isinstance(relabel, RewardRelabel):
            raise TypeError(f"RelabelCache: relabel must be a RewardRelabel, got {type(relabel).__name__}.")
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"RelabelCache: capacity={capacity!r} must be a positive integer (the storage's size).")
        self.relabel, self.out_key = relabel, relabel.out_keys[0]
        self.reward = torch.zeros(capacity, 1)
        self.current = torch.zeros(capacity, dtype=torch.bool)
        #: rows computed so far: the work the cache did
        self.computed_rows = 0

    def invalidate(self, index: torch.Tensor | None = None) -> None:
        """Marks rows ``index`` (all rows if None) as needing a new reward."""
        if index is None:
            self.current.zero_()
        else:
            self.current[index.reshape(-1).to(self.current.device)] = False

    def __call__(self, data: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
        """Writes the learned reward of rows ``index`` (``data`` holds them, in the same order) into ``data``."""
        index = index.reshape(-1).to(self.current.device)
        if data.batch_dims != 1 or data.numel() != index.numel():
            raise ValueError(
                f"RelabelCache: data must be a flat batch with one row per index; got batch size "
                f"{tuple(data.batch_size)} for {index.numel()} indices."
            )
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= self.current.numel()):
            raise IndexError(
                f"RelabelCache: indices {int(index.min())}..{int(index.max())} outside the capacity "
                f"{self.current.numel()}."
            )
        stale = (~self.current[index]).nonzero().squeeze(1)  # positions in the batch
        if stale.numel():
            # each stale row once, from its first position in the batch (a batch draws some rows twice)
            rows, inverse = torch.unique(index[stale], return_inverse=True)
            first = torch.full_like(rows, stale.numel()).scatter_reduce_(
                0, inverse, torch.arange(stale.numel()), "amin"
            )
            reward = self.relabel(data.select(*self.relabel.in_keys)[stale[first]]).get(self.out_key)
            self.reward = self.reward.to(reward.device, reward.dtype)
            self.reward[rows] = reward.reshape(-1, 1)
            self.current[rows] = True
            self.computed_rows += rows.numel()
        reward = self.reward[index]
        data.set(self.out_key, reward.to(data.device) if data.device is not None else reward)
        return data

    def state_dict(self) -> dict:
        return {"reward": self.reward.clone(), "current": self.current.clone()}

    def load_state_dict(self, state: dict) -> None:
        if state["current"].shape != self.current.shape:
            raise ValueError(
                f"RelabelCache: the saved cache holds {state['current'].numel()} rows, this one {self.current.numel()}."
            )
        self.reward, self.current = state["reward"].clone(), state["current"].clone()
