"""The T-REX / Bradley-Terry preference loss of SORS (Memarian, Goo et al., IROS 2021, Eq. 1)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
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
    """Bradley-Terry (T-REX) loss on pairs of whole episodes, one term per ensemble member.

    For each pair (tau_i, tau_j) and each member k, the predicted returns are
    ``R_k(tau) = sum_t discount**t r_k(s_t, a_t)`` and the loss is
    ``BCE_with_logits(R_k(tau_i) - R_k(tau_j), label)``: Eq. (1) of the paper, where the label is 1
    when the first episode has the higher sparse return, 0 when lower, 0.5 on a tie. The loss is
    averaged over pairs and members.

    Input layout (what :class:`~torchrl_sors.TrajectoryPairSampler` writes; any source works):
    a flat ``[T]`` tensordict with the reward net's ``in_keys`` per step, ``episode_id`` (the
    step's episode; episodes ``2i`` and ``2i+1`` form pair ``i``) and ``pair_label`` (the pair's
    label, repeated on every step of the pair). When ``member_id`` (per step) is present, member k
    is trained only on the pairs tagged k (the authors' code: one mini-batch of pairs per member);
    otherwise every member is trained on every pair.

    Returns a TensorDict with ``loss_preference`` and detached metrics: ``accuracy`` (share of
    non-tied pairs that the members order as the label) and ``return_gap`` (mean absolute
    difference of the predicted returns of a pair).

    Args:
        reward_network (RewardEnsemble): the learned reward.

    Keyword Args:
        discount (float): discount of the predicted return. Defaults to 1.0 (the released code; the
            paper text uses a discounted return).
        num_episodes (int, optional): the number of episodes of every sample, if fixed; avoids a
            device sync and keeps the loss compilable. Read from ``episode_id`` otherwise.
        reduction ("mean" | "sum" | "none"): reduction over pairs and members. Defaults to "mean".
        precision ("fp32" | "bf16"): input precision of the reward net's matrix products. "bf16"
            uses the CPU's bf16 matrix units (about 3 significant digits per product); returns and
            the loss are always summed in fp32. Defaults to "fp32".
        kernel ("auto" | "onednn" | "chunked" | "autograd"): how the reward net runs over the
            batch. "onednn": :func:`~torchrl_sors.onednn_reward.onednn_member_rewards`, whole-batch
            oneDNN products with tanh fused in and a hand-written backward (CPU). "chunked":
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
        reward_network: RewardEnsemble,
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
        """The kernel this loss runs on ``device`` ("auto" resolved)."""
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
        x = self.reward_network.inputs(tensordict).reshape(episode_id.numel(), -1)
        member = tensordict.get(keys.member_id, None)
        rewards = self._step_rewards(x, None if member is None else member.reshape(-1))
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
