"""One whole SAC update (losses, gradients, Adam, Polyak) as one compiled program (``sac.impl=compiled``)."""

from __future__ import annotations

import math

import torch
from torch.func import functional_call, grad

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
        if not isinstance(optimizer, torch.optim.Adam):
            raise TypeError(f"CompiledSACUpdate: needs a torch.optim.Adam, got {type(optimizer).__name__}.")
        if not 0.0 <= polyak < 1.0:
            raise ValueError(f"CompiledSACUpdate: polyak={polyak!r} must be in [0, 1).")
        self.fused, self.optimizer, self.polyak = fused, optimizer, float(polyak)
        self._actor_names = [name for name, _ in fused.actor_net.named_parameters()]
        self._step = torch.compile(self._update, fullgraph=True) if compile else self._update
        self.bind()

    def bind(self) -> None:
        """(Re)reads the parameters, targets, learning rates and Adam state (e.g. after a load)."""
        fused, optimizer = self.fused, self.optimizer
        actor = list(fused.actor_net.parameters())
        q = [t for layer in fused.q_layers for t in layer]
        params = [*actor, *q, fused.loss.log_alpha]
        # The optimiser holds SACLoss's parameter objects, matched here by storage.
        held = {}
        for group in optimizer.param_groups:
            if group.get("amsgrad") or group.get("weight_decay") or group.get("maximize"):
                raise ValueError("CompiledSACUpdate: supports plain Adam (no amsgrad, weight decay or maximize).")
            held.update((p.data_ptr(), (p, group)) for p in group["params"])
        if len(held) != len(params) or any(p.data_ptr() not in held for p in params):
            raise ValueError(
                "CompiledSACUpdate: the optimiser must hold exactly the actor, Q-net and temperature parameters."
            )
        self._lr, self._beta1, self._beta2, self._eps = [], [], [], []
        self._moments, self._sq_moments, self._steps = [], [], []
        for p in params:
            key, group = held[p.data_ptr()]
            state = optimizer.state[key]
            if not state:  # what Adam creates on its first step (its step count as a float32 tensor)
                state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            self._moments.append(state["exp_avg"])
            self._sq_moments.append(state["exp_avg_sq"])
            self._steps.append(state["step"])
            self._lr.append(float(group["lr"]))
            self._beta1.append(float(group["betas"][0]))
            self._beta2.append(float(group["betas"][1]))
            self._eps.append(float(group["eps"]))
        counts = {int(step) for step in self._steps}
        if len(counts) != 1:
            raise ValueError(f"CompiledSACUpdate: Adam's step counts differ between parameters ({sorted(counts)}).")
        self._t = counts.pop()  # the update count, mirrored in Python for the bias corrections
        self._params = [p.detach() for p in params]  # views: in-place updates reach the parameters
        self._targets = [t.detach() for layer in fused.target_layers for t in layer]
        self._num_actor, self._num_q = len(actor), len(q)
        self._target_entropy = float(fused.loss.target_entropy)  # a lazily filled buffer: read it here

    def __call__(self, obs, action, next_obs, reward, not_terminated) -> torch.Tensor:
        """One update on a batch; returns the ``[5]`` tensor of :data:`METRICS` (no device sync)."""
        noise = self.fused.noise(obs.shape[0])
        self._t += 1
        out = self._step(
            self._params,
            self._moments,
            self._sq_moments,
            self._steps,
            self._targets,
            (obs, action, next_obs, reward, not_terminated),
            noise,
            self._bias_corrections(self._t),
        )
        return out

    def _bias_corrections(self, t: int) -> torch.Tensor:
        """Adam's step sizes ``lr / (1 - beta1**t)`` and ``sqrt(1 - beta2**t)`` per parameter.

        Computed here in Python floats (float64), as ``torch.optim.Adam`` computes them, and passed
        to the program as one tensor: inside it, inductor recomputed the float64 powers for every
        element of the fused Adam loop (0.66 of ~3.7 ms per update, profiled)."""
        rows = [(lr / (1 - b1**t), math.sqrt(1 - b2**t)) for lr, b1, b2 in zip(self._lr, self._beta1, self._beta2)]
        return torch.tensor(rows, dtype=self._params[0].dtype, device=self._params[0].device)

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
            # torch.optim.Adam's (single-tensor) update, written out so that it joins the graph.
            for i, (p, g) in enumerate(zip(params, grads)):
                steps[i].add_(1)  # Adam's own step count, kept for checkpoints
                moments[i].lerp_(g, 1 - self._beta1[i])
                sq_moments[i].mul_(self._beta2[i]).addcmul_(g, g, value=1 - self._beta2[i])
                step_size, bias2_sqrt = corrections[i, 0], corrections[i, 1]
                denom = sq_moments[i].sqrt() / bias2_sqrt + self._eps[i]
                p.sub_(step_size * moments[i] / denom)
            # SoftUpdate: target <- polyak * target + (1 - polyak) * param, for the Q-nets.
            torch._foreach_lerp_(targets, params[na : na + nq], 1 - self.polyak)
        return metrics
