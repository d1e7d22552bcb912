"""``torch.optim.Adam``'s update written out for an update compiled as one program, on the optimiser's own state."""

from __future__ import annotations

import math

import torch

__all__ = ["BoundAdam"]


class BoundAdam:
    """The state of a ``torch.optim.Adam`` over ``params``, for a compiled update to step in its graph.

    Why it exists: ``Adam.step()`` runs eagerly outside any compiled program. Written out
    (:meth:`step`: Adam's single-tensor update), it joins the update's graph, on the optimiser's
    own moment and step-count tensors, so its ``state_dict`` and checkpoints are unchanged. Call
    :meth:`bind` again after loading a state dict into the optimiser (its tensors are replaced).
    Supported: plain Adam (no amsgrad, weight decay, maximize or lr schedules: the learning rates
    are read at :meth:`bind`).

    Args:
        optimizer (torch.optim.Adam): holds exactly ``params`` (matched by storage), and perhaps
            tensors that do not require grad (which Adam never steps).
        params (list of torch.Tensor): the parameters, in the order the update passes them.

    Keyword Args:
        owner (str): named in errors.

    Examples:
        >>> w = torch.nn.Parameter(torch.ones(3))
        >>> optim = torch.optim.Adam([w], lr=0.1)
        >>> adam = BoundAdam(optim, [w], owner="example")
        >>> with torch.no_grad():
        ...     adam.step([w.detach()], [torch.ones(3)], adam.corrections())
        >>> w.detach(), optim.state[w]["step"]
        (tensor([0.9000, 0.9000, 0.9000]), tensor(1.))
    """

    def __init__(self, optimizer: torch.optim.Optimizer, params: list[torch.Tensor], *, owner: str):
        if not isinstance(optimizer, torch.optim.Adam):
            raise TypeError(f"{owner}: needs a torch.optim.Adam, got {type(optimizer).__name__}.")
        self.optimizer, self.owner = optimizer, owner
        self.params = list(params)
        self.bind()

    def bind(self) -> None:
        """(Re)reads the learning rates and the moment and step tensors (e.g. after a load)."""
        held = {}
        for group in self.optimizer.param_groups:
            if group.get("amsgrad") or group.get("weight_decay") or group.get("maximize"):
                raise ValueError(f"{self.owner}: supports plain Adam (no amsgrad, weight decay or maximize).")
            # what Adam steps: a tensor that never has a gradient (a module's buffer) it skips
            held.update((p.data_ptr(), (p, group)) for p in group["params"] if p.requires_grad)
        if len(held) != len(self.params) or any(p.data_ptr() not in held for p in self.params):
            raise ValueError(f"{self.owner}: the optimiser must hold exactly the parameters the update trains.")
        self.lr, self.beta1, self.beta2, self.eps = [], [], [], []
        self.moments, self.sq_moments, self.steps = [], [], []
        for p in self.params:
            key, group = held[p.data_ptr()]
            state = self.optimizer.state[key]
            if not state:  # what Adam creates on its first step (its step count as a float32 tensor)
                state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            self.moments.append(state["exp_avg"])
            self.sq_moments.append(state["exp_avg_sq"])
            self.steps.append(state["step"])
            self.lr.append(float(group["lr"]))
            self.beta1.append(float(group["betas"][0]))
            self.beta2.append(float(group["betas"][1]))
            self.eps.append(float(group["eps"]))
        counts = {int(step) for step in self.steps}
        if len(counts) != 1:
            raise ValueError(f"{self.owner}: Adam's step counts differ between parameters ({sorted(counts)}).")
        self.t = counts.pop()  # the step count, mirrored in Python for the bias corrections

    def corrections(self) -> torch.Tensor:
        """Counts one more step and returns its ``[P, 2]`` step sizes ``lr / (1 - beta1**t)`` and
        ``sqrt(1 - beta2**t)`` per parameter.

        Computed here in Python floats (float64), as ``torch.optim.Adam`` computes them, and passed
        to the program as one tensor: inside it, inductor recomputed the float64 powers for every
        element of the fused Adam loop (0.66 of ~3.7 ms per SAC update, profiled)."""
        self.t += 1
        t = self.t
        rows = [(lr / (1 - b1**t), math.sqrt(1 - b2**t)) for lr, b1, b2 in zip(self.lr, self.beta1, self.beta2)]
        return torch.tensor(rows, dtype=self.params[0].dtype, device=self.params[0].device)

    def step(self, params, grads, corrections, moments=None, sq_moments=None, steps=None) -> None:
        """Adam's (single-tensor) update of ``params`` in place, under ``torch.no_grad()``; inside a
        compiled program pass its own views of the state tensors (the defaults: this optimiser's)."""
        moments = self.moments if moments is None else moments
        sq_moments = self.sq_moments if sq_moments is None else sq_moments
        steps = self.steps if steps is None else steps
        for i, (p, g) in enumerate(zip(params, grads)):
            steps[i].add_(1)  # Adam's own step count, kept for checkpoints
            moments[i].lerp_(g, 1 - self.beta1[i])
            sq_moments[i].mul_(self.beta2[i]).addcmul_(g, g, value=1 - self.beta2[i])
            step_size, bias2_sqrt = corrections[i, 0], corrections[i, 1]
            denom = sq_moments[i].sqrt() / bias2_sqrt + self.eps[i]
            p.sub_(step_size * moments[i] / denom)
