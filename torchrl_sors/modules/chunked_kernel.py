"""A cache-sized, hand-differentiated forward/backward of the reward ensemble, for the preference loss.

One preference SGD step runs every ensemble member over every step of 20 whole episodes: with
1000-step episodes that is 80,000 (s, a) rows, 20.8M tanh activations forward and backward. Under
autograd each activation tensor is a fresh 40-80 MB array, so the step is bound by memory traffic,
page faults and the tanh kernels running out of cache (about 3x slower per element than in cache).

:func:`chunked_member_rewards` computes exactly what :meth:`RewardEnsemble.member_rewards` computes,
but walks the rows in chunks of ``chunk_size`` so that each chunk's activations stay in the CPU
cache, and differentiates the tanh MLP by hand (dz = dh * (1 - h**2), dW = h_prev^T dz). Written by
hand because neither TorchRL nor PyTorch fuses an MLP's elementwise work into its matmuls on CPU
(``torch.compile`` gave no gain here; see benchmarks/README.md).

With ``precision="bf16"`` the matrix products take bf16 inputs (the CPU's bf16 matrix units) and
the stored activations and per-chunk backward products are bf16, while tanh itself, the features
meeting the head and the gradients' accumulation over chunks stay in fp32.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch.autograd.function import once_differentiable

__all__ = ["chunked_member_rewards"]

Precision = Literal["fp32", "bf16"]
_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


class _ChunkedEnsembleRewards(torch.autograd.Function):
    """Rewards ``[K, T]`` of a tanh ensemble MLP with a linear head; gradients only for parameters."""

    @staticmethod
    def forward(ctx, x, head, chunk_size, dtype, *params):
        weights, biases = params[: len(params) // 2], params[len(params) // 2 :]
        num_features = weights[-1].shape[-1]
        low = [w.to(dtype) for w in weights], [b.to(dtype) for b in biases]
        rewards = x.new_empty(x.shape[:2])
        inputs, activations = [], []  # per chunk: the input, then every layer's tanh output
        for start in range(0, x.shape[1], chunk_size):
            h = x[:, start : start + chunk_size].to(dtype).contiguous()
            inputs.append(h)
            layers = []
            for i, (w, b) in enumerate(zip(*low)):
                z = torch.baddbmm(b, h, w).float().tanh_()
                last = i == len(weights) - 1  # the features phi stay fp32: they meet the head in fp32
                h = z if last or dtype == torch.float32 else z.to(dtype)
                layers.append(h)
            activations.append(layers)
            rewards[:, start : start + chunk_size] = torch.bmm(z, head[:, :num_features, None]).squeeze(-1)
        if head.shape[-1] > num_features:  # the constant bias feature
            rewards += head[:, num_features:]
        ctx.chunk_size, ctx.dtype, ctx.inputs, ctx.activations = chunk_size, dtype, inputs, activations
        ctx.low_weights = low[0]
        ctx.save_for_backward(head)
        return rewards

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_rewards):
        (head,) = ctx.saved_tensors
        weights, dtype, chunk_size = ctx.low_weights, ctx.dtype, ctx.chunk_size
        num_features = weights[-1].shape[-1]
        grad_w = [torch.zeros(w.shape, dtype=torch.float32, device=w.device) for w in weights]
        grad_b = [torch.zeros(w.shape[0], 1, w.shape[-1], device=w.device) for w in weights]
        grad_head = torch.zeros_like(head)
        transposed = [w.mT.contiguous() for w in weights]
        head_w = head[:, None, :num_features]
        ones = torch.ones(head.shape[0], 1, chunk_size, dtype=dtype, device=head.device)
        for i, (x, layers) in enumerate(zip(ctx.inputs, ctx.activations)):
            g = grad_rewards[:, i * chunk_size : (i + 1) * chunk_size, None]
            phi = layers[-1]
            grad_head[:, :num_features] += (phi * g).sum(1)
            dz = torch.ops.aten.tanh_backward(g * head_w, phi)  # through the last tanh, fp32
            for layer in range(len(weights) - 1, -1, -1):
                below = layers[layer - 1] if layer > 0 else x
                dz = dz.to(dtype)
                if dtype == torch.float32:
                    grad_w[layer].baddbmm_(below.mT, dz)
                else:  # a bf16 product, accumulated over chunks in fp32
                    grad_w[layer] += torch.bmm(below.mT, dz)
                # the bias gradient as a product with ones: a bf16 tensor's sum(dtype=fp32) is ~10x slower
                grad_b[layer] += torch.bmm(ones[:, :, : dz.shape[1]], dz)
                if layer > 0:
                    dz = torch.ops.aten.tanh_backward(torch.bmm(dz, transposed[layer]), below)
        if head.shape[-1] > num_features:
            grad_head[:, num_features:] = grad_rewards.sum(1, keepdim=True)
        ctx.inputs = ctx.activations = ctx.low_weights = None  # free the chunks now
        return (None, grad_head, None, None, *grad_w, *grad_b)


def chunked_member_rewards(net, x: torch.Tensor, *, chunk_size: int = 1024, precision: Precision = "fp32"):
    """Every member's rewards, as :meth:`RewardEnsemble.member_rewards`, computed chunk by chunk.

    Differentiable with respect to ``net``'s parameters (not ``x``). In fp32 the result and the
    gradients equal the autograd path's up to float summation order; in bf16 the matrix products
    round their inputs to bf16 (about 3 significant digits).

    Args:
        net (RewardEnsemble): the ensemble (tanh layers with biases, unit-norm head).
        x: ``[T, in_features]`` (every member sees every step) or ``[K, T, in_features]``.

    Keyword Args:
        chunk_size (int): rows per member per chunk. Defaults to 1024 (4 members x 1024 rows x
            128 hidden units in fp32 is 2 MB, about one core's L2 cache).
        precision ("fp32" | "bf16"): input precision of the matrix products. Defaults to "fp32".

    Returns:
        ``[K, T]``.

    Examples:
        >>> import torch
        >>> from torchrl_sors import RewardEnsemble
        >>> net = RewardEnsemble(6)
        >>> x = torch.randn(4, 300, 6)
        >>> r = chunked_member_rewards(net, x, chunk_size=128)
        >>> torch.allclose(r, net.member_rewards(x), atol=1e-6)
        True
        >>> r.sum().backward()
        >>> net.layers[0].weight.grad.shape
        torch.Size([4, 6, 128])
    """
    if precision not in _DTYPES:
        raise ValueError(f"chunked_member_rewards: precision={precision!r}; expected one of {sorted(_DTYPES)}.")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunked_member_rewards: chunk_size={chunk_size!r} must be a positive integer.")
    if x.shape[-1] != net.in_features:
        raise ValueError(f"chunked_member_rewards: input has {x.shape[-1]} features, expected {net.in_features}.")
    if any(layer.bias is None for layer in net.layers):
        raise ValueError("chunked_member_rewards: every ensemble layer needs a bias.")
    if x.dim() == 2:
        x = x.expand(net.num_members, *x.shape)
    params = [layer.weight for layer in net.layers] + [layer.bias for layer in net.layers]
    return _ChunkedEnsembleRewards.apply(x.detach(), net.unit_head(), chunk_size, _DTYPES[precision], *params)
