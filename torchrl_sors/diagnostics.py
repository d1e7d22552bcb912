"""Reward-learning diagnostics: does r_theta order trajectories as the true reward does?"""

from __future__ import annotations

import torch

__all__ = ["kendall_tau"]


def kendall_tau(x: torch.Tensor, y: torch.Tensor) -> float:
    """Kendall's tau-b rank correlation of two 1-D tensors (ties handled); nan if undefined.

    Written by hand (O(n^2), vectorised) because neither torch nor TorchRL has it and SciPy is not
    a dependency; n is a few dozen episodes here.

    Examples:
        >>> kendall_tau(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([10.0, 20.0, 30.0]))
        1.0
        >>> kendall_tau(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([3.0, 2.0, 1.0]))
        -1.0
    """
    if x.shape != y.shape or x.dim() != 1:
        raise ValueError(
            f"kendall_tau: expected two 1-D tensors of equal size, got {tuple(x.shape)} and {tuple(y.shape)}."
        )
    dx = torch.sign(x[:, None] - x[None, :]).triu(1)
    dy = torch.sign(y[:, None] - y[None, :]).triu(1)
    denom = torch.sqrt((dx != 0).sum().double() * (dy != 0).sum().double())
    if denom == 0:
        return float("nan")
    return float((dx * dy).sum() / denom)
