"""How a reward module's per-step rewards are computed, and which kernel computes them.

Any TensorDict reward module runs on a selection of its ``in_keys`` (:func:`module_step_rewards`);
a :class:`~torchrl_sors.RewardEnsemble` runs through one of the ``KERNELS``: "autograd" (the plain
module, ``torch.autocast`` for bf16) or "onednn"
(:func:`~torchrl_sors.modules.onednn_kernel.onednn_member_rewards`), "auto" picking one per device
(:func:`resolve_kernel`)."""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase

from torchrl_sors.modules import onednn_kernel as _probe  # the capability probes, read at call time (tests fake them)
from torchrl_sors.modules.onednn_kernel import onednn_member_rewards

__all__ = [
    "KERNELS",
    "Kernel",
    "check_kernel",
    "check_reward_module",
    "kernel_problem",
    "ensemble_step_rewards",
    "kernel_member_rewards",
    "module_step_rewards",
    "resolve_kernel",
    "resolve_precision",
]

Kernel = Literal["auto", "onednn", "autograd"]
KERNELS: tuple[str, ...] = ("auto", "onednn", "autograd")


def check_reward_module(module, owner: str) -> None:
    """Raises unless ``module`` is a callable with non-empty ``in_keys`` and ``out_keys`` (a TensorDict module).

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> check_reward_module(TensorDictModule(torch.nn.Linear(3, 1), ["obs"], ["r"]), "MyLoss")
        >>> check_reward_module(torch.nn.Linear(3, 1), "MyLoss")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        TypeError: MyLoss: the reward model must be a TensorDict module with non-empty in_keys and out_keys ...
    """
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

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> module = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["obs"], out_keys=["r"])
        >>> td = TensorDict(obs=torch.randn(4, 3), batch_size=[4])
        >>> module_step_rewards(module, td, (4,), "MyLoss").shape   # [4, 1] reshaped to the steps
        torch.Size([4])
        >>> "r" in td.keys()                                        # the batch is not written to
        False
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


def check_kernel(kernel: str, precision: str, owner: str) -> None:
    """Raises unless ``kernel`` is one of ``KERNELS`` and this PyTorch build runs it at ``precision``.

    Examples:
        >>> check_kernel("autograd", "fp32", "MyLoss")
        >>> check_kernel("fast", "fp32", "MyLoss")
        Traceback (most recent call last):
        ...
        ValueError: MyLoss: kernel='fast'; expected one of auto, onednn, autograd.
    """
    if kernel not in KERNELS:
        raise ValueError(f"{owner}: kernel={kernel!r}; expected one of {', '.join(KERNELS)}.")
    if kernel == "onednn" and not _probe.onednn_available(precision):
        raise ValueError(f"{owner}: kernel='onednn' at {precision}, but this PyTorch build lacks it.")


def kernel_problem(kernel: str, precision: str, device: torch.device | str = "cpu") -> str | None:
    """The rule that ``kernel`` at ``precision`` on ``device`` breaks, or None where it can run here.

    "onednn" is a CPU kernel, and needs PyTorch's oneDNN fused linear + pointwise op at ``precision``
    (:func:`~torchrl_sors.modules.onednn_kernel.onednn_available`); "auto" and "autograd" run anywhere.

    Examples:
        >>> kernel_problem("autograd", "bf16", "cuda") is None
        True
        >>> kernel_problem("onednn", "fp32", "cuda")
        "reward.kernel=onednn runs on the CPU only (device='cuda')"
    """
    if kernel != "onednn":
        return None
    if torch.device(device).type != "cpu":
        return f"reward.kernel=onednn runs on the CPU only (device={str(device)!r})"
    if not _probe.onednn_available(precision):
        return (
            f"reward.kernel=onednn at reward.precision={precision} needs oneDNN's {precision} kernels, "
            "which this CPU or PyTorch build lacks"
        )
    return None


def resolve_precision(precision: str = "auto", device: torch.device | str = "cpu") -> Literal["fp32", "bf16"]:
    """``precision`` itself, or for "auto": "bf16" on a CPU with bf16 matrix units (AMX or AVX512-BF16,
    :func:`~torchrl_sors.modules.onednn_kernel.native_bf16_matmul`) whose PyTorch runs oneDNN at bf16,
    "fp32" elsewhere and off the CPU (where bf16 is emulated it is slower than fp32).

    Examples:
        >>> resolve_precision("bf16", "cuda")
        'bf16'
        >>> resolve_precision("auto", "cuda")
        'fp32'
    """
    if precision != "auto":
        return precision
    native = torch.device(device).type == "cpu" and _probe.native_bf16_matmul() and _probe.onednn_available("bf16")
    return "bf16" if native else "fp32"


def resolve_kernel(
    kernel: Kernel = "auto", precision: Literal["fp32", "bf16"] = "fp32", device: torch.device | str = "cpu"
) -> Kernel:
    """The kernel a :class:`~torchrl_sors.RewardEnsemble` runs with on ``device``: ``kernel`` itself, or for
    "auto", "onednn" on a CPU whose PyTorch has it at ``precision`` (in fp32 only where PyTorch runs
    AVX-512 kernels, :func:`~torchrl_sors.modules.onednn_kernel.fused_tanh_is_fast`), "autograd" elsewhere.

    Examples:
        >>> resolve_kernel("auto", device="cuda")
        'autograd'
        >>> resolve_kernel("onednn", device="cuda")
        'onednn'
    """
    if kernel != "auto":
        return kernel
    if torch.device(device).type != "cpu" or not _probe.onednn_available(precision):
        return "autograd"
    # bf16 is fast only on bf16 matrix units (AMX, AVX512-BF16), which come with AVX-512
    return "onednn" if precision == "bf16" or _probe.fused_tanh_is_fast() else "autograd"


def kernel_member_rewards(
    net,
    x: torch.Tensor,
    kernel: Kernel = "auto",
    *,
    precision: Literal["fp32", "bf16"] = "fp32",
) -> torch.Tensor:
    """:meth:`RewardEnsemble.member_rewards <torchrl_sors.RewardEnsemble.member_rewards>` of ``net``, computed
    by ``kernel`` (resolved by :func:`resolve_kernel` on ``x``'s device): ``x`` ``[T, in_features]`` (every
    member on every row) or ``[K, T, in_features]`` (member k on ``x[k]``) gives ``[K, T]``.

    Examples:
        >>> import torch
        >>> from torchrl_sors import RewardEnsemble
        >>> net, x = RewardEnsemble(5, num_members=3), torch.randn(8, 5)
        >>> r = kernel_member_rewards(net, x, "onednn")
        >>> r.shape
        torch.Size([3, 8])
        >>> torch.testing.assert_close(r, kernel_member_rewards(net, x, "autograd"))
    """
    kernel = resolve_kernel(kernel, precision, x.device)
    if kernel == "onednn":
        return onednn_member_rewards(net, x, precision=precision)
    if precision == "fp32":
        return net.member_rewards(x)
    with torch.autocast(x.device.type, dtype=torch.bfloat16):
        return net.member_rewards(x).float()


def ensemble_step_rewards(
    net,
    x: torch.Tensor,
    member: torch.Tensor | None,
    kernel: Kernel = "auto",
    *,
    precision: Literal["fp32", "bf16"] = "fp32",
    owner: str = "PreferenceLoss",
) -> torch.Tensor:
    """``[K, T]`` rewards of every member of ``net`` on every step of ``x`` ``[T, in_features]``
    (``member`` None), or ``[T]`` each step's own member's (``member`` ``[T]``: the member of each step),
    computed by ``kernel`` (see :func:`kernel_member_rewards`).

    Examples:
        >>> import torch
        >>> from torchrl_sors import RewardEnsemble
        >>> net, x = RewardEnsemble(5, num_members=3), torch.randn(6, 5)
        >>> member = torch.tensor([2, 0, 0, 1, 2, 1])
        >>> own = ensemble_step_rewards(net, x, member, "autograd")
        >>> torch.testing.assert_close(own, net.member_rewards(x)[member, torch.arange(6)])
    """
    if member is None:
        return kernel_member_rewards(net, x, kernel, precision=precision)
    num_members = net.num_members
    counts = torch.bincount(member, minlength=num_members)
    if counts.numel() != num_members:
        raise ValueError(
            f"{owner}: member_id goes up to {counts.numel() - 1}, but the ensemble has {num_members} members."
        )
    # Each member runs only on its own steps. TrajectoryPairSampler emits them member by member;
    # other callers' steps are sorted first (and the rewards scattered back).
    in_order = bool((member[1:] >= member[:-1]).all())
    order = None if in_order else torch.argsort(member, stable=True)
    if resolve_kernel(kernel, precision, x.device) == "onednn":  # takes ragged member blocks: no padding
        rows = x if in_order else x[order]
        own = onednn_member_rewards(net, rows, precision=precision, member_rows=counts.tolist())
    else:  # gather into a [K, T_max] block (padding only the members' totals to the longest)
        rows, m_sorted = (x, member) if in_order else (x[order], member[order])
        starts = counts.cumsum(0) - counts
        pos = torch.arange(member.numel(), device=member.device) - starts[m_sorted]
        padded = x.new_zeros(num_members, int(counts.max()), x.shape[-1])
        padded[m_sorted, pos] = rows
        own = kernel_member_rewards(net, padded, kernel, precision=precision)[m_sorted, pos]
    return own if order is None else torch.empty_like(own).index_copy_(0, order, own)
