"""`sac.impl=compiled` (the default) computes the updates the plain eager path computes."""

import pytest
import torch
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

from torchrl_sors.agents.compiled_sac import METRICS, CompiledSACUpdate
from torchrl_sors.agents.sac import make_sac
from torchrl_sors.config import SACConfig


def _agent(env_id, seed=0):
    env = TransformedEnv(GymEnv(env_id), DoubleToFloat())
    torch.manual_seed(seed)
    return make_sac(env, SACConfig(hidden_sizes=[64, 64], qvalue_lr=1e-3), reward_key="reward"), env


def _batches(env, n, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    low, high = env.action_spec.space.low, env.action_spec.space.high
    return [
        (
            torch.randn(100, obs_dim, generator=g),
            low + (high - low) * torch.rand(100, act_dim, generator=g),
            torch.randn(100, obs_dim, generator=g),
            torch.randn(100, generator=g),
            (torch.rand(100, generator=g) > 0.1).float(),
        )
        for _ in range(n)
    ]


@pytest.mark.parametrize("env_id", ["Hopper-v5", "InvertedPendulum-v5"])  # actions in [-1, 1] and [-3, 3]
def test_compiled_updates_equal_losses_backward_adam_and_soft_update(env_id):
    (actor, loss, fused, optim, soft_update), env = _agent(env_id)
    (_, loss2, fused2, optim2, _), _ = _agent(env_id)
    update = CompiledSACUpdate(fused2, optim2, polyak=0.995)
    batches = _batches(env, 10)
    torch.manual_seed(5)
    plain = []
    for batch in batches:  # the same losses, eager, then backward, Adam and the soft update
        out = fused.losses(*batch)
        optim.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        optim.step()
        soft_update.step()
        plain.append(torch.stack([out[k].detach() for k in METRICS]))
    torch.manual_seed(5)
    compiled = [update(*batch) for batch in batches]
    torch.testing.assert_close(torch.stack(compiled), torch.stack(plain), rtol=1e-4, atol=1e-5)
    expected, got = loss.state_dict(), loss2.state_dict()  # parameters, targets and temperature
    assert any("target" in name for name in expected) and "log_alpha" in expected
    for name, value in expected.items():
        torch.testing.assert_close(got[name], value, rtol=1e-4, atol=1e-6, msg=name)
    for a, b in zip(optim.state.values(), optim2.state.values()):
        assert a["step"] == b["step"] == 10
        torch.testing.assert_close(b["exp_avg"], a["exp_avg"], rtol=1e-3, atol=1e-7)


def test_bind_follows_a_loaded_optimiser_state():
    (_, loss, fused, optim, _), env = _agent("Hopper-v5")
    update = CompiledSACUpdate(fused, optim, polyak=0.995, compile=False)
    batch = _batches(env, 1)[0]
    update(*batch)
    state = optim.state_dict()
    optim.load_state_dict(state)  # new state tensors: the update must write into those
    update.bind()
    update(*batch)
    assert all(s["step"] == 2 for s in optim.state.values())


def test_refuses_what_it_does_not_reproduce():
    (_, loss, fused, optim, _), _ = _agent("Hopper-v5")
    with pytest.raises(TypeError, match="torch.optim.Adam"):
        CompiledSACUpdate(fused, torch.optim.SGD(loss.parameters(), lr=0.1), polyak=0.995)
    for group in optim.param_groups:
        group["weight_decay"] = 0.01
    with pytest.raises(ValueError, match="weight decay"):
        CompiledSACUpdate(fused, optim, polyak=0.995)
    with pytest.raises(ValueError, match="polyak=1.0"):
        CompiledSACUpdate(fused, optim, polyak=1.0)
