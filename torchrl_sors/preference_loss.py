"""The T-REX / Bradley-Terry preference loss of SORS (Memarian, Goo et al., IROS 2021, Eq. 1), and its
listwise (Plackett-Luce) generalisation to groups of k episodes."""

from __future__ import annotations

import functools
import itertools
import math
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

__all__ = ["PreferenceLoss", "episode_returns", "bradley_terry_loss", "plackett_luce_loss"]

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
            f"per step: expected {list(steps)} or {[*steps, 1]}. Reduce an ensemble's members to one reward, "
            "and put the reward first in out_keys (a TensorDictSequential: selected_out_keys=[reward key])."
        )
    if not reward.is_floating_point():
        raise TypeError(f"{owner}: the reward model's {out_key!r} must be a floating tensor, got {reward.dtype}.")
    return reward.reshape(steps)


def bradley_terry_loss(returns: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Eq. (1) of the paper for pairs of episodes (2i, 2i+1), one value a pair.

    ``P(first preferred) = sigmoid(R_first - R_second)``; the loss is the binary cross-entropy with
    logits against ``labels`` (1: first preferred, 0: second, 0.5: tie).

    Args:
        returns: ``[..., 2 * P]`` predicted returns (floating).
        labels: ``[P]`` or ``[..., P]`` soft labels in ``[0, 1]``; integer or bool labels are cast
            to the returns' dtype.

    Returns:
        ``[..., P]`` per-pair losses.

    Examples:
        >>> import torch
        >>> R = torch.tensor([2.0, 0.0, 0.0, 1.0])
        >>> bradley_terry_loss(R, torch.tensor([1, 0]))   # int labels, as the float ones
        tensor([0.1269, 0.3133])
    """
    if not returns.is_floating_point():
        raise TypeError(f"bradley_terry_loss: returns must be a floating tensor, got {returns.dtype}.")
    if returns.shape[-1] % 2:
        raise ValueError(f"bradley_terry_loss: returns of shape {tuple(returns.shape)}; the last dim holds 2 * P.")
    pairs = returns.unflatten(-1, (-1, 2))
    logits = pairs[..., 0] - pairs[..., 1]
    labels = torch.as_tensor(labels, device=logits.device).to(logits.dtype)
    try:
        labels = labels.expand_as(logits)
    except RuntimeError:
        raise ValueError(
            f"bradley_terry_loss: labels of shape {tuple(labels.shape)} do not match the {logits.shape[-1]} pairs "
            f"of returns of shape {tuple(returns.shape)}; expected [P] or {list(logits.shape)}."
        ) from None
    bad = ~((labels >= 0) & (labels <= 1))  # NaN is bad too
    if bad.any():
        raise ValueError(
            f"bradley_terry_loss: labels must lie in [0, 1] (1: first preferred, 0: second, 0.5: tie); "
            f"got {labels[bad].unique().tolist()[:5]}."
        )
    return F.binary_cross_entropy_with_logits(logits, labels, reduction="none")


@functools.lru_cache(maxsize=256)
def _suffix_terms(tied: tuple[bool, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """The suffix sets, and their weights, of the tie-averaged Plackett-Luce NLL of one tie pattern.

    ``tied[j]``: positions ``j`` and ``j + 1`` of the true order (best first) have equal returns.
    Under a uniform ordering of a tie block B (positions ``lo..hi-1``), the episodes left at
    position ``i`` of it are a uniform random ``(hi - i)``-subset S of B plus all later blocks, so
    the average of ``sum_i logsumexp(s[suffix_i])`` over the block's ``|B|!`` orderings is
    ``sum_{S non-empty in B} logsumexp(s[S + later]) / C(|B|, |S|)``: ``2**|B| - 1`` terms, not ``|B|!``.
    Returns ``mask [M, k]`` (bool) and ``weight [M]`` (float64), on the CPU.
    """
    k = len(tied) + 1
    bounds = [0, *(j + 1 for j, t in enumerate(tied) if not t), k]
    masks, weights = [], []
    for lo, hi in itertools.pairwise(bounds):
        block = range(lo, hi)
        for size in range(1, hi - lo + 1):
            for subset in itertools.combinations(block, size):
                masks.append([j in subset or j >= hi for j in range(k)])
                weights.append(1.0 / math.comb(hi - lo, size))
    return torch.tensor(masks, dtype=torch.bool), torch.tensor(weights, dtype=torch.float64)


def plackett_luce_loss(
    pred_returns: torch.Tensor, true_returns: torch.Tensor, *, reduction: Literal["mean", "sum", "none"] = "mean"
) -> torch.Tensor:
    """Listwise ranking loss: NLL of each group's order by true return under a Plackett-Luce model.

    Plackett (1975) / Luce (1959): with scores ``s`` (the predicted returns), the probability of an
    order ``pi`` (best first) of k episodes is ``prod_i exp(s_pi(i)) / sum_{j >= i} exp(s_pi(j))``, and
    the loss of a group is ``-log P(its order by true return)``: listwise learning to rank
    (ListMLE, Xia et al., ICML 2008) over whole episodes. Ties in the true returns are averaged over:
    the loss is the mean NLL over all orderings consistent with them (every order of each tie
    block), i.e. the cross-entropy against the uniform distribution on those orderings. For k = 2
    this is exactly :func:`bradley_terry_loss`, the SORS Eq. (1), a tie included (label 0.5). (The
    NLL of the averaged likelihood instead would be ``log 2`` on a tied pair whatever the scores.)

    Args:
        pred_returns: ``[..., G, k]`` predicted returns (leading dims, e.g. ensemble members, kept).
        true_returns: ``[G, k]`` (or ``[..., G, k]``) sparse returns that define each group's order.

    Keyword Args:
        reduction ("mean" | "sum" | "none"): over groups (and leading dims); "none" gives
            ``[..., G]``. Defaults to "mean".

    Examples:
        >>> import torch
        >>> pred = torch.tensor([[2.0, 0.0, 1.0]])
        >>> true = torch.tensor([[3.0, 1.0, 2.0]])       # order: episode 0, then 2, then 1
        >>> round(plackett_luce_loss(pred, true).item(), 4)   # -log(e^2/(e^2+e^1+e^0) * e^1/(e^1+e^0))
        0.7209
        >>> R, labels = torch.randn(6), torch.tensor([1.0, 0.5, 0.0])   # k = 2: Bradley-Terry
        >>> bool(torch.isclose(plackett_luce_loss(R.view(3, 2), R.new_tensor([[1, 0], [0, 0], [0, 1]])),
        ...                    bradley_terry_loss(R, labels).mean()))
        True
    """
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"plackett_luce_loss: reduction={reduction!r}; expected 'mean', 'sum' or 'none'.")
    if pred_returns.dim() < 2 or pred_returns.shape[-1] < 2:
        raise ValueError(
            f"plackett_luce_loss: pred_returns has shape {tuple(pred_returns.shape)}; expected [..., G, k], k >= 2."
        )
    try:
        true = true_returns.to(pred_returns.device).expand(pred_returns.shape)
    except RuntimeError:
        raise ValueError(
            f"plackett_luce_loss: true_returns of shape {tuple(true_returns.shape)} do not match pred_returns "
            f"of shape {tuple(pred_returns.shape)}; expected [G, k] or the same shape."
        ) from None
    if not torch.isfinite(true).all():
        raise ValueError("plackett_luce_loss: true_returns must be finite.")
    k = pred_returns.shape[-1]
    order = torch.argsort(true.reshape(-1, k), dim=-1, descending=True, stable=True)
    scores = pred_returns.reshape(-1, k).gather(-1, order)  # best first
    ranked = true.reshape(-1, k).gather(-1, order)
    patterns, pattern_of = torch.unique(ranked[:, 1:] == ranked[:, :-1], dim=0, return_inverse=True)
    lse = scores.new_zeros(scores.shape[0])
    for p, pattern in enumerate(patterns.tolist()):  # one pass per tie pattern (one without ties)
        rows = (pattern_of == p).nonzero().squeeze(-1)
        mask, weight = _suffix_terms(tuple(pattern))
        s = scores[rows].unsqueeze(-2).masked_fill(~mask.to(scores.device), -math.inf)
        lse = lse.index_copy(0, rows, s.logsumexp(-1) @ weight.to(scores))
    loss = (lse - scores.sum(-1)).reshape(pred_returns.shape[:-1])
    return _reduce(loss, reduction)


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

    **Listwise ranking** (``group_size=k > 2``): the sample holds groups of k episodes (what
    :class:`~torchrl_sors.group_sampler.TrajectoryGroupSampler` writes: episodes ``g*k .. g*k+k-1``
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
        """

        episode_id: NestedKey = "episode_id"
        pair_label: NestedKey = "pair_label"
        member_id: NestedKey = "member_id"
        episode_return: NestedKey = "episode_return"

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

    def _check_layout(
        self, episode_id: torch.Tensor, num_episodes: int, member: torch.Tensor | None, step_label: torch.Tensor | None
    ) -> None:
        """Refuses a sample whose ids, members or labels do not describe whole pairs (groups) of episodes.

        Every episode ``0..num_episodes-1`` has a step; with ``discount < 1`` each episode's steps are
        one contiguous block; ``member_id`` and ``pair_label`` are the same on every step of a pair
        (group). A few passes over the ids (per-episode min and max of each entry) and two device
        syncs, whatever the batch size; the error path finds what to name.
        """
        keys, k = self.tensor_keys, self.group_size
        span = torch.stack(episode_id.aminmax()).tolist()
        if span[0] < 0:
            raise ValueError(
                f"PreferenceLoss: {keys.episode_id!r} holds negative ids ({span[0]}); episodes are 0, 1, ..."
            )
        if span[1] != num_episodes - 1:
            raise ValueError(
                f"PreferenceLoss: num_episodes={num_episodes}, but {keys.episode_id!r} goes up to {span[1]}; "
                f"expected ids 0..{num_episodes - 1} (num_episodes=None reads the count from the ids)."
            )
        if member is not None and (
            member.is_floating_point() or member.dtype == torch.bool or member.numel() != episode_id.numel()
        ):
            raise TypeError(
                f"PreferenceLoss: {keys.member_id!r} must be an integer tensor with one value per step "
                f"({episode_id.numel()}); got {member.dtype} with {member.numel()} values."
            )
        # per episode, the min and max of each entry (float32: exact for member ids and labels);
        # an episode without a step keeps the initial +inf
        entries = [(keys.member_id, member)] if member is not None else []
        entries += [(keys.pair_label, step_label)] if step_label is not None else []
        low, high = [], []
        for _, values in entries:
            values = values.to(torch.float32)
            low.append(values.new_full((num_episodes,), math.inf).scatter_reduce_(0, episode_id, values, "amin"))
            high.append(values.new_full((num_episodes,), -math.inf).scatter_reduce_(0, episode_id, values, "amax"))
        missing = torch.isinf(low[-1]) if low else torch.bincount(episode_id, minlength=num_episodes) == 0
        flags = [missing.any(), (low[0] < 0).any() if member is not None else missing.new_zeros(())]
        for lo, hi in zip(low, high, strict=True):  # one value per pair (group): its min = its max
            flags.append((lo.view(-1, k).amin(-1) != hi.view(-1, k).amax(-1)).any())
        contiguous = self.discount != 1.0
        if contiguous:  # one block per episode: num_episodes - 1 changes of id
            flags.append(torch.count_nonzero(episode_id[1:] != episode_id[:-1]) != num_episodes - 1)
        flags = torch.stack(flags).tolist()
        if not any(flags):
            return
        unit = "pair" if k == 2 else "group"
        if flags[0]:
            missing = missing.nonzero().squeeze(-1).tolist()
            raise ValueError(
                f"PreferenceLoss: episode(s) {missing[:5]} of 0..{num_episodes - 1} have no step in "
                f"{keys.episode_id!r}; every episode of each {unit} needs its steps (ids must not have gaps)."
            )
        if flags[1]:
            raise ValueError(
                f"PreferenceLoss: {keys.member_id!r} holds negative ids ({int(member.min())}); members are 0, 1, ..."
            )
        for (key, values), lo, hi, flag in zip(entries, low, high, flags[2:], strict=False):
            if flag:
                bad = (lo.view(-1, k).amin(-1) != hi.view(-1, k).amax(-1)).nonzero().squeeze(-1)
                g = int(bad[0])
                raise ValueError(
                    f"PreferenceLoss: {key!r} differs between the steps of {unit}(s) {bad[:5].tolist()}, which "
                    f"must share one value ({unit} g is episodes {k}g..{k}g+{k - 1}); {unit} {g} holds "
                    f"{values[episode_id // k == g].unique().tolist()[:5]}."
                )
        starts = torch.cat([episode_id.new_ones(1, dtype=torch.bool), episode_id[1:] != episode_id[:-1]])
        split = (torch.bincount(episode_id[starts], minlength=num_episodes) > 1).nonzero().squeeze(-1).tolist()
        raise ValueError(
            f"PreferenceLoss: with discount={self.discount}, each episode's steps must be one contiguous "
            f"block in time order, but episode(s) {split[:5]} of {keys.episode_id!r} are split into several "
            "blocks (interleaved with other episodes); group each episode's steps, in time order."
        )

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
            self._check_layout(episode_id, num_episodes, member if self.is_ensemble else None, step_label)
        if self.is_ensemble:
            x = self.reward_network.inputs(tensordict).reshape(episode_id.numel(), -1)
            rewards = self._step_rewards(x, member)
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
