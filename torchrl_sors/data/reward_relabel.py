"""Writes the current learned reward into each sampled SAC batch (SORS's fresh relabelling)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from torchrl_sors.modules.reward_ensemble import RewardEnsemble
from torchrl_sors.objectives.preference_loss import check_reward_module, module_step_rewards

__all__ = ["RewardRelabel"]


class RewardRelabel(Transform):
    """Replay-buffer transform: r_theta(s_t, a_t) of the current reward model, per sampled step.

    SORS trains SAC on the learned reward instead of the env reward, "evaluated afresh" on every
    batch (Memarian, Goo et al., IROS 2021, Alg. 1; the authors' code relabels at update time).
    Appended to the SAC buffer, this transform writes the reward model's output for the root
    ``in_keys`` of each sampled transition under ``out_key`` (default
    ``("next", "learned_reward")``), shaped ``[B, 1]`` like the env reward, under ``no_grad``, with
    the model's weights at sampling time, on the batch's device. The env reward is never
    overwritten. SAC reads the new entry with ``SACLoss.set_keys(reward="learned_reward")``.

    The reward model is a :class:`~torchrl_sors.RewardEnsemble` (its mean reward, computed
    directly from the concatenated inputs) or any TensorDict module that reads its ``in_keys`` and
    writes one reward per step (``[B]`` or ``[B, 1]``) under its ``out_keys[0]`` (e.g. a
    ``TensorDictModule`` around an MLP, a state-only reward, a CNN on pixels). Such a module runs
    on a selection of the batch's ``in_keys`` (moved to the device of its first parameter), so its
    own outputs never reach the batch: only ``out_key`` is written.

    The model is held by reference, not as a submodule: ``append_transform`` puts transforms in
    eval mode and clones nothing, so the reward model stays in train mode and shares its weights
    with the :class:`~torchrl_sors.PreferenceLoss` that updates it. Use a buffer without
    ``prefetch`` (prefetched batches are labelled by the weights of the moment they were drawn).

    Args:
        reward_network (RewardEnsemble or TensorDict module): the learned reward (see above).

    Keyword Args:
        out_key (NestedKey): where the learned reward goes. Defaults to ``("next", "learned_reward")``.
        check_finite (bool): raise ``FloatingPointError`` on a non-finite learned reward. Defaults to True.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> net = RewardEnsemble(3 + 1)
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4)
        >>> rb.append_transform(RewardRelabel(net))  # doctest: +ELLIPSIS
        TensorDictReplayBuffer(...)
        >>> _ = rb.extend(TensorDict(observation=torch.randn(10, 3), action=torch.randn(10, 1),
        ...     next=TensorDict(reward=torch.zeros(10, 1), batch_size=[10]), batch_size=[10]))
        >>> batch = rb.sample()
        >>> x = torch.cat([batch["observation"], batch["action"]], -1)
        >>> torch.allclose(batch["next", "learned_reward"], net.reward(x))
        True
        >>> bool((batch["next", "reward"] == 0).all()), net.training
        (True, True)

        Any TensorDict module that writes one reward per step, here a state-only MLP:

        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP
        >>> mlp = TensorDictModule(MLP(in_features=3, out_features=1, num_cells=[16]),
        ...                        in_keys=["observation"], out_keys=["r"])
        >>> rb.append_transform(RewardRelabel(mlp, out_key=("next", "r_mlp")))  # doctest: +ELLIPSIS
        TensorDictReplayBuffer(...)
        >>> batch = rb.sample()
        >>> with torch.no_grad():
        ...     torch.equal(batch["next", "r_mlp"], mlp.module(batch["observation"]))
        True
        >>> batch["next", "r_mlp"].shape, "r" in batch.keys()
        (torch.Size([4, 1]), False)
    """

    def __init__(
        self,
        reward_network: RewardEnsemble | TensorDictModuleBase,
        *,
        out_key: NestedKey = ("next", "learned_reward"),
        check_finite: bool = True,
    ):
        if unravel_key(out_key) in (("next", "reward"), "reward"):
            raise ValueError(
                f"RewardRelabel: out_key={out_key!r} would overwrite the env reward; write the learned "
                "reward under its own key (the default is ('next', 'learned_reward'))."
            )
        if not isinstance(reward_network, RewardEnsemble):
            check_reward_module(reward_network, "RewardRelabel")
        super().__init__(in_keys=list(reward_network.in_keys), out_keys=[out_key])
        self.__dict__["reward_network"] = reward_network  # by reference: see the class docstring
        self.check_finite = check_finite

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase):
            raise RuntimeError(
                "RewardRelabel is a replay-buffer transform (rb.append_transform(...)); in an env it "
                "would label steps with a reward model that changes before SAC samples them."
            )
        super().set_container(container)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        net = self.reward_network
        if isinstance(net, RewardEnsemble):
            device = net.layers[0].weight.device
            inputs = [tensordict.get(key, None) for key in self.in_keys]
            missing = [key for key, value in zip(self.in_keys, inputs) if value is None]
            if missing:
                raise KeyError(
                    f"RewardRelabel: the reward ensemble reads {', '.join(map(str, missing))}, which the batch "
                    f"lacks. Entries present: {', '.join(sorted(map(str, tensordict.keys(True, True))))}."
                )
            x = torch.cat([value.to(device) for value in inputs], dim=-1)
            reward = net.reward(x)
        else:  # any module: on a selection of its in_keys (its own outputs stay out of the batch)
            param = next(net.parameters(), None) if isinstance(net, torch.nn.Module) else None
            device = None if param is None else param.device
            steps = tensordict.batch_size
            reward = module_step_rewards(net, tensordict, steps, "RewardRelabel", device=device).unsqueeze(-1)
        if self.check_finite and not torch.isfinite(reward).all():
            raise FloatingPointError("RewardRelabel: the learned reward of the sampled batch is not finite.")
        tensordict.set(self.out_keys[0], reward.to(tensordict.device) if tensordict.device else reward)
        return tensordict

    def _step(self, tensordict, next_tensordict):
        raise RuntimeError("RewardRelabel is a replay-buffer transform and cannot be used in an env.")

    def _reset(self, tensordict, tensordict_reset):
        raise RuntimeError("RewardRelabel is a replay-buffer transform and cannot be used in an env.")
