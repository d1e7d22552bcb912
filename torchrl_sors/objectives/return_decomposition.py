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
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _reduce

from torchrl_sors.data.subset_sampler import TrajectorySubsetSampler  # noqa: F401 - its old home
from torchrl_sors.modules.step_rewards import check_reward_module, module_step_rewards

__all__ = ["ReturnDecompositionLoss"]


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
