"""A lean re-computation of TorchRL's ``SACLoss`` on plain tensors (``sac.impl=fused``)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import SACLoss

__all__ = ["FusedSACLoss", "sac_losses", "transition_tensors"]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _stacked_layers(params) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``[(weight [N, out, in], bias [N, out]), ...]`` of a stacked MLP's parameters, in layer order."""
    flat = params.flatten_keys()
    names = sorted({k.rsplit(".", 1)[0] for k in flat.keys()}, key=lambda k: int(k.rsplit(".", 1)[1]))  # noqa: SIM118
    return [(flat[f"{name}.weight"], flat[f"{name}.bias"]) for name in names]


def _q_values(layers, x: torch.Tensor) -> torch.Tensor:
    """All Q-nets at once: ``x`` ``[B, in]`` -> ``[N, B]``; ReLU between layers (the agent's MLP).

    Runs in the transposed layout ``h^T = W h^T + b`` ([N, features, B]): the weights' gradient
    then comes out in their own [N, out, in] layout, which saves a transposing copy per update.
    """
    h = x.t().expand(layers[0][0].shape[0], x.shape[1], x.shape[0])
    for i, (weight, bias) in enumerate(layers):
        h = torch.baddbmm(bias.unsqueeze(-1), weight, h)
        if i < len(layers) - 1:
            h = torch.relu(h)
    return h.squeeze(1)


class FusedSACLoss:
    """The same three SAC losses as a TorchRL ``SACLoss`` (v2, TD(0), l2), on its own parameters.

    Why it exists: at batch 100 with 2x256 networks, ``SACLoss`` spends most of an update in
    TensorDict and vmap bookkeeping rather than in the matrix products (about 9 ms against a
    compute floor near 2 ms on one core here; ``torch.compile`` gained little). This class reads
    the stored tensors once and runs the actor, both Q-nets (one batched matmul chain) and the
    target Q-nets directly. It uses the ``SACLoss``'s own parameters, target parameters and
    temperature, so optimisers, ``SoftUpdate`` and checkpoints are unchanged, and it draws its
    noise in the same order as ``SACLoss`` (next-state actions, then current actions), so with the
    same RNG state both compute the same losses (tested to float tolerance).

    Supported: the agent of :func:`torchrl_sors.agents.sac.make_sac` (MLP -> NormalParamExtractor ->
    TanhNormal, MLP Q-nets with ReLU on ``[observation, action]``).
    """

    def __init__(self, loss: SACLoss, actor_net: nn.Module, *, reward_key: str, gamma: float, action_spec):
        if loss.loss_function != "l2":
            raise ValueError(f"FusedSACLoss supports loss_function='l2', got {loss.loss_function!r}.")
        self.loss, self.actor_net = loss, actor_net
        self.reward_key, self.gamma = reward_key, gamma
        self.q_layers = _stacked_layers(loss.qvalue_network_params)
        self.target_layers = _stacked_layers(loss.target_qvalue_network_params)
        low, high = action_spec.space.low, action_spec.space.high
        self.affine = not (bool((low == -1).all()) and bool((high == 1).all()))
        self.centre, self.half_range = (high + low) / 2, (high - low) / 2
        self.log_half_range = torch.log(self.half_range).sum()

    def __call__(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        return self.losses(*self.batch_tensors(batch))

    def batch_tensors(self, batch: TensorDictBase) -> tuple[torch.Tensor, ...]:
        """``(obs, action, next_obs, reward, not_terminated)`` of a batch of any batch shape."""
        return transition_tensors(batch, self.reward_key)

    def noise(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The standard normal draws of one update, in ``SACLoss``'s order (next actions, then current)."""
        shape = (batch_size, self.centre.numel())
        return torch.randn(shape, device=self.centre.device), torch.randn(shape, device=self.centre.device)

    def losses(self, obs, action, next_obs, reward, not_terminated, noise=None) -> dict[str, torch.Tensor]:
        """The losses from plain tensors (a pure function of them and the parameters: compilable)."""
        eps_next, eps_cur = self.noise(obs.shape[0]) if noise is None else noise
        return sac_losses(
            self.actor_net,
            self.q_layers,
            self.target_layers,
            self.loss.log_alpha,
            (obs, action, next_obs, reward, not_terminated),
            (eps_next, eps_cur),
            gamma=self.gamma,
            target_entropy=self.loss.target_entropy,
            affine=(self.centre, self.half_range, self.log_half_range) if self.affine else None,
        )


def transition_tensors(batch: TensorDictBase, reward_key: str) -> tuple[torch.Tensor, ...]:
    """``(obs, action, next_obs, reward, not_terminated)`` of a batch of transitions of any batch
    shape: what a TD(0) target reads (``("next", reward_key)``, bootstrapping unless ``terminated``)."""
    nxt = batch.get("next")
    reward = nxt.get(reward_key).reshape(batch.shape)
    not_terminated = (~nxt.get("terminated")).reshape(batch.shape).to(reward.dtype)
    return batch.get("observation"), batch.get("action"), nxt.get("observation"), reward, not_terminated


def _tanh_normal_sample(loc, scale, eps, affine):
    """Reparameterised TanhNormal sample and its log-probability (TorchRL's formulas)."""
    u = loc + eps * scale
    log_prob = (-0.5 * eps.square() - scale.log() - _HALF_LOG_2PI).sum(-1)
    log_prob = log_prob - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
    action = torch.tanh(u)
    if affine is not None:
        centre, half_range, log_half_range = affine
        action = centre + half_range * action
        log_prob = log_prob - log_half_range
    return action, log_prob


def sac_losses(actor, q_layers, target_layers, log_alpha, batch, noise, *, gamma, target_entropy, affine):
    """SAC's three losses (v2, TD(0), l2) as a pure function of the parameters, batch and noise.

    ``actor(obs) -> (loc, scale)``; ``q_layers`` / ``target_layers``: ``[(weight [N, out, in],
    bias [N, out])]`` of the stacked Q-nets; ``batch``: ``(obs, action, next_obs, reward,
    not_terminated)``; ``noise``: the standard normal draws ``(eps_next, eps_cur)``, ``[B, A]``
    each. Shared by :class:`FusedSACLoss` and :mod:`torchrl_sors.agents.compiled_sac`.
    """
    obs, action, next_obs, reward, not_terminated = batch
    eps_next, eps_cur = noise
    alpha = log_alpha.detach().exp()
    with torch.no_grad():  # target: r + gamma * (1 - terminated) * min_j (Q'_j(s', a') - alpha log pi)
        next_action, next_log_prob = _tanh_normal_sample(*actor(next_obs), eps_next, affine)
        next_q = _q_values(target_layers, torch.cat([next_obs, next_action], -1))
        next_value = (next_q - alpha * next_log_prob).min(0).values
        target = reward + gamma * not_terminated * next_value
    q = _q_values(q_layers, torch.cat([obs, action], -1))
    loss_qvalue = (q - target).square().sum(0).mean()

    new_action, log_prob = _tanh_normal_sample(*actor(obs), eps_cur, affine)
    detached = [(w.detach(), b.detach()) for w, b in q_layers]
    min_q = _q_values(detached, torch.cat([obs, new_action], -1)).min(0).values
    loss_actor = (alpha * log_prob - min_q).mean()
    log_prob = log_prob.detach()
    loss_alpha = (-log_alpha * (log_prob + target_entropy)).mean()
    return {
        "loss_actor": loss_actor,
        "loss_qvalue": loss_qvalue,
        "loss_alpha": loss_alpha,
        "alpha": alpha,
        "entropy": -log_prob.mean(),
    }
