"""The T-REX / Bradley-Terry preference loss of SORS (Memarian, Goo et al., IROS 2021, Eq. 1), and its
listwise (Plackett-Luce) generalisation to groups of k episodes, as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _reduce

from torchrl_sors.modules.reward_ensemble import RewardEnsemble
from torchrl_sors.modules.step_rewards import KERNELS as KERNELS  # re-exported: config.py imports it from here
from torchrl_sors.modules.step_rewards import (
    Kernel,
    check_kernel,
    check_reward_module,
    ensemble_step_rewards,
    module_step_rewards,
    resolve_kernel,
)
from torchrl_sors.objectives.group_layout import check_group_layout
from torchrl_sors.objectives.ranking import bradley_terry_loss, episode_returns, plackett_luce_loss

# Also importable from here, as before the split: KERNELS, Kernel, check_reward_module and
# module_step_rewards (torchrl_sors.modules.step_rewards), episode_returns, bradley_terry_loss and
# plackett_luce_loss (torchrl_sors.objectives.ranking).

__all__ = ["PreferenceLoss", "episode_returns", "bradley_terry_loss", "plackett_luce_loss"]


class PreferenceLoss(LossModule):
    """Bradley-Terry (T-REX) loss on pairs of whole episodes, for any per-step reward model.

    For each pair (tau_i, tau_j) the predicted returns are ``R(tau) = sum_t discount**t r(s_t, a_t)``
    and the loss is ``BCE_with_logits(R(tau_i) - R(tau_j), label)``: Eq. (1) of the paper, where the
    label is 1 when the first episode has the higher sparse return, 0 when lower, 0.5 on a tie.

    The reward model is either

    - a :class:`~torchrl_sors.RewardEnsemble`: one term per member k (its own ``r_k``), averaged
      over pairs and members, computed by the fast kernels below; or
    - any other TensorDict module (a ``TensorDictModule`` around an MLP or a CNN, a state-only
      reward, your own ensemble) that reads its ``in_keys`` from a flat ``[T]`` tensordict of steps
      and writes one reward per step, ``[T]`` or ``[T, 1]``, under its ``out_keys[0]``. It runs with
      plain autograd on a selection of its ``in_keys`` (what it writes never reaches the sample);
      ``kernel`` must be "auto" or "autograd" and ``precision`` "fp32" (wrap your module's forward
      in ``torch.autocast`` for lower precision).

    Input layout (what :class:`~torchrl_sors.TrajectoryPairSampler` writes; any source works):
    a flat ``[T]`` tensordict with the reward model's ``in_keys`` per step, ``episode_id`` (the
    step's episode; episodes ``2i`` and ``2i+1`` form pair ``i``) and ``pair_label`` (the pair's
    label, repeated on every step of the pair). When ``member_id`` (per step) is present, member k
    of a :class:`~torchrl_sors.RewardEnsemble` is trained only on the pairs tagged k (the authors'
    code: one mini-batch of pairs per member); otherwise every member is trained on every pair.
    Other modules have no members to route pairs to: a sample with ``member_id`` raises a
    ``ValueError`` (draw pairs with ``TrajectoryPairSampler(num_members=None)``) rather than
    silently training on the union of the members' pairs.

    **Step subsets** (a sampler's ``steps_per_episode=K``): when the sample carries
    ``return_scale`` (per step, ``T / |I|`` of its episode), each predicted return is
    ``return_scale * sum_{t in I} r(s_t, a_t)`` over the episode's sampled steps ``I``, an unbiased
    estimate of the whole episode's sum (RRD's estimator); it needs ``discount=1``.

    Returns a TensorDict with ``loss_preference`` and detached metrics: ``accuracy`` (share of
    non-tied pairs that the model (each member) orders as the label) and ``return_gap`` (mean
    absolute difference of the predicted returns of a pair).

    **Listwise ranking** (``group_size=k > 2``): the sample holds groups of k episodes (what
    :class:`~torchrl_sors.data.group_sampler.TrajectoryGroupSampler` writes: episodes ``g*k .. g*k+k-1``
    form group ``g``, each step carries its episode's sparse ``episode_return``; no ``pair_label``),
    and the loss is :func:`plackett_luce_loss`: the negative log-likelihood of each group's order by
    sparse return under a Plackett-Luce model (Plackett 1975; Luce 1959) whose scores are the
    predicted returns, ties averaged over, i.e. listwise rather than pairwise learning to rank. For
    k = 2 it is the Bradley-Terry loss above (the paper's Eq. 1), which ``group_size=2`` keeps
    computing from ``pair_label``. Rewards come from the same kernels (``member_id`` routes groups
    to members as it routes pairs); ``accuracy`` is then the share of the pairs within groups with
    distinct sparse returns that the model orders right, and ``return_gap`` the mean absolute
    difference of the predicted returns over those pairs (all pairs of each group).

    Args:
        reward_network (RewardEnsemble or TensorDict module): the learned reward (see above).

    Keyword Args:
        discount (float): discount of the predicted return. Defaults to 1.0 (the released code; the
            paper text uses a discounted return).
        num_episodes (int, optional): the number of episodes of every sample, if fixed; read from
            ``episode_id`` otherwise (one device sync). With ``check_inputs``, the ids must be
            exactly ``0..num_episodes-1``.
        reduction ("mean" | "sum" | "none"): reduction over pairs and members. Defaults to "mean".
        precision ("fp32" | "bf16"): input precision of a :class:`~torchrl_sors.RewardEnsemble`'s
            matrix products. "bf16" uses the CPU's bf16 matrix units (about 3 significant digits per
            product); returns and the loss are always summed in fp32. Other modules: "fp32" only.
            Defaults to "fp32".
        kernel ("auto" | "onednn" | "autograd"): how a
            :class:`~torchrl_sors.RewardEnsemble` runs over the batch (other modules: "auto" or
            "autograd", both the module itself under autograd). "onednn":
            :func:`~torchrl_sors.modules.onednn_kernel.onednn_member_rewards`, whole-batch oneDNN products
            with tanh fused in and a hand-written backward (CPU). "autograd": the plain module
            (``torch.autocast`` for bf16). Both compute the same values in fp32 (to float summation
            order). "auto" (default) takes "onednn" on a CPU whose PyTorch has it at ``precision``
            and, in fp32, runs AVX-512 kernels (oneDNN's fused tanh is slower than ATen's on AVX2);
            "autograd" elsewhere.
        check_finite (bool): raise ``FloatingPointError`` on a non-finite loss. Defaults to True.
        check_inputs (bool): refuse (``ValueError``) a sample that is not whole pairs (groups) of
            episodes: ids with gaps or beyond ``num_episodes``, an episode split into several
            blocks when ``discount < 1``, a ``pair_label`` or ``member_id`` that differs between
            the steps of one pair (group). A few whole-batch tensor ops and two device syncs per
            call (``python benchmarks/reward_update.py --check-inputs both`` times them); ``False``
            skips them, for samples known to be well formed. Defaults to True.
        group_size (int): episodes per group; 2 (default): pairs and Bradley-Terry, > 2: groups
            and Plackett-Luce (see *Listwise ranking*).

    Examples:
        Unit-level reuse, from plain tensors of per-step rewards and episode ids:

        >>> import torch
        >>> rewards = torch.tensor([1.0, 1.0, 0.0, 0.5])     # two episodes of two steps
        >>> episode_id = torch.tensor([0, 0, 1, 1])
        >>> R = episode_returns(rewards, episode_id, 2)      # tensor([2.0, 0.5])
        >>> loss = bradley_terry_loss(R, torch.tensor([1.0]))
        >>> round(loss.item(), 4)                           # -log(sigmoid(1.5))
        0.2014

        As a LossModule on a reward ensemble:

        >>> from tensordict import TensorDict
        >>> net = RewardEnsemble(4 + 2)
        >>> loss_fn = PreferenceLoss(net)
        >>> td = TensorDict(
        ...     observation=torch.randn(7, 4), action=torch.randn(7, 2),
        ...     episode_id=torch.tensor([0, 0, 0, 1, 1, 2, 3]),
        ...     pair_label=torch.tensor([1.0, 1, 1, 1, 1, 0, 0]), batch_size=[7])
        >>> out = loss_fn(td)
        >>> out["loss_preference"].backward()
        >>> sorted(out.keys())
        ['accuracy', 'loss_preference', 'return_gap']

        Any TensorDict module that writes one reward per step, here a state-only MLP:

        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP
        >>> mlp = TensorDictModule(MLP(in_features=4, out_features=1, num_cells=[16]),
        ...                        in_keys=["observation"], out_keys=["learned_reward"])
        >>> out = PreferenceLoss(mlp, discount=0.99)(td)
        >>> out["loss_preference"].backward()
        >>> "learned_reward" in td.keys()     # the sample is not written to
        False
        >>> PreferenceLoss(mlp, kernel="onednn")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: PreferenceLoss: kernel='onednn' needs a RewardEnsemble; ... kernel='auto' or 'autograd'.

        Groups of 3 episodes (two groups), ordered by their sparse ``episode_return``:

        >>> episode_return = torch.tensor([3.0, 1.0, 2.0, 0.0, 0.0, 5.0])
        >>> episode_id = torch.tensor([0, 0, 1, 2, 3, 4, 4, 5])
        >>> td = TensorDict(observation=torch.randn(8, 4), action=torch.randn(8, 2), episode_id=episode_id,
        ...                 episode_return=episode_return[episode_id], batch_size=[8])
        >>> out = PreferenceLoss(net, group_size=3)(td)
        >>> out["loss_preference"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            episode_id (NestedKey): the episode of each step.
            pair_label (NestedKey): the label of each step's pair.
            member_id (NestedKey): the ensemble member a step's pair belongs to (optional entry).
            episode_return (NestedKey): the sparse return of each step's episode (``group_size > 2``).
            return_scale (NestedKey): ``T / |I|`` of each step's episode in a sample of step subsets
                (optional entry).
        """

        episode_id: NestedKey = "episode_id"
        pair_label: NestedKey = "pair_label"
        member_id: NestedKey = "member_id"
        episode_return: NestedKey = "episode_return"
        return_scale: NestedKey = "return_scale"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        reward_network: RewardEnsemble | TensorDictModuleBase,
        *,
        discount: float = 1.0,
        num_episodes: int | None = None,
        reduction: Literal["mean", "sum", "none"] = "mean",
        precision: Literal["fp32", "bf16"] = "fp32",
        kernel: Kernel = "auto",
        check_finite: bool = True,
        check_inputs: bool = True,
        group_size: int = 2,
    ):
        super().__init__()
        if isinstance(group_size, bool) or not isinstance(group_size, int) or group_size < 2:
            raise ValueError(
                f"PreferenceLoss: group_size={group_size!r} must be an integer >= 2 (2: pairs, Bradley-Terry; "
                "more: groups, Plackett-Luce)."
            )
        self.group_size = group_size
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"PreferenceLoss: discount={discount!r} must be in (0, 1].")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"PreferenceLoss: reduction={reduction!r}; expected 'mean', 'sum' or 'none'.")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"PreferenceLoss: precision={precision!r}; expected 'fp32' or 'bf16'.")
        if num_episodes is not None and (num_episodes < group_size or num_episodes % group_size):
            raise ValueError(
                f"PreferenceLoss: num_episodes={num_episodes!r} must be a positive multiple of group_size={group_size}."
            )
        # A plain submodule (no functional copy): its parameters are the ones RewardRelabel reads.
        self.reward_network = reward_network
        self.discount = discount
        self.num_episodes = num_episodes
        self.reduction = reduction
        self.precision = precision
        check_kernel(kernel, precision, "PreferenceLoss")
        self.is_ensemble = isinstance(reward_network, RewardEnsemble)
        if not self.is_ensemble:  # any TensorDict module: plain autograd, fp32
            check_reward_module(reward_network, "PreferenceLoss")
            name = type(reward_network).__name__
            if kernel not in ("auto", "autograd"):
                raise ValueError(
                    f"PreferenceLoss: kernel={kernel!r} needs a RewardEnsemble; a {name} runs with "
                    "kernel='auto' or 'autograd'."
                )
            if precision != "fp32":
                raise ValueError(
                    f"PreferenceLoss: precision={precision!r} needs a RewardEnsemble; a {name} runs with "
                    "precision='fp32' (use torch.autocast in its forward for lower precision)."
                )
        self.kernel = kernel
        self.check_finite = check_finite
        self.check_inputs = check_inputs

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        label = keys.pair_label if self.group_size == 2 else keys.episode_return
        return [*self.reward_network.in_keys, keys.episode_id, label]

    @property
    def out_keys(self):
        return ["loss_preference", "accuracy", "return_gap"]

    def resolved_kernel(self, device: torch.device | str = "cpu") -> Kernel:
        """The kernel this loss runs on ``device`` ("auto" resolved; "autograd" for a non-ensemble module)."""
        if not self.is_ensemble:
            return "autograd"
        return resolve_kernel(self.kernel, self.precision, device)

    def _entry(self, tensordict: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            source = (
                "TrajectoryPairSampler writes 'episode_id' and 'pair_label' into every pair sample "
                "(pair_rb.sample() or sampler.sample_pairs())"
                if self.group_size == 2
                else f"TrajectoryGroupSampler(group_size={self.group_size}) writes 'episode_id' and "
                "'episode_return' into every group sample (group_rb.sample() or sampler.sample_groups())"
            )
            raise KeyError(
                f"PreferenceLoss: the sample has no {key!r} entry ({what}). {source}; name yours with "
                f"loss.set_keys(...). Entries present: {sorted(map(str, tensordict.keys(True, True)))}."
            )
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys, k = self.tensor_keys, self.group_size
        episode_id = self._entry(tensordict, keys.episode_id, "each step's episode").reshape(-1)
        if episode_id.is_floating_point() or episode_id.dtype == torch.bool:
            raise TypeError(f"PreferenceLoss: {keys.episode_id!r} must be an integer tensor, got {episode_id.dtype}.")
        if episode_id.numel() == 0:
            raise ValueError("PreferenceLoss: the sample has no steps.")
        step_label = None
        if k == 2:
            step_label = self._entry(tensordict, keys.pair_label, "each step's pair label").reshape(-1)
            if step_label.numel() != episode_id.numel():
                raise ValueError(
                    f"PreferenceLoss: {keys.pair_label!r} must hold one value per step ({episode_id.numel()} "
                    f"steps); got {step_label.numel()} values."
                )
            bad = ~((step_label >= 0) & (step_label <= 1))  # NaN is bad too
            if bad.any():
                raise ValueError(
                    f"PreferenceLoss: {keys.pair_label!r} must lie in [0, 1] (1: the pair's first episode "
                    f"preferred, 0: the second, 0.5: a tie); got {step_label[bad].unique().tolist()[:5]}."
                )
        else:
            step_return = self._entry(tensordict, keys.episode_return, "each step's episode return").reshape(-1)
            step_return = step_return.to(torch.float64)
            if step_return.numel() != episode_id.numel() or not torch.isfinite(step_return).all():
                raise ValueError(
                    f"PreferenceLoss: {keys.episode_return!r} must hold one finite value per step "
                    f"({episode_id.numel()} steps); got {step_return.numel()} values."
                )
        num_episodes = self.num_episodes if self.num_episodes is not None else int(episode_id.max()) + 1
        if num_episodes % k:
            what = "pairs need an even number" if k == 2 else f"groups of group_size={k} need a multiple of {k}"
            raise ValueError(f"PreferenceLoss: got {num_episodes} episodes; {what}.")
        member = tensordict.get(keys.member_id, None)
        member = None if member is None else member.reshape(-1)
        if self.check_inputs:
            check_group_layout(
                episode_id,
                num_episodes,
                member if self.is_ensemble else None,
                step_label,
                group_size=k,
                discount=self.discount,
                episode_key=keys.episode_id,
                member_key=keys.member_id,
                label_key=keys.pair_label,
            )
        if self.is_ensemble:
            x = self.reward_network.inputs(tensordict).reshape(episode_id.numel(), -1)
            rewards = ensemble_step_rewards(self.reward_network, x, member, self.kernel, precision=self.precision)
        else:
            if member is not None:
                raise ValueError(
                    f"PreferenceLoss: the sample has a {keys.member_id!r} entry (per-member pairs or groups, "
                    f"from a sampler's num_members=...), but a {type(self.reward_network).__name__} "
                    "has no members to route them to (only RewardEnsemble does). Draw pairs with "
                    f"num_members=None, or drop the entry (td.exclude({keys.member_id!r})) to train on "
                    "every pair as one set."
                )
            rewards = module_step_rewards(self.reward_network, tensordict, (episode_id.numel(),), "PreferenceLoss")
        scale = tensordict.get(keys.return_scale, None)
        if scale is not None:  # step subsets: each return estimated as T/|I| times the subset's sum
            if self.discount != 1.0:
                raise ValueError(
                    f"PreferenceLoss: the sample has {keys.return_scale!r} (step subsets), which estimate "
                    f"undiscounted returns; this loss has discount={self.discount} (use discount=1.0)."
                )
            rewards = rewards * scale.reshape(-1).to(rewards.dtype)
        returns = episode_returns(rewards, episode_id, num_episodes, discount=self.discount)
        if k == 2:
            step_label = step_label.to(returns.dtype)
            labels = step_label.new_zeros(num_episodes // 2).scatter_(0, episode_id // 2, step_label)
            loss = bradley_terry_loss(returns, labels)
        else:
            true = step_return.new_zeros(num_episodes).scatter_(0, episode_id, step_return)
            if not torch.equal(true[episode_id], step_return):
                raise ValueError(f"PreferenceLoss: {keys.episode_return!r} differs between steps of one episode.")
            true = true.view(-1, k)  # [G, k]
            groups = returns.unflatten(-1, (-1, k))  # [..., G, k]
            loss = plackett_luce_loss(groups, true, reduction="none")
        if self.check_finite and not torch.isfinite(loss).all():
            raise FloatingPointError(f"PreferenceLoss: non-finite loss (predicted returns {returns.detach()}).")
        with torch.no_grad():
            if k == 2:
                pairs = returns.unflatten(-1, (-1, 2))
                gap = pairs[..., 0] - pairs[..., 1]
                decided = (labels != 0.5).expand_as(gap)
                correct = ((gap > 0) == (labels > 0.5)) & decided
            else:  # every pair (i < j) within each group
                i, j = torch.triu_indices(k, k, 1, device=returns.device)
                gap = groups[..., i] - groups[..., j]  # [..., G, k(k-1)/2]
                true_gap = true[:, i] - true[:, j]
                decided = (true_gap != 0).expand_as(gap)
                correct = ((gap > 0) == (true_gap > 0)) & decided
            accuracy = correct.sum() / decided.sum().clamp_min(1)
        return TensorDict(
            loss_preference=_reduce(loss, self.reduction),
            accuracy=accuracy.to(returns.dtype),
            return_gap=gap.abs().mean(),
        )
