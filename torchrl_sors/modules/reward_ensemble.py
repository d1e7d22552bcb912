"""The learned reward r_theta(s, a) of SORS: an ensemble of small tanh nets with unit-norm heads."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

__all__ = ["RewardEnsemble", "REWARD_PRESETS"]

Preset = Literal["released", "paper"]

#: Architectures of the reward net. "released": the authors' public code, which produced the
#: published curves (2 x 128 tanh, bias feature). "paper": the paper's text (3 x 256 tanh, no bias).
REWARD_PRESETS: dict[str, dict] = {
    "released": {"hidden_sizes": (128, 128), "bias_feature": True},
    "paper": {"hidden_sizes": (256, 256, 256), "bias_feature": False},
}


class _EnsembleLinear(nn.Module):
    """K independent affine maps applied in one batched matmul.

    Written by hand because TorchRL has no ensemble linear layer: ``torch.vmap`` over K
    ``nn.Linear`` copies is slower on CPU for nets this small, and a Python loop over members would
    serialise K small matmuls.
    """

    def __init__(self, num_members: int, in_features: int, out_features: int, *, bias: bool = True):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default init, per member
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(num_members, 1, out_features).uniform_(-bound, bound)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [T, in] (shared by all members) or [K, T, in] (one batch per member) -> [K, T, out]
        if self.bias is None:
            return torch.matmul(x, self.weight)
        if x.dim() == 2:
            x = x.expand(self.weight.shape[0], *x.shape)
        return torch.baddbmm(self.bias, x, self.weight)


class RewardEnsemble(TensorDictModuleBase):
    """SORS's learned reward r_theta(s, a): the mean of K small nets with unit-norm linear heads.

    Each member (paper Sec. V and the authors' code) is an MLP with tanh hidden layers, then a tanh
    feature layer phi of size ``num_features`` (optionally plus a constant bias feature), then the
    dot product ``w . phi / ||w||_2``: the unit norm bounds each member's reward by
    ``sqrt(num_features + bias_feature)``. The ensemble's reward is the mean over members. All
    members run in one batched computation; :meth:`member_rewards` gives them one by one.

    As a TensorDict module it reads ``in_keys`` (default ``["observation", "action"]``;
    ``["observation"]`` for a state-only reward) and writes the mean reward under ``out_key``,
    shaped like the env reward (``[*batch, 1]``).

    Args:
        in_features (int): the total size of the input entries (see :meth:`from_env`).

    Keyword Args:
        preset ("released" | "paper"): the architecture of :data:`REWARD_PRESETS`. Defaults to
            ``"released"``, the code that produced the paper's curves.
        num_members (int): ensemble size K. Defaults to 4.
        hidden_sizes (sequence of int, optional): overrides the preset's hidden layers.
        num_features (int): size of the tanh feature layer. Defaults to 4.
        bias_feature (bool, optional): overrides the preset's constant feature.
        in_keys (sequence of NestedKey): input entries, concatenated along the last dim.
        out_key (NestedKey): where :meth:`forward` writes the reward. Defaults to
            ``"learned_reward"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> net = RewardEnsemble(11 + 3)
        >>> td = TensorDict(observation=torch.randn(5, 11), action=torch.randn(5, 3), batch_size=[5])
        >>> net(td)["learned_reward"].shape
        torch.Size([5, 1])
        >>> net.member_rewards(torch.randn(5, 14)).shape   # [K, T]
        torch.Size([4, 5])
        >>> bool(net.member_rewards(torch.randn(5, 14)).abs().max() <= 5 ** 0.5)
        True
    """

    def __init__(
        self,
        in_features: int,
        *,
        preset: Preset = "released",
        num_members: int = 4,
        hidden_sizes: Sequence[int] | None = None,
        num_features: int = 4,
        bias_feature: bool | None = None,
        in_keys: Sequence[NestedKey] = ("observation", "action"),
        out_key: NestedKey = "learned_reward",
    ):
        super().__init__()
        if preset not in REWARD_PRESETS:
            raise ValueError(f"RewardEnsemble: preset={preset!r} is unknown; choose one of {sorted(REWARD_PRESETS)}.")
        config = REWARD_PRESETS[preset]
        hidden_sizes = tuple(config["hidden_sizes"] if hidden_sizes is None else hidden_sizes)
        bias_feature = config["bias_feature"] if bias_feature is None else bool(bias_feature)
        for name, value in (("in_features", in_features), ("num_members", num_members), ("num_features", num_features)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"RewardEnsemble: {name}={value!r} is invalid; expected a positive integer.")
        if any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in hidden_sizes):
            raise ValueError(f"RewardEnsemble: hidden_sizes={hidden_sizes!r} must be positive integers.")
        self.in_keys = list(in_keys)
        self.out_keys = [out_key]
        self.preset = preset
        self.num_members = num_members
        self.bias_feature = bias_feature
        sizes = (in_features, *hidden_sizes, num_features)
        self.layers = nn.ModuleList(_EnsembleLinear(num_members, a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.head = nn.Parameter(torch.randn(num_members, num_features + int(bias_feature)))

    @classmethod
    def from_env(cls, env, *, observation_only: bool = False, **kwargs) -> RewardEnsemble:
        """Builds the ensemble with its input size read from ``env``'s observation and action specs."""
        obs_spec = env.observation_spec_unbatched["observation"]
        in_features = obs_spec.shape[-1]
        in_keys = ["observation"]
        if not observation_only:
            in_features += env.action_spec_unbatched.shape[-1]
            in_keys.append("action")
        return cls(in_features, in_keys=in_keys, **kwargs)

    @property
    def in_features(self) -> int:
        return self.layers[0].weight.shape[1]

    def unit_head(self) -> torch.Tensor:
        """The head weights w / ||w||_2 of every member, ``[K, F]``."""
        return self.head / self.head.norm(dim=-1, keepdim=True)

    def member_rewards(self, x: torch.Tensor) -> torch.Tensor:
        """Rewards of every member.

        Args:
            x: ``[T, in_features]`` (all members see the same steps) or ``[K, T, in_features]``
                (member k sees ``x[k]``).

        Returns:
            ``[K, T]``.
        """
        if x.shape[-1] != self.in_features:
            raise ValueError(f"RewardEnsemble: input has {x.shape[-1]} features, expected {self.in_features}.")
        h = x
        for layer in self.layers:
            h = torch.tanh(layer(h))
        head = self.unit_head()
        if self.bias_feature:  # the constant feature's weight acts as a per-member offset
            return torch.matmul(h, head[:, :-1, None]).squeeze(-1) + head[:, -1:]
        return torch.matmul(h, head[:, :, None]).squeeze(-1)

    def inputs(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The concatenated input entries of ``tensordict``, ``[*batch, in_features]``."""
        return torch.cat([tensordict.get(key) for key in self.in_keys], dim=-1)

    def reward(self, x: torch.Tensor) -> torch.Tensor:
        """The ensemble's reward of ``x`` ``[*batch, in_features]``, shaped ``[*batch, 1]``."""
        batch = x.shape[:-1]
        return self.member_rewards(x.reshape(-1, x.shape[-1])).mean(0).reshape(*batch, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.reward(self.inputs(tensordict)))
        return tensordict
