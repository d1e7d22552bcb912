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


def test_an_async_collector_worker_acts_with_the_weights_the_compiled_update_writes():
    """async_collection: TorchRL moves the policy's parameters to shared memory; after bind() the
    compiled update's in-place writes reach the worker process."""
    import functools

    from torchrl.collectors import AsyncCollector

    from torchrl_sors.agents.compiled_sac import CompiledSACUpdate
    from torchrl_sors.trainer.loop import _worker_env

    cfg = EnvConfig(name="hopper", id="Hopper-v5")
    env = make_env(cfg, seed=0)
    actor, loss, fused, optim, _ = make_sac(env, SACConfig(hidden_sizes=[32, 32], qvalue_lr=1e-3), reward_key="reward")
    spec = env.action_spec_unbatched
    update = CompiledSACUpdate(fused, optim, polyak=0.995, compile=False)
    sampler = TanhNormalSampler(actor.module[0].module, spec.space.low, spec.space.high)
    collector = AsyncCollector(
        functools.partial(_worker_env, cfg, 0),
        sampler,
        frames_per_batch=50,
        total_frames=500,
        exploration_type=ExplorationType.RANDOM,
    )
    try:
        update.bind()
        batches = iter(collector)
        assert next(batches)["action"].mean() < 0.9
        with torch.no_grad():
            update._params[5][:3] = 50.0  # the actor's last bias, loc part: every action -> +1
        collector.update_policy_weights_()
        actions = [next(batches)["action"] for _ in range(3)][-1]
        assert actions.mean() > 0.999
    finally:
        collector.shutdown()
