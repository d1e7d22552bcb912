"""TD3 (agent=td3): target policy smoothing in action units, its warm-up, its delayed actor updates."""

import pytest
import torch
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

from tests.test_trainer import tiny_config
from torchrl_sors.agents.td3 import TD3Agent
from torchrl_sors.config import (
    Agent,
    AgentConfig,
    EnvConfig,
    Preset,
    RewardSource,
    TD3Config,
    TrainConfig,
    apply_preset,
)
from torchrl_sors.trainer import Trainer


def _gym(env_id: str) -> TransformedEnv:
    env = TransformedEnv(GymEnv(env_id), DoubleToFloat())
    env.set_seed(0)
    return env


# ---- item 4: target policy smoothing scaled by the half-range ---------------------------------


def test_issue19_item4_target_smoothing_noise_is_in_half_ranges_on_humanoid():
    # Humanoid-v5's actions lie in [-0.4, 0.4]: the smoothing noise must be N(0, 0.2 * 0.4) clipped
    # at 0.5 * 0.4 = 0.2, not N(0, 0.2) clipped at 0.5 (where only the action bounds would clip it).
    env = _gym("Humanoid-v5")
    cfg = TD3Config(hidden_sizes=[])  # linear actor and Q-nets: their target outputs can be set exactly
    agent = TD3Agent(env, cfg, AgentConfig(), reward_key="reward")
    low, high = env.action_spec_unbatched.space.low, env.action_spec_unbatched.space.high
    centre, half_range = (high + low) / 2, (high - low) / 2
    assert torch.allclose(half_range, torch.full_like(half_range, 0.4))
    steps = env.rollout(8)
    torch.manual_seed(0)
    batch = steps[torch.randint(steps.shape[0], (20_000,))]
    loss = agent.loss
    n_obs, n_act = env.observation_spec["observation"].shape[-1], half_range.shape[-1]
    with torch.no_grad():
        loss.target_actor_network_params["module", "net", "0"].zero_()  # target action = the centre
        q_params = loss.target_qvalue_network_params["module", "0"]
    reference = (torch.randn(200_000) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip).std()
    for dim in range(n_act):
        with torch.no_grad():  # both target Q-nets read the dim-th action: Q(s', a') = a'[dim]
            q_params.zero_()
            q_params["weight"][..., 0, n_obs + dim] = 1.0
        _, metadata = loss.value_loss(batch)
        noise = metadata["next_state_value"] - centre[dim]  # the perturbed target action, less the centre
        h = half_range[dim]
        torch.testing.assert_close(noise.abs().max(), cfg.noise_clip * h)  # the clip binds, at 0.5 h
        torch.testing.assert_close(noise.std(), reference * h, rtol=0.05, atol=0.0)  # std 0.2 h, clipped
        assert abs(noise.mean()) < 0.05 * h


# ---- item 5: TD3 warms up with uniform random actions ----------------------------------------


@pytest.mark.parametrize("preset", [Preset.released, Preset.paper])
def test_issue19_item5_td3_warm_up_policy_is_random_under_both_presets(preset):
    env = EnvConfig(name="hopper", id="Hopper-v5")
    td3 = apply_preset(TrainConfig(env=env, agent=AgentConfig(name=Agent.td3), preset=preset))
    sac = apply_preset(TrainConfig(env=env, agent=AgentConfig(name=Agent.sac), preset=preset))
    assert td3.warmup_policy == "random"
    assert sac.warmup_policy == ("policy" if preset == Preset.released else "random")  # SAC keeps the preset's
    chosen = apply_preset(
        TrainConfig(env=env, agent=AgentConfig(name=Agent.td3), preset=preset, warmup_policy="policy")
    )
    assert chosen.warmup_policy == "policy"  # an explicit choice is kept


def test_issue19_item5_td3_trainer_warm_up_actions_spread_like_uniform_random(tmp_path):
    cfg = tiny_config(agent=Agent.td3)  # preset=released, 500 warm-up steps
    cfg.reward.source, cfg.algo, cfg.total_steps = RewardSource.delayed, None, 600
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    actions = trainer.storage[: cfg.warmup_steps]["action"]  # the warm-up's, in collection order
    assert actions.shape == (500, 3)
    # U(-1, 1) per dimension (Hopper's half-range is 1): std 1/sqrt(3) = 0.577, the bounds reached.
    # The untrained deterministic actor plus N(0, 0.1) would give a std near 0.1.
    std = actions.std(0)
    assert ((std > 0.5) & (std < 0.65)).all(), std
    assert (actions.abs().amax(0) > 0.9).all()


# ---- item 16: the actor and the targets move every policy_delay-th update only ----------------


def _snapshot(agent: TD3Agent) -> dict:
    loss = agent.loss
    nets = {
        "qvalue": loss.qvalue_network_params,
        "actor": loss.actor_network_params,
        "target_qvalue": loss.target_qvalue_network_params,
        "target_actor": loss.target_actor_network_params,
    }
    return {name: params.detach().clone() for name, params in nets.items()}


@pytest.mark.parametrize("policy_delay", [2, 3])
def test_issue19_item16_actor_and_targets_update_only_every_policy_delay_th_update(policy_delay):
    env = _gym("Hopper-v5")
    # the compiled update (the default) at test_compiled_td3's sizes: its programs come from the cache
    cfg = TD3Config(hidden_sizes=[64, 64], policy_delay=policy_delay)
    agent = TD3Agent(env, cfg, AgentConfig(), reward_key="reward")
    torch.manual_seed(0)
    batch = env.rollout(100, agent.collect_policy, break_when_any_done=False)
    for update in range(1, 3 * policy_delay + 1):
        before = _snapshot(agent)
        metrics = agent.update(batch)
        after = _snapshot(agent)
        changed = {name: not bool((before[name] == after[name]).all()) for name in before}
        delayed = update % policy_delay == 0
        expected = {"qvalue": True, "actor": delayed, "target_qvalue": delayed, "target_actor": delayed}
        assert changed == expected, f"update {update} of policy_delay={policy_delay}"
        assert ("loss_actor" in metrics) == delayed
