"""One whole SAC update (losses, gradients, Adam, Polyak) as one compiled program (``sac.impl=compiled``)."""

from __future__ import annotations

import torch
from torch.func import functional_call, grad

from torchrl_sors.agents.compiled_adam import BoundAdam
from torchrl_sors.agents.sac_losses import FusedSACLoss, sac_losses

__all__ = ["CompiledSACUpdate", "METRICS"]

#: What each update returns, in this order.
METRICS = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")


class CompiledSACUpdate:
    """A full SAC update step as a pure function of tensors, compiled once with ``torch.compile``.

    Why it exists: at batch 100 with 2x256 networks an eager update is ~300 small ops, and eager
    PyTorch pays a Python dispatch, an allocation and an autograd node for each (about 4-5 ms per
    update on one core here, against ~2.5 ms of matrix products). SBX (JAX) jits the update; this
    is the same idea in PyTorch: the losses of :func:`~torchrl_sors.agents.sac_losses.sac_losses` (what
    TorchRL's ``SACLoss`` computes), their gradients by ``torch.func.grad``, the Adam step and the
    Polyak average of ``SoftUpdate`` are traced into one inductor graph that updates the
    parameters, the target parameters and the optimiser's state in place.

    Everything stays where TorchRL keeps it: the parameters and targets are ``SACLoss``'s, the Adam
    moments and step counts live in the given ``torch.optim.Adam``'s ``state`` (so its
    ``state_dict`` and checkpoints are unchanged; call :meth:`bind` after loading one), and the
    noise is drawn eagerly in ``SACLoss``'s order, so with the same RNG state the update computes
    what ``FusedSACLoss`` + ``backward()`` + ``Adam.step()`` + ``SoftUpdate.step()`` compute (to float
    summation order; tested). Supported: the agent of :func:`torchrl_sors.agents.sac.make_sac` (any
    ``actor_net``, run with ``torch.func.functional_call``), an Adam
    without weight decay, amsgrad or lr schedules (the learning rates are read once, at
    :meth:`bind`).

    Args:
        fused (FusedSACLoss): the losses, on the ``SACLoss``'s parameters.
        optimizer (torch.optim.Adam): over those parameters.

    Keyword Args:
        polyak (float): the targets' ``SoftUpdate`` ``eps``: ``target <- polyak * target + (1 -
            polyak) * param``.
        compile (bool): compile the step (the first call takes ~20 s on one core here). ``False``
            runs the same function eagerly (for tests and debugging). Defaults to True.

    Examples:
        >>> import torch
        >>> from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
        >>> from torchrl_sors.agents.sac import make_sac
        >>> from torchrl_sors.config import SACConfig
        >>> env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
        >>> cfg = SACConfig(hidden_sizes=[32, 32], qvalue_lr=1e-3)
        >>> actor, loss, fused, optim, soft_update = make_sac(env, cfg, reward_key="reward")
        >>> update = CompiledSACUpdate(fused, optim, polyak=0.995, compile=False)
        >>> obs, action = torch.randn(100, 11), torch.rand(100, 3) * 2 - 1
        >>> metrics = update(obs, action, torch.randn(100, 11), torch.randn(100), torch.ones(100))
        >>> metrics.shape, len(METRICS)   # loss_actor, loss_qvalue, loss_alpha, alpha, entropy
        (torch.Size([5]), 5)
    """

    def __init__(self, fused: FusedSACLoss, optimizer: torch.optim.Optimizer, *, polyak: float, compile: bool = True):
        if not 0.0 <= polyak < 1.0:
            raise ValueError(f"CompiledSACUpdate: polyak={polyak!r} must be in [0, 1).")
        self.fused, self.optimizer, self.polyak = fused, optimizer, float(polyak)
        self._actor_names = [name for name, _ in fused.actor_net.named_parameters()]
        self._step = torch.compile(self._update, fullgraph=True) if compile else self._update
        actor = list(fused.actor_net.parameters())
        q = [t for layer in fused.q_layers for t in layer]
        self._adam = BoundAdam(optimizer, [*actor, *q, fused.loss.log_alpha], owner="CompiledSACUpdate")
        self._num_actor, self._num_q = len(actor), len(q)
        self.bind()

    def bind(self) -> None:
        """(Re)reads the parameters, targets, learning rates and Adam state (e.g. after a load)."""
        self._adam.bind()
        self._params = [p.detach() for p in self._adam.params]  # views: in-place updates reach the parameters
        self._targets = [t.detach() for layer in self.fused.target_layers for t in layer]
        self._target_entropy = float(self.fused.loss.target_entropy)  # a lazily filled buffer: read it here

    def __call__(self, obs, action, next_obs, reward, not_terminated) -> torch.Tensor:
        """One update on a batch; returns the ``[5]`` tensor of :data:`METRICS` (no device sync)."""
        noise = self.fused.noise(obs.shape[0])
        adam = self._adam
        corrections = adam.corrections()
        batch = (obs, action, next_obs, reward, not_terminated)
        return self._step(
            self._params, adam.moments, adam.sq_moments, adam.steps, self._targets, batch, noise, corrections
        )

    def _update(self, params, moments, sq_moments, steps, targets, batch, noise, corrections) -> torch.Tensor:
        fused, na, nq = self.fused, self._num_actor, self._num_q
        affine = (fused.centre, fused.half_range, fused.log_half_range) if fused.affine else None
        targets_layers = list(zip(targets[0::2], targets[1::2]))

        def objective(trainable):
            actor_params = dict(zip(self._actor_names, trainable[:na]))
            q = trainable[na : na + nq]
            out = sac_losses(
                lambda obs: functional_call(fused.actor_net, actor_params, (obs,)),
                list(zip(q[0::2], q[1::2])),
                targets_layers,
                trainable[-1],
                batch,
                noise,
                gamma=fused.gamma,
                target_entropy=self._target_entropy,
                affine=affine,
            )
            total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            return total, torch.stack([out[k].detach().reshape(()) for k in METRICS])

        grads, metrics = grad(objective, has_aux=True)(params)
        with torch.no_grad():
            self._adam.step(params, grads, corrections, moments, sq_moments, steps)  # joins the graph
            # SoftUpdate: target <- polyak * target + (1 - polyak) * param, for the Q-nets.
            torch._foreach_lerp_(targets, params[na : na + nq], 1 - self.polyak)
        return metrics
