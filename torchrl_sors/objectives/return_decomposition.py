"""RRD: learning a per-step reward whose sums over random step subsets predict episode returns.

Ren, Guo, Zhou, Peng: "Learning Long-Term Reward Redistribution via Randomized Return
Decomposition", ICLR 2022. Randomized Return Decomposition (RRD) learns a proxy reward
``r_theta(s_t, a_t)`` from episodic (delayed) returns by least squares on random subsets ``I`` of
each episode's steps: ``(R_ep - T / |I| * sum_{t in I} r_theta(s_t, a_t))^2``, a Monte-Carlo
estimate of the return decomposition loss that scales to long episodes. The authors' code draws
episodes in proportion to their length (the episode of a random step), draws subsets with
replacement when an episode is shorter than ``K`` and regresses the per-step mean ``R_ep / T``;
this module follows the paper: episodes uniformly, subsets without replacement.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers import Storage
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _reduce

from torchrl_sors.data._episode_layout import _subset_steps
from torchrl_sors.data.episode_index import EpisodeIndex
from torchrl_sors.modules.step_rewards import check_reward_module, module_step_rewards

__all__ = ["TrajectorySubsetSampler", "ReturnDecompositionLoss"]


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


class ReturnDecompositionLoss(LossModule):
    """The randomized return decomposition loss of RRD: episode returns from sums of per-step rewards.

    For each episode ``e`` of the sample, with return ``R_e``, length ``T_e`` and the steps ``I_e``
    of it in the sample, the RRD loss (Ren, Guo, Zhou, Peng, ICLR 2022) is
    ``(R_e - T_e / |I_e| * sum_{t in I_e} r_theta(s_t, a_t))^2``, averaged over the episodes: the
    predicted return scales the subset's reward sum up to the whole episode. ``|I_e|`` is the
    number of steps of ``e`` in the sample.

    Input layout (what :class:`TrajectorySubsetSampler` writes; any source works): a flat ``[N]``
    tensordict with the reward module's ``in_keys`` per step, ``"episode_id"`` (int, the step's
    episode), ``"episode_return"`` and ``"episode_length"`` (the episode's ``R`` and ``T``, on every
    step of it).

    Returns a TensorDict with ``loss_rrd`` and detached diagnostics: ``predicted_return`` and
    ``episode_return`` (means over the episodes).

    Args:
        reward_network (TensorDictModule): any tensordict module that reads its ``in_keys`` from a
            flat ``[N]`` tensordict of steps and writes a per-step reward, ``[N]`` or ``[N, 1]``,
            under ``out_keys[0]``. A plain submodule: its parameters are the ones trained.

    Keyword Args:
        reduction ("mean" | "sum" | "none"): reduction over episodes. Defaults to "mean".
        check_finite (bool): raise ``FloatingPointError`` on a non-finite loss. Defaults to True.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> reward = TensorDictModule(torch.nn.Identity(), in_keys=["observation"], out_keys=["reward_hat"])
        >>> td = TensorDict(  # episode 0: R=3, T=4, 2 of its steps; episode 1: R=1, T=1
        ...     observation=torch.tensor([[1.0], [2.0], [1.0]]), episode_id=torch.tensor([0, 0, 1]),
        ...     episode_return=torch.tensor([3.0, 3.0, 1.0]), episode_length=torch.tensor([4, 4, 1]),
        ...     batch_size=[3])
        >>> out = ReturnDecompositionLoss(reward)(td)     # ((3 - 4/2 * 3)^2 + (1 - 1)^2) / 2
        >>> out["loss_rrd"].item(), out["predicted_return"].item()
        (4.5, 3.5)

        With a learned reward:

        >>> from torchrl.modules import MLP
        >>> net = TensorDictModule(MLP(in_features=2, out_features=1, num_cells=[8]),
        ...                        in_keys=["observation", "action"], out_keys=["learned_reward"])
        >>> td["action"] = torch.randn(3, 1)
        >>> loss_fn = ReturnDecompositionLoss(net)
        >>> loss_fn(td)["loss_rrd"].backward()
        >>> all(p.grad is not None for p in loss_fn.parameters())
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            episode_id (NestedKey): the episode of each step.
            episode_return (NestedKey): the return of each step's episode.
            episode_length (NestedKey): the number of steps of each step's episode.
        """

        episode_id: NestedKey = "episode_id"
        episode_return: NestedKey = "episode_return"
        episode_length: NestedKey = "episode_length"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        reward_network,
        *,
        reduction: Literal["mean", "sum", "none"] = "mean",
        check_finite: bool = True,
    ):
        super().__init__()
        check_reward_module(reward_network, "ReturnDecompositionLoss")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"ReturnDecompositionLoss: reduction={reduction!r}; expected 'mean', 'sum' or 'none'.")
        self.reward_network = reward_network
        self.reduction = reduction
        self.check_finite = check_finite

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return [*self.reward_network.in_keys, keys.episode_id, keys.episode_return, keys.episode_length]

    @property
    def out_keys(self):
        return ["loss_rrd", "predicted_return", "episode_return"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [key for key in self.in_keys if tensordict.get(key, None) is None]
        if missing:
            raise KeyError(
                f"ReturnDecompositionLoss: the sample has no {missing} entries. TrajectorySubsetSampler writes "
                "'episode_id', 'episode_return' and 'episode_length' into every sample; the reward module reads "
                f"{list(self.reward_network.in_keys)}; name yours with loss.set_keys(...). Entries present: "
                f"{sorted(map(str, tensordict.keys(True, True)))}."
            )
        keys = self.tensor_keys
        episode_id = tensordict.get(keys.episode_id).reshape(-1)
        if episode_id.is_floating_point() or episode_id.dtype == torch.bool:
            raise TypeError(
                f"ReturnDecompositionLoss: {keys.episode_id!r} must be an integer tensor, got {episode_id.dtype}."
            )
        n = episode_id.numel()
        rewards = module_step_rewards(self.reward_network, tensordict, (n,), "ReturnDecompositionLoss")
        num_episodes = int(episode_id.max()) + 1
        count = torch.bincount(episode_id, minlength=num_episodes)
        present = count > 0  # ids with no step (none from TrajectorySubsetSampler) are left out

        def per_episode(key):  # an entry repeated on every step of an episode, once per episode
            value = tensordict.get(key).reshape(n).to(rewards.dtype)
            return rewards.new_zeros(num_episodes).scatter_(0, episode_id, value)

        target, length = per_episode(keys.episode_return)[present], per_episode(keys.episode_length)[present]
        subset_sum = rewards.new_zeros(num_episodes).index_add_(0, episode_id, rewards)[present]
        predicted = length / count[present].to(rewards.dtype) * subset_sum
        loss = (target - predicted).pow(2)
        if self.check_finite and not torch.isfinite(loss).all():
            raise FloatingPointError(
                f"ReturnDecompositionLoss: non-finite loss (predicted returns {predicted.detach()[:5].tolist()}..., "
                f"episode returns {target[:5].tolist()}...)."
            )
        return TensorDict(
            loss_rrd=_reduce(loss, self.reduction),
            predicted_return=predicted.detach().mean(),
            episode_return=target.mean(),
        )
