"""Behaviour of RewardEnsemble: presets, sizes from env specs, batched members vs a per-member loop."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

from torchrl_sors import REWARD_PRESETS, RewardEnsemble

pytestmark = pytest.mark.usefixtures("_seed")


def layer_sizes(net: RewardEnsemble) -> list[tuple[int, int]]:
    return [tuple(layer.weight.shape[1:]) for layer in net.layers]


def reference_member_reward(net: RewardEnsemble, k: int, x: torch.Tensor) -> torch.Tensor:
    """Member k's reward of x [T, D], computed on its own with plain torch ops (no batching over members)."""
    h = x
    for layer in net.layers:
        weight = layer.weight[k]  # [in, out]
        bias = layer.bias[k, 0]  # [out]
        h = torch.tanh(h @ weight + bias)
    w = net.head[k]
    w = w / torch.sqrt((w**2).sum())
    if net.bias_feature:
        h = torch.cat([h, torch.ones(h.shape[0], 1)], dim=-1)
    return h @ w  # [T]


# ---- architecture -------------------------------------------------------------------------------


def test_default_preset_is_released():
    net = RewardEnsemble(14)
    assert net.preset == "released"
    assert REWARD_PRESETS["released"] == {"hidden_sizes": (128, 128), "bias_feature": True}
    assert net.num_members == 4
    assert net.bias_feature is True
    assert layer_sizes(net) == [(14, 128), (128, 128), (128, 4)]
    assert all(layer.weight.shape[0] == 4 for layer in net.layers)
    assert net.head.shape == (4, 4 + 1)  # bias feature
    assert net.in_features == 14


def test_paper_preset():
    net = RewardEnsemble(14, preset="paper")
    assert net.preset == "paper"
    assert net.bias_feature is False
    assert layer_sizes(net) == [(14, 256), (256, 256), (256, 256), (256, 4)]
    assert net.head.shape == (4, 4)


def test_overrides_of_the_preset():
    net = RewardEnsemble(5, preset="paper", num_members=3, hidden_sizes=[16], num_features=6, bias_feature=True)
    assert layer_sizes(net) == [(5, 16), (16, 6)]
    assert net.head.shape == (3, 7)
    assert net.member_rewards(torch.randn(2, 5)).shape == (3, 2)


def test_unknown_preset_raises_naming_it():
    with pytest.raises(ValueError, match="'tiny'"):
        RewardEnsemble(14, preset="tiny")


@pytest.mark.parametrize(
    "kwargs",
    [
        {"in_features": 0},
        {"in_features": -2},
        {"in_features": 3.0},
        {"in_features": True},
        {"num_members": 0},
        {"num_features": 0},
        {"num_features": 2.5},
        {"hidden_sizes": (128, 0)},
        {"hidden_sizes": (64.0,)},
    ],
)
def test_bad_sizes_raise(kwargs):
    kwargs = {"in_features": 14, **kwargs}
    with pytest.raises(ValueError, match="invalid|must be positive"):
        RewardEnsemble(kwargs.pop("in_features"), **kwargs)


def test_wrong_input_width_raises():
    net = RewardEnsemble(14)
    with pytest.raises(ValueError, match="13 features, expected 14"):
        net.member_rewards(torch.randn(3, 13))


# ---- from_env -----------------------------------------------------------------------------------


def test_from_env_reads_hopper_specs(hopper):
    net = RewardEnsemble.from_env(hopper)
    assert net.in_features == 11 + 3
    assert net.in_keys == ["observation", "action"]

    obs_only = RewardEnsemble.from_env(hopper, observation_only=True, preset="paper")
    assert obs_only.in_features == 11
    assert obs_only.in_keys == ["observation"]
    assert obs_only.preset == "paper"

    # the nets run on the env's own data
    td = hopper.rollout(6)
    assert net(td.clone())["learned_reward"].shape == (6, 1)
    assert obs_only(td.clone())["learned_reward"].shape == (6, 1)


def test_from_env_other_sizes():
    env = TransformedEnv(GymEnv("Walker2d-v5"), DoubleToFloat())
    assert RewardEnsemble.from_env(env).in_features == 17 + 6
    assert RewardEnsemble.from_env(env, observation_only=True).in_features == 17


# ---- forward vs members vs reference --------------------------------------------------------------


@pytest.mark.parametrize("batch", [(7,), (2, 5)])
def test_forward_is_the_mean_of_members(batch):
    net = RewardEnsemble(11 + 3)
    td = TensorDict(observation=torch.randn(*batch, 11), action=torch.randn(*batch, 3), batch_size=batch)
    out = net(td)["learned_reward"]
    assert out.shape == (*batch, 1)
    x = torch.cat([td["observation"], td["action"]], -1).reshape(-1, 14)
    members = net.member_rewards(x)  # [K, T]
    assert members.shape == (4, x.shape[0])
    torch.testing.assert_close(out.reshape(-1), members.mean(0))
    torch.testing.assert_close(net.reward(x), members.mean(0)[:, None])
    # the members are different nets, so the mean is not any single one of them
    assert not torch.allclose(members[0], members[1])


def test_custom_keys():
    net = RewardEnsemble(4, in_keys=["obs"], out_key=("next", "r_hat"))
    td = TensorDict(obs=torch.randn(3, 4), batch_size=[3])
    out = net(td)
    torch.testing.assert_close(out["next", "r_hat"], net.reward(td["obs"]))


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"preset": "paper"}, {"bias_feature": False}, {"num_members": 3, "hidden_sizes": (32,), "num_features": 6}],
    ids=["released", "paper", "released-nobias", "custom"],
)
def test_member_rewards_match_a_per_member_loop(kwargs):
    net = RewardEnsemble(14, **kwargs)
    # non-trivial heads and biases, so that a wrong slice or norm would show
    with torch.no_grad():
        net.head.mul_(torch.rand(net.head.shape[0], 1) * 5 + 0.1)
    x = torch.randn(9, 14) * 2
    members = net.member_rewards(x)
    assert members.shape == (net.num_members, 9)
    for k in range(net.num_members):
        torch.testing.assert_close(members[k], reference_member_reward(net, k, x), atol=1e-5, rtol=1e-5)


def test_per_member_inputs():
    net = RewardEnsemble(14)
    k_members = net.num_members
    x = torch.randn(k_members, 6, 14)
    members = net.member_rewards(x)
    assert members.shape == (k_members, 6)
    for k in range(k_members):
        torch.testing.assert_close(members[k], reference_member_reward(net, k, x[k]), atol=1e-5, rtol=1e-5)

    # a shared [T, D] input is the same as giving every member the same batch
    shared = torch.randn(6, 14)
    torch.testing.assert_close(net.member_rewards(shared), net.member_rewards(shared.expand(k_members, 6, 14)))

    # changing member 2's input only changes member 2's output
    x2 = x.clone()
    x2[2] = torch.randn(6, 14)
    changed = net.member_rewards(x2)
    for k in range(k_members):
        if k == 2:
            assert not torch.allclose(changed[k], members[k])
        else:
            torch.testing.assert_close(changed[k], members[k])


# ---- bound and gradients ----------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["released", "paper"])
def test_member_rewards_are_bounded_by_the_unit_norm_head(preset):
    net = RewardEnsemble(14, preset=preset)
    bound = math.sqrt(4 + int(net.bias_feature))
    with torch.no_grad():
        net.head.mul_(100.0)  # the head's scale must not matter
    x = torch.randn(512, 14) * 50  # saturates the tanh layers
    assert net.member_rewards(x).abs().max() <= bound + 1e-5

    # The bound is tight: features all at +1 and a head aligned with them reach it.
    with torch.no_grad():
        net.layers[-1].weight.zero_()
        net.layers[-1].bias.fill_(20.0)
        net.head.fill_(10.0)
    rewards = net.member_rewards(x)
    torch.testing.assert_close(rewards, torch.full_like(rewards, bound), atol=1e-5, rtol=0)
    torch.testing.assert_close(net.reward(x), torch.full((512, 1), bound), atol=1e-5, rtol=0)


def test_gradients_reach_every_member():
    net = RewardEnsemble(14)
    td = TensorDict(observation=torch.randn(8, 11), action=torch.randn(8, 3), batch_size=[8])
    net(td)["learned_reward"].sum().backward()
    params = dict(net.named_parameters())
    assert set(params) >= {"head", "layers.0.weight", "layers.0.bias", "layers.2.weight"}
    for name, p in params.items():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        for k in range(net.num_members):
            assert p.grad[k].abs().sum() > 0, f"{name}: no gradient for member {k}"


def test_members_have_independent_parameters():
    net = RewardEnsemble(14)
    net.member_rewards(torch.randn(8, 14))[1].sum().backward()
    for name, p in net.named_parameters():
        for k in range(net.num_members):
            has_grad = bool(p.grad[k].abs().sum() > 0)
            assert has_grad == (k == 1), f"{name}: member {k}"
