"""The reward ensemble's forward and backward as whole-batch oneDNN products with tanh fused in.

One preference SGD step runs every ensemble member over every step of 20 whole episodes (80,000
rows with 1000-step episodes). :func:`onednn_member_rewards` computes what
:meth:`RewardEnsemble.member_rewards` computes, differentiated by hand: each member's layer is
one oneDNN matrix product with the tanh applied inside it (``torch.ops.mkldnn._linear_pointwise``,
the fused linear + pointwise op that inductor emits on CPU). The fusion removes the separate tanh
pass and, in bf16, both dtype conversions per layer: the product accumulates in fp32 on the CPU's
bf16 matrix units and writes
the bf16 tanh output directly. Neither TorchRL nor eager PyTorch exposes this fusion otherwise,
hence the hand-written backward (dz = dh * (1 - h**2), dW = h_prev^T dz) on top of it.

Precision: in fp32 rewards and gradients equal autograd's up to float summation order. In bf16
the inputs, every tanh output and every backward product are bf16 (fp32 accumulation inside each
product, over all of a member's rows at once), while the features meet the head and the rewards
are summed in fp32: rewards carry about 1e-3 relative error, gradients about 5e-3, and the
parameters and gradients that the optimiser sees stay fp32.

The whole-batch activations are 5 MB arrays per member and layer in bf16; their first touch
costs page faults unless freed memory is kept by the allocator (see :mod:`torchrl_sors.trainer.malloc`).
``_linear_pointwise`` is an internal op of PyTorch's oneDNN backend, not a public API:
:func:`onednn_available` checks for it, and ``PreferenceLoss(kernel="auto")`` falls back to
autograd where it is missing, and in fp32 on CPUs without AVX-512 (:func:`fused_tanh_is_fast`);
the tests check the kernel against autograd.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Literal

import torch
from torch.autograd.function import once_differentiable

__all__ = ["fused_tanh_is_fast", "onednn_available", "onednn_member_rewards"]

Precision = Literal["fp32", "bf16"]
_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}

#: Every member's rows are padded to a multiple of this. oneDNN builds a kernel for each new
#: matrix shape, and row counts that are not a multiple of 16 run slowly; with buckets the shapes
#: repeat from step to step and hit its cache. 64 against the earlier 512, on 1 thread, fp32,
#: Hopper-sized steps of 4 x 500-900 rows: 5.1-5.5 against 6.6-8.5 ms per forward + backward (the
#: padding was 30-45% of the rows); exact row counts (no bucket): 10.4-11.9 ms.
ROW_BUCKET = 64

#: In fp32 the backward walks each member's rows in blocks of this many (a multiple of
#: ROW_BUCKET), so that its elementwise passes stay in the L2 cache: 143 against 165-173 ms per
#: HalfCheetah-sized step on 1 thread. In bf16 the smaller products cost more per call than the
#: cache saves (83 against 82 ms), so bf16 runs each member's backward whole.
FP32_BACKWARD_ROWS = 1024


def native_bf16_matmul() -> bool:
    """Whether this CPU has bf16 matrix units (AMX tiles or AVX512-BF16), where bf16 products are
    fast; elsewhere oneDNN emulates them and bf16 is slower than fp32."""
    cpu = torch.cpu
    return bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)()) or bool(
        getattr(cpu, "_is_avx512_bf16_supported", lambda: False)()
    )


def fused_tanh_is_fast() -> bool:
    """Whether this CPU runs oneDNN's fused linear + tanh faster than separate products and ATen's
    tanh in fp32: where PyTorch dispatches AVX-512 kernels. On an AVX2-only CPU (AMD EPYC, 1 thread)
    the fused tanh costs ~9 ns per element against ATen's 5, and the plain autograd path took 586 /
    160 / 57 ms per released-net step of 1000 / 300 / 100-step episodes against oneDNN's 596 / 183 /
    65; on an AVX-512 Xeon oneDNN took 140.9 against 224.4 ms at 1000 steps."""
    return torch.backends.cpu.get_cpu_capability().startswith("AVX512")


def onednn_available(precision: Precision = "fp32") -> bool:
    """Whether this PyTorch build can run :func:`onednn_member_rewards` at ``precision`` on CPU."""
    ops = getattr(torch.ops, "mkldnn", None)
    if not torch.backends.mkldnn.is_available() or not hasattr(ops, "_linear_pointwise"):
        return False
    return precision == "fp32" or bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _linear_tanh(x: torch.Tensor, weight_t: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """tanh(x @ weight_t.T + bias) in one oneDNN call (``weight_t`` is ``[out, in]``)."""
    return torch.ops.mkldnn._linear_pointwise(x, weight_t, bias, "tanh", [], "")


def _padded(rows: int) -> int:
    """``rows`` rounded up to a multiple of :data:`ROW_BUCKET`."""
    return -(-rows // ROW_BUCKET) * ROW_BUCKET


class _OneDNNEnsembleRewards(torch.autograd.Function):
    """Rewards ``[T]`` of a tanh ensemble MLP with a linear head, member ``k`` on rows ``bounds[k]``.

    Gradients only for the parameters.
    """

    @staticmethod
    def forward(ctx, x, head, dtype, bounds, *params):
        weights, biases = params[: len(params) // 2], params[len(params) // 2 :]
        num_members, num_features = head.shape[0], weights[-1].shape[-1]
        # Each member's block is padded with zero rows to a multiple of ROW_BUCKET, and the first
        # layer's bias rides on a constant input column (its gradient then comes out of the
        # weight-gradient product instead of a separate reduction).
        padded = [_padded(end - start) for start, end in bounds]
        offsets = [0, *itertools.accumulate(padded)]
        x1 = x.new_zeros(offsets[-1], x.shape[-1] + 1, dtype=dtype)
        x1[:, -1] = 1.0
        for (start, end), offset in zip(bounds, offsets):
            x1[offset : offset + end - start, :-1] = x[start:end]
        weights_t = [torch.cat([weights[0], biases[0]], dim=1).mT, *(w.mT for w in weights[1:])]  # [K, out, in]
        low = [w.to(dtype).contiguous() for w in weights_t]
        bias_t = [None, *(b.reshape(num_members, -1).to(dtype) for b in biases[1:])]
        head_w = head[:, :num_features, None]
        rewards = x.new_empty(x.shape[0])
        activations = []  # per member: its input, then every layer's tanh output
        for k, ((start, end), offset, rows) in enumerate(zip(bounds, offsets, padded)):
            h = x1[offset : offset + rows]
            layers = [h]
            # A Python loop over the members (4 iterations of whole-batch, millisecond-long products):
            # the fused op takes 2-D weights only, and the batched-matmul kernels that avoid the loop
            # (a 1024-row chunked kernel, autograd) measured slower (bf16: 121 and 146 ms against 77 per step).
            for w, b in zip(low, bias_t):
                h = _linear_tanh(h, w[k], None if b is None else b[k])
                layers.append(h)
            # the features (4 by default) meet the head in fp32: rewards are not rounded to bf16
            phi = layers[-1] = h.float()
            activations.append(layers)
            rewards[start:end] = (phi[: end - start] @ head_w[k]).squeeze(-1)
            if head.shape[-1] > num_features:  # the constant bias feature
                rewards[start:end] += head[k, num_features]
        ctx.activations, ctx.weights_t, ctx.dtype, ctx.bounds = activations, low, dtype, bounds
        ctx.save_for_backward(head)
        return rewards

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_rewards):
        (head,) = ctx.saved_tensors
        weights_t, dtype, bounds = ctx.weights_t, ctx.dtype, ctx.bounds
        num_features = weights_t[-1].shape[1]
        head_w = head[:, None, :num_features]
        grad_w = [torch.zeros(w.shape) for w in weights_t]  # [K, out, in], as the products give them
        grad_b = [torch.zeros(w.shape[0], 1, w.shape[1]) for w in weights_t[1:]]
        grad_head = torch.zeros_like(head)
        ones = torch.ones(1, max(_padded(end - start) for start, end in bounds), dtype=dtype)
        block = FP32_BACKWARD_ROWS if dtype == torch.float32 else None
        for k, ((start, end), layers) in enumerate(zip(bounds, ctx.activations)):
            g_all = grad_rewards.new_zeros(layers[-1].shape[0], 1)  # zero on the padding rows: they add nothing
            g_all[: end - start, 0] = grad_rewards[start:end]
            if head.shape[-1] > num_features:
                grad_head[k, num_features:] = g_all.sum()
            step = block or max(g_all.shape[0], 1)
            for first in range(0, g_all.shape[0], step):
                rows = slice(first, first + step)
                phi, g = layers[-1][rows], g_all[rows]
                grad_head[k, :num_features] += (g.mT @ phi).squeeze(0)
                dz = torch.ops.aten.tanh_backward(g @ head_w[k], phi).to(dtype)
                for i in range(len(weights_t) - 1, -1, -1):
                    below = layers[i][rows]
                    # the product with the narrow side (the input's few features, the 4 outputs) as its
                    # rows was the faster layout in both cases (measured: ~5 ms less per step for the first)
                    grad_w[i][k] += (below.mT @ dz).mT if i == 0 else dz.mT @ below
                    if i > 0:
                        grad_b[i - 1][k] += ones[:, : dz.shape[0]] @ dz
                        dz = torch.ops.aten.tanh_backward(dz @ weights_t[i][k], below)
        ctx.activations = ctx.weights_t = None  # free the activations now
        grad_w = [w.mT for w in grad_w]
        grad_w[0], grad_b0 = grad_w[0][:, :-1], grad_w[0][:, -1:]
        return (None, grad_head, None, None, *grad_w, grad_b0, *grad_b)


def onednn_member_rewards(
    net, x: torch.Tensor, *, precision: Precision = "fp32", member_rows: Sequence[int] | None = None
) -> torch.Tensor:
    """Every member's rewards, as :meth:`RewardEnsemble.member_rewards`, through fused oneDNN products.

    Differentiable with respect to ``net``'s parameters (not ``x``). CPU only; see
    :func:`onednn_available`.

    Args:
        net (RewardEnsemble): the ensemble (tanh layers with biases, unit-norm head).
        x: ``[T, in_features]`` (every member sees every step) or ``[K, T, in_features]``; with
            ``member_rows``, ``[T, in_features]`` sorted by member.

    Keyword Args:
        precision ("fp32" | "bf16"): precision of the products and activations. Defaults to "fp32".
        member_rows (sequence of int, optional): rows of each member, in order (summing to ``T``):
            member k runs only on its own block of ``x``, with no padding to equal lengths.

    Returns:
        ``[K, T]`` (fp32), or ``[T]`` (each row's own member's reward) with ``member_rows``.

    Examples:
        >>> import torch
        >>> from torchrl_sors import RewardEnsemble
        >>> net = RewardEnsemble(6)
        >>> x = torch.randn(4, 300, 6)
        >>> r = onednn_member_rewards(net, x)
        >>> torch.allclose(r, net.member_rewards(x), atol=1e-5)
        True
        >>> r.sum().backward()
        >>> net.layers[0].weight.grad.shape
        torch.Size([4, 6, 128])
        >>> own = onednn_member_rewards(net, x[:, :2].reshape(8, 6), member_rows=[2, 2, 2, 2])
        >>> torch.allclose(own, r[:, :2].reshape(8), atol=1e-5)
        True
    """
    if precision not in _DTYPES:
        raise ValueError(f"onednn_member_rewards: precision={precision!r}; expected one of {sorted(_DTYPES)}.")
    if x.device.type != "cpu":
        raise ValueError(f"onednn_member_rewards: input is on {x.device}; oneDNN runs on cpu only.")
    if not onednn_available(precision):
        raise RuntimeError(f"onednn_member_rewards: this PyTorch build has no oneDNN {precision} linear + tanh.")
    if x.shape[-1] != net.in_features:
        raise ValueError(f"onednn_member_rewards: input has {x.shape[-1]} features, expected {net.in_features}.")
    if any(layer.bias is None for layer in net.layers):
        raise ValueError("onednn_member_rewards: every ensemble layer needs a bias.")
    params = [layer.weight for layer in net.layers] + [layer.bias for layer in net.layers]
    if member_rows is not None:
        rows = [int(n) for n in member_rows]
        if len(rows) != net.num_members or min(rows) < 0 or sum(rows) != x.shape[0] or x.dim() != 2:
            raise ValueError(
                f"onednn_member_rewards: member_rows={rows} must give {net.num_members} non-negative counts "
                f"summing to the {x.shape[0]} rows of a [T, in_features] input."
            )
        ends = list(itertools.accumulate(rows))
        bounds = list(zip([0, *ends[:-1]], ends))
        return _OneDNNEnsembleRewards.apply(x.detach().float(), net.unit_head(), _DTYPES[precision], bounds, *params)
    if x.dim() == 2:
        x = x.expand(net.num_members, *x.shape)
    num_rows = x.shape[1]
    bounds = [(k * num_rows, (k + 1) * num_rows) for k in range(net.num_members)]
    flat = x.detach().float().reshape(-1, x.shape[-1])
    rewards = _OneDNNEnsembleRewards.apply(flat, net.unit_head(), _DTYPES[precision], bounds, *params)
    return rewards.view(net.num_members, num_rows)
