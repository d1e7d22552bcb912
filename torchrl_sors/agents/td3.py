"""TD3 (Fujimoto, van Hoof, Meger, ICML 2018) as the trainer's second agent (``agent=td3``), from TorchRL parts."""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl._utils import timeit
from torchrl.envs import EnvBase, ExplorationType
from torchrl.envs.utils import exploration_type
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss

from torchrl_sors.agents.base import Agent, Sample, check_finite
from torchrl_sors.agents.compiled_td3 import CompiledTD3Update
from torchrl_sors.agents.sac_losses import transition_tensors
from torchrl_sors.config import AgentConfig, TD3Config

__all__ = ["TD3Agent", "GaussianExploration"]


class _BoundedTanh(torch.nn.Module):
    """``observation -> tanh(net(observation))`` mapped onto the action bounds."""

    def __init__(self, net: torch.nn.Module, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.net = net
        self.register_buffer("centre", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(observation)) * self.half_range + self.centre


class GaussianExploration(TensorDictModuleBase):
    """TD3's collection policy: the deterministic action plus ``N(0, sigma * half_range)``, clipped.

    Under ``ExplorationType.DETERMINISTIC`` it writes the actor's action unchanged. ``act`` is the
    tensor form that :class:`~torchrl_sors.envs.lean_collector.LeanCollector` calls.
    (TorchRL's ``AdditiveGaussianModule`` anneals its sigma and keeps a step count; TD3 keeps it fixed.)

    Examples:
        >>> net = _BoundedTanh(torch.nn.Linear(3, 2), -torch.ones(2), torch.ones(2))
        >>> policy = GaussianExploration(net, sigma=0.1)
        >>> a = policy.act(torch.zeros(3))
        >>> a.shape, bool((a.abs() <= 1).all())
        (torch.Size([2]), True)
    """

    def __init__(self, actor_net: _BoundedTanh, *, sigma: float = 0.1):
        super().__init__()
        if sigma < 0:
            raise ValueError(f"GaussianExploration: sigma={sigma!r} must be >= 0.")
        self.actor_net, self.sigma = actor_net, float(sigma)
        self.in_keys, self.out_keys = ["observation"], ["action"]

    @torch.no_grad()
    def act(self, observation: torch.Tensor, *, sample: bool = True) -> torch.Tensor:
        action = self.actor_net(observation)
        if sample and self.sigma > 0:
            net = self.actor_net
            action = action + torch.randn_like(action) * (self.sigma * net.half_range)
            action = torch.maximum(torch.minimum(action, net.centre + net.half_range), net.centre - net.half_range)
        return action

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        sample = exploration_type() in (ExplorationType.RANDOM, None)
        tensordict.set("action", self.act(tensordict.get("observation"), sample=sample))
        return tensordict


class TD3Agent(Agent):
    """TorchRL's ``TD3Loss`` with two Q-nets, delayed actor and target updates, Adam and Polyak targets.

    TD3 (Fujimoto et al., 2018): clipped double-Q targets with target policy smoothing
    (``policy_noise``, ``noise_clip``, like the exploration noise in half-ranges of each action
    dimension), the actor and the target nets updated every
    ``policy_delay`` Q-updates, Gaussian exploration noise. The schedule, batch size, ``gamma`` and
    ``polyak`` are the run's ``agent.*`` (one schedule for both agents); ``td3.*`` holds the rest.

    ``update(batch)`` runs one update on a sampled batch (reward under ``("next", reward_key)``)
    and returns its metrics; ``actor`` is the deterministic policy (evaluation), ``collect_policy``
    adds the exploration noise. With ``td3.impl="compiled"`` (the default) an update is one or two
    compiled programs (:class:`~torchrl_sors.agents.compiled_td3.CompiledTD3Update`) and a round's
    batches come from one draw of ``rounds * batch_size`` transitions, as SAC's; otherwise
    ``TD3Loss`` itself, eager (``td3.impl="torchrl"``). ``TD3Loss`` owns every parameter either way.

    Examples:
        >>> from torchrl_sors.config import AgentConfig, EnvConfig, TD3Config
        >>> from torchrl_sors.envs import make_env
        >>> env = make_env(EnvConfig(name="hopper", id="Hopper-v5"), seed=0)
        >>> agent = TD3Agent(env, TD3Config(hidden_sizes=[32, 32], impl="torchrl"), AgentConfig(), reward_key="reward")
        >>> batch = env.rollout(8, agent.collect_policy)
        >>> sorted(agent.update(batch)), sorted(agent.update(batch))  # policy_delay=2
        (['loss_qvalue'], ['loss_actor', 'loss_qvalue'])
    """

    def __init__(
        self,
        env: EnvBase,
        cfg: TD3Config,
        schedule: AgentConfig | None = None,
        *,
        reward_key: str,
        device: str = "cpu",
    ):
        schedule = schedule or AgentConfig()
        spec = env.action_spec_unbatched.to(device)
        n_act = spec.shape[-1]
        cells = list(cfg.hidden_sizes)
        net = _BoundedTanh(
            MLP(out_features=n_act, num_cells=cells, activation_class=torch.nn.ReLU, device=device),
            spec.space.low,
            spec.space.high,
        )
        self.actor = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
        qvalue = ValueOperator(
            MLP(out_features=1, num_cells=cells, activation_class=torch.nn.ReLU, device=device),
            in_keys=["observation", "action"],
        )
        with torch.no_grad():
            qvalue(self.actor(env.fake_tensordict().to(device)))  # initialise the lazy layers
        # Target policy smoothing in half-ranges, as the exploration noise: the TD3 paper's 0.2 / 0.5
        # are for actions in [-1, 1], and its code scales them by max_action. TorchRL's TD3Loss
        # applies policy_noise and noise_clip in action units
        # (``(randn_like(action) * policy_noise).clamp(-noise_clip, noise_clip)``); given as tensors
        # with one entry per action dimension they broadcast over the action, so no subclass is
        # needed. (On a [-1, 1] action space, Hopper's, these are the floats 0.2 and 0.5 unchanged.)
        # tests/test_td3.py measures the noise from the loss's target actions.
        self.loss = TD3Loss(
            self.actor,
            qvalue,
            action_spec=spec,
            num_qvalue_nets=2,
            policy_noise=cfg.policy_noise * net.half_range,
            noise_clip=cfg.noise_clip * net.half_range,
            loss_function="l2",
        )
        self.loss.set_keys(reward=reward_key)
        self.loss.make_value_estimator(gamma=schedule.gamma)
        self.actor_optim = torch.optim.Adam(self.loss.actor_network_params.flatten_keys().values(), lr=cfg.actor_lr)
        self.qvalue_optim = torch.optim.Adam(self.loss.qvalue_network_params.flatten_keys().values(), lr=cfg.qvalue_lr)
        self.target_update = SoftUpdate(self.loss, eps=schedule.polyak)
        self.collect_policy = GaussianExploration(net, sigma=cfg.exploration_noise)
        self.policy_delay = cfg.policy_delay
        self.rounds, self.batch_size = schedule.updates_per_round, schedule.batch_size
        self.reward_key = reward_key
        self.step = None  # td3.impl=compiled: the Q-update and the actor update, a program each
        if cfg.impl == "compiled":
            self.step = CompiledTD3Update(self.loss, self.actor_optim, self.qvalue_optim, polyak=schedule.polyak)
        self.updates = 0
        self._session_first = 0

    def begin_session(self) -> None:
        """The session's first ``policy_delay`` updates compile both programs: timed apart as "compile"."""
        self._session_first = self.updates

    def update(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """One Q-update; every ``policy_delay``-th also updates the actor and the targets (and
        returns ``loss_actor`` beside ``loss_qvalue``)."""
        if self.step is not None:
            return self._compiled_update(transition_tensors(batch, self.reward_key))
        q_loss, _ = self.loss.value_loss(batch)
        self._check("loss_qvalue", q_loss)
        self.qvalue_optim.zero_grad()
        q_loss.backward()
        self.qvalue_optim.step()
        self.updates += 1
        metrics = {"loss_qvalue": q_loss.detach()}
        if self.updates % self.policy_delay == 0:
            actor_loss, _ = self.loss.actor_loss(batch)
            self._check("loss_actor", actor_loss)
            self.actor_optim.zero_grad()
            actor_loss.backward()
            self.actor_optim.step()
            self.target_update.step()
            metrics["loss_actor"] = actor_loss.detach()
        return metrics

    def _compiled_update(self, tensors: tuple[torch.Tensor, ...]) -> dict[str, torch.Tensor]:
        self.updates += 1
        first = self.updates - self._session_first <= self.policy_delay  # compiles (or loads) a program
        with timeit("compile") if first else contextlib.nullcontext():
            return self.step(*tensors, update_actor=self.updates % self.policy_delay == 0)

    def update_round(self, sample: Sample) -> dict[str, float]:
        """A round of ``agent.updates_per_round`` updates on freshly sampled (and relabelled) batches."""
        values: dict[str, list] = {}
        if self.step is not None:
            with timeit("agent_sample"):
                batches = transition_tensors(
                    sample(self.rounds * self.batch_size).reshape(self.rounds, -1), self.reward_key
                )
            for i in range(self.rounds):
                for key, value in self._compiled_update(tuple(t[i] for t in batches)).items():
                    values.setdefault(key, []).append(value)
        else:
            for _ in range(self.rounds):
                with timeit("agent_sample"):
                    batch = sample(self.batch_size)
                for key, value in self.update(batch).items():
                    values.setdefault(key, []).append(value)
        means = {key: torch.stack(v).mean() for key, v in values.items()}
        if not all(torch.isfinite(m) for m in means.values()):  # a non-finite loss anywhere in the round
            raise FloatingPointError(f"non-finite TD3 loss { ({k: m.item() for k, m in means.items()}) }")
        check_finite("TD3 parameters", self.parameters())
        return {f"td3/{k}": m.item() for k, m in means.items()}

    def checkpoint_state(self) -> dict:
        return {"td3": self.state_dict()}

    def load_checkpoint_state(self, state: dict) -> None:
        self.load_state_dict(state["td3"])

    @staticmethod
    def _check(name: str, value: torch.Tensor) -> None:
        if not torch.isfinite(value):
            raise FloatingPointError(f"non-finite TD3 {name} {value.item()}")

    def parameters(self):
        return self.loss.parameters()

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "qvalue_optim": self.qvalue_optim.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.qvalue_optim.load_state_dict(state["qvalue_optim"])
        self.updates = state["updates"]
        if self.step is not None:
            self.step.bind()  # the optimisers' state tensors were replaced
