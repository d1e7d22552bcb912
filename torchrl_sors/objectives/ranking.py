"""Ranking losses over whole episodes, on plain tensors: per-episode returns from per-step rewards,
the Bradley-Terry loss on pairs (SORS, Memarian, Goo et al., IROS 2021, Eq. 1) and its listwise
Plackett-Luce generalisation to groups of k episodes."""

from __future__ import annotations

import functools
import itertools
import math
from typing import Literal

import torch
import torch.nn.functional as F
from torchrl.objectives.utils import _reduce

__all__ = ["episode_returns", "bradley_terry_loss", "plackett_luce_loss"]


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

    Examples:
        >>> import torch
        >>> rewards = torch.tensor([1.0, 1.0, 0.0, 0.5])     # two episodes of two steps
        >>> episode_id = torch.tensor([0, 0, 1, 1])
        >>> episode_returns(rewards, episode_id, 2)
        tensor([2.0000, 0.5000])
        >>> episode_returns(rewards, episode_id, 2, discount=0.5)   # 1 + 0.5 * 1, 0 + 0.5 * 0.5
        tensor([1.5000, 0.2500])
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
