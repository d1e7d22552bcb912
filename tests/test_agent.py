"""The collection policy writes what the SAC actor (TorchRL's ProbabilisticActor) would."""

import pytest
import torch
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_sors.agents.sac import TanhNormalSampler, make_sac
from torchrl_sors.config import EnvConfig, SACConfig
from torchrl_sors.envs import make_env


@pytest.mark.parametrize("env_id", ["Hopper-v5", "InvertedPendulum-v5"])  # bounds [-1, 1] and [-3, 3]
@pytest.mark.parametrize("mode", [ExplorationType.RANDOM, ExplorationType.DETERMINISTIC])
def test_sampler_writes_the_actors_actions_bit_for_bit(env_id, mode):
    env = make_env(EnvConfig(name="x", id=env_id), seed=0)
    actor, *_ = make_sac(env, SACConfig(hidden_sizes=[32, 32], qvalue_lr=1e-3), reward_key="reward")
    spec = env.action_spec_unbatched
    sampler = TanhNormalSampler(actor.module[0].module, spec.space.low, spec.space.high)
    td = env.rollout(20, actor)  # observations along a real trajectory
    with torch.no_grad(), set_exploration_type(mode):
        torch.manual_seed(0)
        expected = actor(td.clone())["action"]
        torch.manual_seed(0)
        got = sampler(td.clone())["action"]
    assert torch.equal(got, expected)
    assert spec.is_in(got)
    if mode == ExplorationType.RANDOM:
        torch.manual_seed(1)
        assert not torch.equal(sampler(td.clone())["action"], got)  # it samples
