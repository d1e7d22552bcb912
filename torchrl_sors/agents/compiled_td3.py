"""TD3's update (the Q-nets every step; the actor and the targets every ``policy_delay``-th) as two
compiled programs (``td3.impl=compiled``)."""

from __future__ import annotations

import torch
from torch.func import grad
from torchrl.objectives import TD3Loss

from torchrl_sors.agents.compiled_adam import BoundAdam
from torchrl_sors.agents.sac_losses import _q_values, _stacked_layers

__all__ = ["CompiledTD3Update"]


def _mlp_layers(params) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``[(weight, bias), ...]`` of an MLP's parameters (``{"0": {"weight", "bias"}, "2": ...}``), in layer order."""
    return [(params[key]["weight"], params[key]["bias"]) for key in sorted(params.keys(), key=int)]


def _pairs(flat: list[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return list(zip(flat[0::2], flat[1::2]))


def _bounded_actor(layers, centre, half_range, obs: torch.Tensor) -> torch.Tensor:
    """TD3's actor (``agents.td3._BoundedTanh`` over a ReLU MLP): ``tanh(mlp(obs))`` on the action bounds."""
    h = obs
    for i, (weight, bias) in enumerate(layers):
        h = torch.addmm(bias, h, weight.t())
        if i < len(layers) - 1:
            h = torch.relu(h)
    return torch.tanh(h) * half_range + centre


class CompiledTD3Update:
    """TD3's updates as pure functions of tensors, compiled once each with ``torch.compile``.

    Why it exists: TorchRL's ``TD3Loss`` runs eagerly, through TensorDict and vmap bookkeeping, at
    about 6x the time of the compiled SAC update on one core. This is the same idea as
    :class:`~torchrl_sors.agents.compiled_sac.CompiledSACUpdate`: what ``TD3Loss`` computes (Fujimoto
    et al., 2018: clipped double-Q targets with target policy smoothing, l2, TD(0)), its gradients
    by ``torch.func.grad`` and the Adam steps (:class:`~torchrl_sors.agents.compiled_adam.BoundAdam`)
    traced into one graph for the Q-update and one for the delayed actor update with the Polyak
    average of ``SoftUpdate`` over every target.

    Everything stays where TorchRL keeps it: the parameters and targets are the ``TD3Loss``'s, the
    Adam moments and step counts live in the two optimisers' ``state`` (call :meth:`bind` after
    loading a checkpoint), and the smoothing noise is drawn eagerly, as ``TD3Loss.value_loss``
    draws it, so with the same RNG state and batches the updates equal those of ``value_loss`` /
    ``actor_loss`` + ``backward()`` + ``Adam.step()`` + ``SoftUpdate.step()`` to float summation
    order (tested). Supported: the agent of :class:`~torchrl_sors.agents.td3.TD3Agent`.

    Args:
        loss (TD3Loss): the agent's loss (two ReLU-MLP Q-nets; a ``_BoundedTanh`` actor).
        actor_optim (torch.optim.Adam): over the actor's parameters.
        qvalue_optim (torch.optim.Adam): over the Q-nets' parameters.

    Keyword Args:
        polyak (float): ``target <- polyak * target + (1 - polyak) * param``.
        compile (bool): compile the two programs; ``False`` runs the same functions eagerly (tests,
            debugging). Defaults to True.

    Examples:
        >>> from torchrl_sors.config import AgentConfig, EnvConfig, TD3Config
        >>> from torchrl_sors.envs import make_env
        >>> from torchrl_sors.agents.td3 import TD3Agent
        >>> env = make_env(EnvConfig(name="hopper", id="Hopper-v5"), seed=0)
        >>> agent = TD3Agent(env, TD3Config(hidden_sizes=[32, 32], impl="torchrl"), reward_key="reward")
        >>> update = CompiledTD3Update(agent.loss, agent.actor_optim, agent.qvalue_optim, polyak=0.995, compile=False)
        >>> obs, action = torch.randn(100, 11), torch.rand(100, 3) * 2 - 1
        >>> sorted(update(obs, action, torch.randn(100, 11), torch.randn(100), torch.ones(100), update_actor=True))
        ['loss_actor', 'loss_qvalue']
    """

    def __init__(
        self,
        loss: TD3Loss,
        actor_optim: torch.optim.Optimizer,
        qvalue_optim: torch.optim.Optimizer,
        *,
        polyak: float,
        compile: bool = True,
    ):
        if not isinstance(loss, TD3Loss) or loss.loss_function != "l2":
            raise ValueError(f"CompiledTD3Update: needs a TD3Loss with loss_function='l2', got {loss!r}.")
        if not 0.0 <= polyak < 1.0:
            raise ValueError(f"CompiledTD3Update: polyak={polyak!r} must be in [0, 1).")
        self.loss, self.polyak = loss, float(polyak)
        self.gamma = float(loss.value_estimator.gamma)
        self._actor_adam = BoundAdam(actor_optim, self._actor_tensors(), owner="CompiledTD3Update (actor)")
        self._q_adam = BoundAdam(qvalue_optim, self._q_tensors(), owner="CompiledTD3Update (Q-nets)")
        self._q_step = torch.compile(self._q_update, fullgraph=True) if compile else self._q_update
        self._actor_step = torch.compile(self._actor_update, fullgraph=True) if compile else self._actor_update
        self.bind()

    def _actor_tensors(self, target: bool = False) -> list[torch.Tensor]:
        params = self.loss.target_actor_network_params if target else self.loss.actor_network_params
        return [t for layer in _mlp_layers(params["module", "net"]) for t in layer]

    def _q_tensors(self, target: bool = False) -> list[torch.Tensor]:
        params = self.loss.target_qvalue_network_params if target else self.loss.qvalue_network_params
        return [t for layer in _stacked_layers(params) for t in layer]

    def bind(self) -> None:
        """(Re)reads the parameters, targets and both optimisers' state (e.g. after a load)."""
        self._actor_adam.bind()
        self._q_adam.bind()
        # views: in-place updates reach the loss's parameters and targets
        self._actor = [p.detach() for p in self._actor_adam.params]
        self._q = [p.detach() for p in self._q_adam.params]
        self._targets = [t.detach() for t in (*self._actor_tensors(target=True), *self._q_tensors(target=True))]
        actor = self.loss.actor_network_params["module"]
        self._centre, self._half_range = actor["centre"].detach(), actor["half_range"].detach()
        loss = self.loss
        self._low, self._high = loss.min_action.detach(), loss.max_action.detach()
        self._policy_noise, self._noise_clip = torch.as_tensor(loss.policy_noise), torch.as_tensor(loss.noise_clip)

    def __call__(self, obs, action, next_obs, reward, not_terminated, *, update_actor: bool) -> dict[str, torch.Tensor]:
        """One Q-update on a batch and, with ``update_actor``, the actor's update and the targets'
        Polyak step after it; returns the losses (no device sync)."""
        # TD3Loss.value_loss's smoothing noise, in its order and units
        noise = (torch.randn_like(action) * self._policy_noise).clamp(-self._noise_clip, self._noise_clip)
        batch = (obs, action, next_obs, reward, not_terminated)
        adam = self._q_adam
        state = (adam.moments, adam.sq_moments, adam.steps)
        out = {"loss_qvalue": self._q_step(self._q, *state, self._targets, batch, noise, adam.corrections())}
        if update_actor:
            adam = self._actor_adam
            state = (adam.moments, adam.sq_moments, adam.steps)
            out["loss_actor"] = self._actor_step(self._actor, *state, self._q, self._targets, obs, adam.corrections())
        return out

    def _q_update(self, q, moments, sq_moments, steps, targets, batch, noise, corrections) -> torch.Tensor:
        obs, action, next_obs, reward, not_terminated = batch
        num_actor = len(self._actor)
        with torch.no_grad():  # r + gamma * (1 - terminated) * min_j Q'_j(s', clip(pi'(s') + noise))
            target_actor = _pairs(targets[:num_actor])
            next_action = _bounded_actor(target_actor, self._centre, self._half_range, next_obs) + noise
            next_action = next_action.clamp(self._low, self._high)
            next_q = _q_values(_pairs(targets[num_actor:]), torch.cat([next_obs, next_action], -1))
            target = reward + self.gamma * not_terminated * next_q.min(0).values
        inputs = torch.cat([obs, action], -1)

        def objective(trainable):
            loss = (_q_values(_pairs(trainable), inputs) - target).square().sum(0).mean()
            return loss, loss.detach()

        grads, loss = grad(objective, has_aux=True)(q)
        with torch.no_grad():
            self._q_adam.step(q, grads, corrections, moments, sq_moments, steps)  # joins the graph
        return loss

    def _actor_update(self, actor, moments, sq_moments, steps, q, targets, obs, corrections) -> torch.Tensor:
        first_q = [(w[:1].detach(), b[:1].detach()) for w, b in _pairs(q)]  # TD3Loss: -Q_1(s, pi(s))

        def objective(trainable):
            new_action = _bounded_actor(_pairs(trainable), self._centre, self._half_range, obs)
            loss = -_q_values(first_q, torch.cat([obs, new_action], -1))[0].mean()
            return loss, loss.detach()

        grads, loss = grad(objective, has_aux=True)(actor)
        with torch.no_grad():
            self._actor_adam.step(actor, grads, corrections, moments, sq_moments, steps)
            # SoftUpdate over every target (the actor's and the Q-nets'), after both updates
            torch._foreach_lerp_(targets, [*actor, *q], 1 - self.polyak)
        return loss
