"""`td3.impl=compiled` (the default) computes the updates TorchRL's eager TD3Loss path computes."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

from torchrl_sors.agents.td3 import TD3Agent
from torchrl_sors.config import AgentConfig, TD3Config


def _agent(env, impl, seed=0):
    torch.manual_seed(seed)
    cfg = TD3Config(hidden_sizes=[64, 64], impl=impl)
    return TD3Agent(env, cfg, AgentConfig(updates_per_round=4, batch_size=100), reward_key="reward")


def _batches(env, n, seed=1):
    """Transitions as the replay buffer holds them: terminal ones among them, actions within bounds."""
    g = torch.Generator().manual_seed(seed)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    low, high = env.action_spec.space.low, env.action_spec.space.high
    return [
        TensorDict(
            {
                "observation": torch.randn(100, obs_dim, generator=g),
                "action": low + (high - low) * torch.rand(100, act_dim, generator=g),
                "next": {
                    "observation": torch.randn(100, obs_dim, generator=g),
                    "reward": torch.randn(100, 1, generator=g),
                    "terminated": torch.rand(100, 1, generator=g) < 0.1,
                    "done": torch.zeros(100, 1, dtype=torch.bool),
                },
            },
            batch_size=[100],
        )
        for _ in range(n)
    ]


@pytest.mark.parametrize("env_id", ["Hopper-v5", "InvertedPendulum-v5"])  # actions in [-1, 1] and [-3, 3]
def test_compiled_updates_equal_td3loss_backward_adam_and_soft_update(env_id):
    """Ten updates (five of them with the delayed actor and target step) from the same start, batches
    and RNG: the same losses, parameters, targets and Adam state as TD3Loss's eager path."""
    env = TransformedEnv(GymEnv(env_id), DoubleToFloat())
    eager, compiled = _agent(env, "torchrl"), _agent(env, "compiled")
    batches = _batches(env, 10)
    losses = {}
    for agent in (eager, compiled):
        torch.manual_seed(5)  # the same smoothing noise
        losses[agent] = [agent.update(batch.clone()) for batch in batches]
    assert [sorted(m) for m in losses[compiled]] == [sorted(m) for m in losses[eager]]
    assert sum("loss_actor" in m for m in losses[eager]) == 5
    for got, expected in zip(losses[compiled], losses[eager]):
        for key in expected:
            torch.testing.assert_close(got[key], expected[key], rtol=1e-4, atol=1e-5, msg=key)
    expected, got = eager.loss.state_dict(), compiled.loss.state_dict()
    assert any("target_actor" in name for name in expected) and any("target_qvalue" in name for name in expected)
    for name, value in expected.items():  # parameters and both targets
        torch.testing.assert_close(got[name], value, rtol=1e-4, atol=1e-6, msg=name)
    for optim in ("actor_optim", "qvalue_optim"):
        for a, b in zip(getattr(eager, optim).state.values(), getattr(compiled, optim).state.values()):
            assert a["step"] == b["step"] == (5 if optim == "actor_optim" else 10)
            torch.testing.assert_close(b["exp_avg"], a["exp_avg"], rtol=1e-3, atol=1e-7)


def test_compiled_rounds_checkpoint_and_resume_as_one_run_and_stop_on_a_non_finite_loss(tmp_path):
    """A round draws its batches at once; a checkpoint taken between rounds resumes the same updates."""
    env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
    data = torch.cat(_batches(env, 4))

    def sample(n):
        return data[torch.randint(len(data), (n,))]

    torch.manual_seed(0)
    straight = _agent(env, "compiled")
    straight.update_round(sample), straight.update_round(sample)
    torch.manual_seed(0)
    first = _agent(env, "compiled")
    metrics = first.update_round(sample)
    assert sorted(metrics) == ["td3/loss_actor", "td3/loss_qvalue"] and first.updates == 4
    torch.save(first.checkpoint_state(), tmp_path / "td3.pt")
    rng = torch.get_rng_state()  # the trainer's checkpoint keeps it too
    resumed = _agent(env, "compiled", seed=7)  # another start, then the checkpoint
    resumed.load_checkpoint_state(torch.load(tmp_path / "td3.pt"))
    torch.set_rng_state(rng)
    resumed.update_round(sample)
    for name, value in straight.loss.state_dict().items():
        torch.testing.assert_close(resumed.loss.state_dict()[name], value, rtol=0, atol=0, msg=name)

    # a non-finite loss anywhere in a round stops it, by name (checked on the resumed agent)
    bad = data.clone()
    bad["next", "reward"][0] = float("nan")
    with pytest.raises(FloatingPointError, match="non-finite TD3 loss.*loss_qvalue"):
        resumed.update_round(lambda n: bad[:n])
    with pytest.raises(ValueError, match="td3.impl='jit'; expected compiled or torchrl"):
        TD3Config(impl="jit")
