"""The SAC agent of the trainer, built from TorchRL parts (sota-implementations/sac style)."""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from torchrl_sors.config import SACConfig
from torchrl_sors.fused_sac import FusedSACLoss

__all__ = ["make_sac"]


def make_sac(env: EnvBase, cfg: SACConfig, *, reward_key: str, device: str = "cpu", compile: bool = False):
    """SAC for ``env``'s specs: 2 Q-nets, auto-tuned entropy (target -|A|), Adam, Polyak targets.

    Returns ``(actor, loss, update_loss, optimizer, target_updater)``. ``loss`` is TorchRL's
    ``SACLoss`` reading its reward from ``("next", reward_key)``; ``update_loss`` computes the losses
    for the updates: ``loss`` itself (``cfg.impl="torchrl"``) or a :class:`FusedSACLoss` on its
    parameters (``"fused"``). The optimiser has one parameter group per part so that the actor, the
    Q-functions and the temperature each get their own learning rate. ``compile=True`` wraps the
    loss computation in ``torch.compile`` (``mode="reduce-overhead"``, i.e. CUDA graphs, on CUDA);
    the parameters stay those of ``loss``.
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
    loss.make_value_estimator(gamma=cfg.gamma)
    update_loss = loss
    if cfg.impl in ("fused", "compiled"):  # compiled: the trainer wraps it in a CompiledSACUpdate
        update_loss = FusedSACLoss(loss, actor_net, reward_key=reward_key, gamma=cfg.gamma, action_spec=action_spec)
    if compile and cfg.impl != "compiled":  # impl=compiled compiles the whole update itself
        mode = "reduce-overhead" if torch.device(device).type == "cuda" else None
        if cfg.impl == "fused":  # compile the pure tensor function; reading the batch stays eager
            update_loss.losses = torch.compile(update_loss.losses, mode=mode)
        else:
            update_loss = torch.compile(loss, mode=mode)
    optimizer = torch.optim.Adam(
        [
            {"params": list(loss.actor_network_params.flatten_keys().values()), "lr": cfg.actor_lr},
            {"params": list(loss.qvalue_network_params.flatten_keys().values()), "lr": cfg.qvalue_lr},
            {"params": [loss.log_alpha], "lr": cfg.alpha_lr},
        ],
        fused=True,
    )
    return actor, loss, update_loss, optimizer, SoftUpdate(loss, eps=cfg.polyak)
