"""The SAC agent of the trainer, built from TorchRL parts (sota-implementations/sac style)."""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase
from torchrl._utils import timeit
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.envs.utils import exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_sors.agents.base import Agent, Sample, check_finite
from torchrl_sors.agents.compiled_sac import METRICS, CompiledSACUpdate
from torchrl_sors.agents.sac_losses import FusedSACLoss
from torchrl_sors.config import AgentConfig, SACConfig

__all__ = ["SACAgent", "make_sac", "TanhNormalSampler"]


class TanhNormalSampler(TensorDictModuleBase):
    """Writes the action that the SAC ``ProbabilisticActor`` (TanhNormal) would, without its distribution.

    Why it exists: collection calls the actor once per env step, and building TorchRL's
    ``TanhNormal`` object (transforms, checks) costs about 0.2 ms of the ~0.25 ms of that call on
    one core here. This module runs the same ``actor_net`` and draws the same standard normal
    numbers in the same order as ``TanhNormal.rsample`` (``loc + eps * scale``, then TorchRL's safe
    tanh and the affine map to the action bounds), so with the same RNG state it writes the same
    actions (tested bit for bit). Under ``ExplorationType.DETERMINISTIC`` it writes
    ``TanhNormal.deterministic_sample`` (the tanh of ``loc``). Collection only: it returns no
    log-probability and no ``loc``/``scale``.

    Args:
        actor_net (nn.Module): ``observation -> (loc, scale)`` (MLP and NormalParamExtractor).
        low / high (torch.Tensor): the action bounds.
    """

    def __init__(self, actor_net: torch.nn.Module, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.actor_net = actor_net
        self.in_keys, self.out_keys = ["observation"], ["action"]
        self.affine = not (bool((low == -1).all()) and bool((high == 1).all()))
        self.register_buffer("centre", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)
        self._tanh_lim = 1.0 - torch.finfo(low.dtype).resolution

    @torch.no_grad()
    def act(self, observation: torch.Tensor, *, sample: bool = True) -> torch.Tensor:
        """The action for ``observation`` as a tensor: drawn (``sample=True``) or the deterministic one."""
        loc, scale = self.actor_net(observation)
        if sample:  # the same numbers as TanhNormal's torch.normal(zeros, ones)
            loc = loc + torch.randn_like(loc) * scale
        # TorchRL's safetanh_noeps without its autograd.Function wrapper (~30 us per call here)
        action = loc.tanh().clamp(-self._tanh_lim, self._tanh_lim)
        if self.affine:
            action = action * self.half_range + self.centre
        return action

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        sample = exploration_type() in (ExplorationType.RANDOM, None)  # the actor's default: sample
        tensordict.set("action", self.act(tensordict.get("observation"), sample=sample))
        return tensordict


def make_sac(
    env: EnvBase, cfg: SACConfig, schedule: AgentConfig | None = None, *, reward_key: str, device: str = "cpu"
):
    """SAC for ``env``'s specs: 2 Q-nets, auto-tuned entropy (target -|A|), Adam, Polyak targets.

    ``cfg`` holds SAC's own settings, ``schedule`` (default ``AgentConfig()``) its ``gamma`` and
    ``polyak``. Returns ``(actor, loss, update_loss, optimizer, target_updater)``. ``loss`` is TorchRL's
    ``SACLoss`` reading its reward from ``("next", reward_key)``; ``update_loss`` computes the losses
    for the updates: ``loss`` itself (``cfg.impl="torchrl"``) or, for the compiled update
    (``"compiled"``), a :class:`FusedSACLoss` on its parameters (the same losses as pure tensor
    functions). The optimiser has one parameter group per part so that the actor, the Q-functions
    and the temperature each get their own learning rate.
    """
    action_spec = env.action_spec_unbatched.to(device)
    n_act = action_spec.shape[-1]
    actor_net = torch.nn.Sequential(
        MLP(out_features=2 * n_act, num_cells=list(cfg.hidden_sizes), activation_class=torch.nn.ReLU, device=device),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high, "tanh_loc": False},
        default_interaction_type=ExplorationType.RANDOM,
    )
    qvalue = ValueOperator(
        MLP(out_features=1, num_cells=list(cfg.hidden_sizes), activation_class=torch.nn.ReLU, device=device),
        in_keys=["observation", "action"],
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        fake = env.fake_tensordict().to(device)
        qvalue(actor(fake))  # initialise the lazy layers
    loss = SACLoss(
        actor, qvalue, num_qvalue_nets=2, alpha_init=cfg.alpha_init, action_spec=action_spec, loss_function="l2"
    )
    loss.set_keys(reward=reward_key)
    schedule = schedule or AgentConfig()
    loss.make_value_estimator(gamma=schedule.gamma)
    # The updater is associated with the loss before anything reads its target parameters (as
    # FusedSACLoss does below): TorchRL warns "No target network updater" on a read before that.
    target_updater = SoftUpdate(loss, eps=schedule.polyak)
    update_loss = loss
    if cfg.impl == "compiled":  # SACAgent wraps it in a CompiledSACUpdate
        update_loss = FusedSACLoss(
            loss, actor_net, reward_key=reward_key, gamma=schedule.gamma, action_spec=action_spec
        )
    optimizer = torch.optim.Adam(
        [
            {"params": list(loss.actor_network_params.flatten_keys().values()), "lr": cfg.actor_lr},
            {"params": list(loss.qvalue_network_params.flatten_keys().values()), "lr": cfg.qvalue_lr},
            {"params": [loss.log_alpha], "lr": cfg.alpha_lr},
        ],
        fused=True,
    )
    return actor, loss, update_loss, optimizer, target_updater


class SACAgent(Agent):
    """SAC (TorchRL's ``SACLoss`` and ``SoftUpdate``, from :func:`make_sac`) as the trainer's agent.

    One :meth:`update_round` is ``agent.updates_per_round`` updates of ``agent.batch_size``
    transitions. With ``sac.impl="compiled"`` (the default) each update is one compiled program
    (:class:`~torchrl_sors.agents.compiled_sac.CompiledSACUpdate`) and the round's batches come
    from one draw of ``rounds * batch_size`` transitions (the same uniform sampling with
    replacement as ``rounds`` draws, one gather instead of ``rounds``); otherwise the eager losses
    (``sac.impl="torchrl"``: ``SACLoss`` itself). ``SACLoss`` owns every parameter either way.

    Examples:
        >>> from torchrl_sors.config import AgentConfig, EnvConfig, SACConfig
        >>> from torchrl_sors.envs import make_env
        >>> env = make_env(EnvConfig(name="hopper", id="Hopper-v5"), seed=0)
        >>> agent = SACAgent(env, SACConfig(hidden_sizes=[32, 32], qvalue_lr=1e-3, impl="torchrl"),
        ...                  AgentConfig(updates_per_round=2), reward_key="reward")
        >>> batch = env.rollout(8, agent.collect_policy).reshape(-1)
        >>> metrics = agent.update_round(lambda n: batch[torch.randint(8, (n,))])
        >>> agent.updates, sorted(metrics)[:2]
        (2, ['sac/alpha', 'sac/entropy'])
    """

    def __init__(
        self,
        env: EnvBase,
        cfg: SACConfig,
        schedule: AgentConfig | None = None,
        *,
        reward_key: str,
        device: str = "cpu",
    ):
        self.cfg, self.schedule = cfg, schedule or AgentConfig()
        self.actor, self.loss, self.update_loss, self.optim, self.target_update = make_sac(
            env, cfg, self.schedule, reward_key=reward_key, device=device
        )
        # Collection writes the actor's actions without building its TanhNormal (the same numbers).
        spec = env.action_spec_unbatched.to(device)
        self.collect_policy = TanhNormalSampler(self.actor.module[0].module, spec.space.low, spec.space.high)
        self.step = None  # sac.impl=compiled: one program per update
        if cfg.impl == "compiled":
            self.step = CompiledSACUpdate(self.update_loss, self.optim, polyak=self.schedule.polyak)
        self.updates = 0
        self._session_first = 0  # this session's first update compiles: timed apart as "compile"

    def begin_session(self) -> None:
        """Marks the next update as this session's first (it compiles: timed apart)."""
        self._session_first = self.updates

    def bind(self) -> None:
        if self.step is not None:
            self.step.bind()

    def update_round(self, sample: Sample) -> dict[str, float]:
        mean = self._compiled_round(sample) if self.step is not None else self._eager_round(sample)
        check_finite("SAC parameters", self.loss.parameters())
        return {f"sac/{k}": v for k, v in zip(METRICS, mean.tolist())}

    def _compiled_round(self, sample: Sample) -> torch.Tensor:
        rounds, size = self.schedule.updates_per_round, self.schedule.batch_size
        with timeit("agent_sample"):
            batches = self.update_loss.batch_tensors(sample(rounds * size).reshape(rounds, size))
        totals = torch.zeros(len(METRICS))
        for i in range(rounds):
            first = self.updates == self._session_first  # compiles (or loads the compiled program)
            with timeit("compile") if first else contextlib.nullcontext():
                totals += self.step(*(t[i] for t in batches))
            self.updates += 1
        mean = totals / rounds
        if not torch.isfinite(mean[:3]).all():  # a non-finite loss anywhere in the round
            raise FloatingPointError(f"non-finite SAC loss {dict(zip(METRICS[:3], mean[:3].tolist()))}")
        return mean

    def _eager_round(self, sample: Sample) -> torch.Tensor:
        totals = torch.zeros(len(METRICS))
        for _ in range(self.schedule.updates_per_round):
            with timeit("agent_sample"):
                batch = sample(self.schedule.batch_size)
            out = self.update_loss(batch)
            loss = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite SAC loss { ({k: out[k].item() for k in METRICS[:3]}) }")
            self.optim.zero_grad()
            loss.backward()
            self.optim.step()
            self.target_update.step()
            totals += torch.stack([out[k].detach().float().reshape(()) for k in METRICS])
            self.updates += 1
        return totals / self.schedule.updates_per_round

    def parameters(self):
        return self.loss.parameters()

    def checkpoint_state(self) -> dict:
        return {"sac_loss": self.loss.state_dict(), "sac_optim": self.optim.state_dict()}

    def load_checkpoint_state(self, state: dict) -> None:
        self.loss.load_state_dict(state["sac_loss"])
        self.optim.load_state_dict(state["sac_optim"])
        self.bind()  # the optimiser's state tensors were replaced
