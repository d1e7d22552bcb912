"""The T-REX / Bradley-Terry preference loss of SORS (Memarian, Goo et al., IROS 2021, Eq. 1)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _reduce

from torchrl_sors.chunked_reward import chunked_member_rewards
from torchrl_sors.onednn_reward import onednn_available, onednn_member_rewards
from torchrl_sors.reward_ensemble import RewardEnsemble

__all__ = ["PreferenceLoss", "episode_returns", "bradley_terry_loss"]

Kernel = Literal["auto", "onednn", "chunked", "autograd"]
KERNELS: tuple[str, ...] = ("auto", "onednn", "chunked", "autograd")


def episode_returns(
    step_rewards: torch.Tensor, episode_id: torch.Tensor, num_episodes: int, *, discount: float = 1.0
) -> torch.Tensor:
    """Sums per-step rewards into per-episode returns.

    Args:
        step_rewards: ``[..., T]`` rewards (leading dims, e.g. ensemble members, are kept).
        episode_id: ``[T]`` int64, the episode of each step, in ``[0, num_episodes)``. With
            ``discount < 1`` each episode's steps must be contiguous and in time order.
        num_episodes: number of episodes (static, so the function stays compilable).
        discount: return = sum_t discount**t r_t. Defaults to 1 (the authors' code).

    Returns:
        ``[..., num_episodes]``.
    """
    if discount != 1.0:
        steps = torch.arange(episode_id.numel(), device=episode_id.device)
        starts = torch.full((num_episodes,), episode_id.numel(), device=episode_id.device, dtype=steps.dtype)
        starts = starts.scatter_reduce(0, episode_id, steps, reduce="amin")
        step_rewards = step_rewards * discount ** (steps - starts[episode_id]).to(step_rewards.dtype)
    out = step_rewards.new_zeros(*step_rewards.shape[:-1], num_episodes)
    return out.index_add_(-1, episode_id, step_rewards)


def check_reward_module(module, owner: str) -> None:
    """Raises unless ``module`` is a callable with non-empty ``in_keys`` and ``out_keys`` (a TensorDict module)."""
    in_keys, out_keys = getattr(module, "in_keys", None), getattr(module, "out_keys", None)
    if not callable(module) or not in_keys or not out_keys:
        raise TypeError(
            f"{owner}: the reward model must be a TensorDict module with non-empty in_keys and out_keys "
            f"(e.g. TensorDictModule(net, in_keys=['observation', 'action'], out_keys=['learned_reward'])); "
            f"got {type(module).__name__} with in_keys={in_keys!r}, out_keys={out_keys!r}."
        )


def module_step_rewards(
    module, tensordict: TensorDictBase, steps: tuple[int, ...], owner: str, *, device: torch.device | None = None
) -> torch.Tensor:
    """The reward, shaped ``steps``, that a TensorDict module writes under its ``out_keys[0]``.

    The module runs on a selection of ``tensordict``'s entries (its ``in_keys``, moved to ``device``
    if given): a new TensorDict sharing those tensors, so what it writes never reaches
    ``tensordict``. Its output must be one reward per step: shaped ``steps`` or ``(*steps, 1)``.
    """
    selected = tensordict.select(*module.in_keys, strict=False)
    missing = [key for key in module.in_keys if selected.get(key, None) is None]
    if missing:
        raise KeyError(
            f"{owner}: the reward model reads {', '.join(map(str, missing))}, which the batch lacks. Entries "
            f"present: {', '.join(sorted(map(str, tensordict.keys(True, True))))}."
        )
    if device is not None:
        selected = selected.to(device)
    result = module(selected)
    result = selected if result is None else result
    out_key = module.out_keys[0]
    reward = result.get(out_key, None) if isinstance(result, TensorDictBase) else None
    if not isinstance(reward, torch.Tensor):
        raise KeyError(f"{owner}: the reward model wrote no tensor under its out_keys[0]={out_key!r}.")
    steps = tuple(steps)
    if tuple(reward.shape) not in (steps, (*steps, 1)):
        raise ValueError(
            f"{owner}: the reward model's {out_key!r} has shape {tuple(reward.shape)}; expected one reward "
            f"per step, {steps} or {(*steps, 1)}: reduce an ensemble's members to one reward, and put the "
            "reward first in out_keys (a TensorDictSequential: selected_out_keys=[reward key])."
        )
    if not reward.is_floating_point():
        raise TypeError(f"{owner}: the reward model's {out_key!r} must be a floating tensor, got {reward.dtype}.")
    return reward.reshape(steps)


def bradley_terry_loss(returns: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Eq. (1) of the paper for pairs of episodes (2i, 2i+1), one value a pair.

    ``P(first preferred) = sigmoid(R_first - R_second)``; the loss is the binary cross-entropy with
    logits against ``labels`` (1: first preferred, 0: second, 0.5: tie).

    Args:
        returns: ``[..., 2 * P]`` predicted returns.
        labels: ``[P]`` or ``[..., P]`` soft labels.

    Returns:
        ``[..., P]`` per-pair losses.
    """
    pairs = returns.unflatten(-1, (-1, 2))
    logits = pairs[..., 0] - pairs[..., 1]
    return F.binary_cross_entropy_with_logits(logits, labels.expand_as(logits), reduction="none")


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

    Returns a TensorDict with ``loss_preference`` and detached metrics: ``accuracy`` (share of
    non-tied pairs that the model (each member) orders as the label) and ``return_gap`` (mean
    absolute difference of the predicted returns of a pair).

    Args:
        reward_network (RewardEnsemble or TensorDict module): the learned reward (see above).

    Keyword Args:
        discount (float): discount of the predicted return. Defaults to 1.0 (the released code; the
            paper text uses a discounted return).
        num_episodes (int, optional): the number of episodes of every sample, if fixed; avoids a
            device sync and keeps the loss compilable. Read from ``episode_id`` otherwise.
        reduction ("mean" | "sum" | "none"): reduction over pairs and members. Defaults to "mean".
        precision ("fp32" | "bf16"): input precision of a :class:`~torchrl_sors.RewardEnsemble`'s
            matrix products. "bf16" uses the CPU's bf16 matrix units (about 3 significant digits per
            product); returns and the loss are always summed in fp32. Other modules: "fp32" only.
            Defaults to "fp32".
        kernel ("auto" | "onednn" | "chunked" | "autograd"): how a
            :class:`~torchrl_sors.RewardEnsemble` runs over the batch (other modules: "auto" or
            "autograd", both the module itself under autograd). "onednn":
            :func:`~torchrl_sors.onednn_reward.onednn_member_rewards`, whole-batch oneDNN products
            with tanh fused in and a hand-written backward (CPU). "chunked":
            :func:`~torchrl_sors.chunked_reward.chunked_member_rewards`, ``chunk_size`` rows per
            member at a time with a hand-written backward. "autograd": the plain module
            (``torch.autocast`` for bf16). All three compute the same values in fp32 (to float
            summation order). "auto" (default) takes "onednn" on a CPU whose PyTorch has it,
            "chunked" on other CPUs and "autograd" elsewhere.
        chunk_size (int): rows per member per chunk of the "chunked" kernel. Defaults to 1024.
        check_finite (bool): raise ``FloatingPointError`` on a non-finite loss. Defaults to True.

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
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            episode_id (NestedKey): the episode of each step.
            pair_label (NestedKey): the label of each step's pair.
            member_id (NestedKey): the ensemble member a step's pair belongs to (optional entry).
        """

        episode_id: NestedKey = "episode_id"
        pair_label: NestedKey = "pair_label"
        member_id: NestedKey = "member_id"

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
        chunk_size: int = 1024,
        check_finite: bool = True,
    ):
        super().__init__()
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"PreferenceLoss: discount={discount!r} must be in (0, 1].")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"PreferenceLoss: reduction={reduction!r}; expected 'mean', 'sum' or 'none'.")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"PreferenceLoss: precision={precision!r}; expected 'fp32' or 'bf16'.")
        if num_episodes is not None and (num_episodes < 2 or num_episodes % 2):
            raise ValueError(f"PreferenceLoss: num_episodes={num_episodes!r} must be a positive even number.")
        # A plain submodule (no functional copy): its parameters are the ones RewardRelabel reads.
        self.reward_network = reward_network
        self.discount = discount
        self.num_episodes = num_episodes
        self.reduction = reduction
        self.precision = precision
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"PreferenceLoss: chunk_size={chunk_size!r} must be a positive integer.")
        if kernel not in KERNELS:
            raise ValueError(f"PreferenceLoss: kernel={kernel!r}; expected one of {', '.join(KERNELS)}.")
        if kernel == "onednn" and not onednn_available(precision):
            raise ValueError(f"PreferenceLoss: kernel='onednn' at {precision}, but this PyTorch build lacks it.")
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
        self.chunk_size = chunk_size
        self.check_finite = check_finite

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return [*self.reward_network.in_keys, keys.episode_id, keys.pair_label]

    @property
    def out_keys(self):
        return ["loss_preference", "accuracy", "return_gap"]

    def resolved_kernel(self, device: torch.device | str = "cpu") -> Kernel:
        """The kernel this loss runs on ``device`` ("auto" resolved; "autograd" for a non-ensemble module)."""
        if not self.is_ensemble:
            return "autograd"
        if self.kernel != "auto":
            return self.kernel
        if torch.device(device).type != "cpu":
            return "autograd"
        return "onednn" if onednn_available(self.precision) else "chunked"

    def _member_rewards(self, x: torch.Tensor) -> torch.Tensor:
        kernel = self.resolved_kernel(x.device)
        if kernel == "onednn":
            return onednn_member_rewards(self.reward_network, x, precision=self.precision)
        if kernel == "chunked":
            return chunked_member_rewards(self.reward_network, x, chunk_size=self.chunk_size, precision=self.precision)
        if self.precision == "fp32":
            return self.reward_network.member_rewards(x)
        with torch.autocast(x.device.type, dtype=torch.bfloat16):
            return self.reward_network.member_rewards(x).float()

    def _step_rewards(self, x: torch.Tensor, member: torch.Tensor | None) -> torch.Tensor:
        """``[K, T]`` rewards of every member on every step, or ``[T]`` each step's own member's."""
        net = self.reward_network
        if member is None:
            return self._member_rewards(x)
        num_members = net.num_members
        counts = torch.bincount(member, minlength=num_members)
        if counts.numel() != num_members:
            raise ValueError(
                f"PreferenceLoss: member_id goes up to {counts.numel() - 1}, but the ensemble has "
                f"{num_members} members."
            )
        # Each member runs only on its own steps. TrajectoryPairSampler emits them member by member;
        # other callers' steps are sorted first (and the rewards scattered back).
        in_order = bool((member[1:] >= member[:-1]).all())
        order = None if in_order else torch.argsort(member, stable=True)
        if self.resolved_kernel(x.device) == "onednn":  # takes ragged member blocks: no padding
            rows = x if in_order else x[order]
            own = onednn_member_rewards(net, rows, precision=self.precision, member_rows=counts.tolist())
        else:  # gather into a [K, T_max] block (padding only the members' totals to the longest)
            rows, m_sorted = (x, member) if in_order else (x[order], member[order])
            starts = counts.cumsum(0) - counts
            pos = torch.arange(member.numel(), device=member.device) - starts[m_sorted]
            padded = x.new_zeros(num_members, int(counts.max()), x.shape[-1])
            padded[m_sorted, pos] = rows
            own = self._member_rewards(padded)[m_sorted, pos]
        return own if order is None else torch.empty_like(own).index_copy_(0, order, own)

    def _entry(self, tensordict: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"PreferenceLoss: the sample has no {key!r} entry ({what}). TrajectoryPairSampler writes "
                f"'episode_id' and 'pair_label' into every pair sample (pair_rb.sample() or "
                f"sampler.sample_pairs()); name yours with loss.set_keys(...). Entries present: "
                f"{sorted(map(str, tensordict.keys(True, True)))}."
            )
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        episode_id = self._entry(tensordict, keys.episode_id, "each step's episode").reshape(-1)
        if episode_id.is_floating_point() or episode_id.dtype == torch.bool:
            raise TypeError(f"PreferenceLoss: {keys.episode_id!r} must be an integer tensor, got {episode_id.dtype}.")
        step_label = self._entry(tensordict, keys.pair_label, "each step's pair label").reshape(-1)
        bad = ~((step_label >= 0) & (step_label <= 1))  # NaN is bad too
        if bad.any():
            raise ValueError(
                f"PreferenceLoss: {keys.pair_label!r} must lie in [0, 1] (1: the pair's first episode "
                f"preferred, 0: the second, 0.5: a tie); got {step_label[bad].unique().tolist()[:5]}."
            )
        num_episodes = self.num_episodes if self.num_episodes is not None else int(episode_id.max()) + 1
        if num_episodes % 2:
            raise ValueError(f"PreferenceLoss: got {num_episodes} episodes; pairs need an even number.")
        member = tensordict.get(keys.member_id, None)
        if self.is_ensemble:
            x = self.reward_network.inputs(tensordict).reshape(episode_id.numel(), -1)
            rewards = self._step_rewards(x, None if member is None else member.reshape(-1))
        else:
            if member is not None:
                raise ValueError(
                    f"PreferenceLoss: the sample has a {keys.member_id!r} entry (per-member pairs, from "
                    f"TrajectoryPairSampler(num_members=...)), but a {type(self.reward_network).__name__} "
                    "has no members to route them to (only RewardEnsemble does). Draw pairs with "
                    f"num_members=None, or drop the entry (td.exclude({keys.member_id!r})) to train on "
                    "every pair as one set."
                )
            rewards = module_step_rewards(self.reward_network, tensordict, (episode_id.numel(),), "PreferenceLoss")
        returns = episode_returns(rewards, episode_id, num_episodes, discount=self.discount)
        step_label = step_label.to(returns.dtype)
        labels = step_label.new_zeros(num_episodes // 2).scatter_(0, episode_id // 2, step_label)
        loss = bradley_terry_loss(returns, labels)
        if self.check_finite and not torch.isfinite(loss).all():
            raise FloatingPointError(f"PreferenceLoss: non-finite loss (predicted returns {returns.detach()}).")
        with torch.no_grad():
            pairs = returns.unflatten(-1, (-1, 2))
            gap = pairs[..., 0] - pairs[..., 1]
            decided = (labels != 0.5).expand_as(gap)
            correct = ((gap > 0) == (labels > 0.5)) & decided
            accuracy = correct.sum() / decided.sum().clamp_min(1)
        return TensorDict(
            loss_preference=_reduce(loss, self.reduction),
            accuracy=accuracy.to(returns.dtype),
            return_gap=gap.abs().mean(),
        )
