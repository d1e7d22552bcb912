"""LeanCollector yields TorchRL Collector's batches bit for bit, and refuses envs it cannot step."""

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, GymEnv, TransformedEnv

from tests.test_trainer import tiny_config
from torchrl_sors.agents.sac import TanhNormalSampler, make_sac
from torchrl_sors.config import Algo, EnvConfig, SACConfig
from torchrl_sors.envs import make_env
from torchrl_sors.envs.lean_collector import LeanCollector, unsupported
from torchrl_sors.trainer import Trainer


def _policy(env):
    torch.manual_seed(0)  # the same weights whatever ran before
    actor, *_ = make_sac(env, SACConfig(hidden_sizes=[64, 64], qvalue_lr=1e-3), reward_key="reward")
    spec = env.action_spec_unbatched
    return TanhNormalSampler(actor.module[0].module, spec.space.low, spec.space.high)


def _batches(kind, cfg, policy, **kwargs):
    env = make_env(cfg, seed=3)
    torch.manual_seed(11)
    if kind == "torchrl":
        collector = Collector(env, policy, exploration_type=ExplorationType.RANDOM, **kwargs)
    else:
        collector = LeanCollector(env, policy, **kwargs)
    return [batch.clone() for batch in collector]


@pytest.mark.parametrize(
    "env_cfg",
    [
        # Hopper terminates (random actions: ~20 steps) and is cut at 30 steps; delay 7 pays mid-episode.
        EnvConfig(name="hopper", id="Hopper-v5", delay=7, max_episode_steps=30),
        # HalfCheetah never terminates; the episodic reward (delay None) is paid at truncation only.
        EnvConfig(name="halfcheetah", id="HalfCheetah-v5", delay=None, max_episode_steps=45),
    ],
    ids=["hopper-delay7", "halfcheetah-episodic"],
)
def test_batches_equal_torchrl_collector_bit_for_bit(env_cfg):
    policy = _policy(make_env(env_cfg, seed=0))
    kwargs = {"frames_per_batch": 50, "total_frames": 420, "init_random_frames": 100}
    ours, theirs = _batches("lean", env_cfg, policy, **kwargs), _batches("torchrl", env_cfg, policy, **kwargs)
    assert len(ours) == len(theirs) == 9  # the last batch is whole, as Collector's
    for mine, ref in zip(ours, theirs):
        assert set(mine.keys(True, True)) == set(ref.keys(True, True))
        for key in ref.keys(True, True):
            assert mine[key].dtype == ref[key].dtype and mine[key].shape == ref[key].shape, key
            assert torch.equal(mine[key], ref[key]), key
    steps = torch.cat([b for b in ours])
    done = steps["next", "done"].squeeze(-1)
    assert steps["next", "truncated"].any() and done.sum() >= 8  # the episode ends were exercised
    if env_cfg.delay is None:
        assert torch.equal(steps["next", "reward"] != 0, done.unsqueeze(-1))
    else:
        assert (steps["next", "terminated"] & ~steps["next", "truncated"]).any()
    assert (steps["collector", "traj_ids"].diff() >= 0).all()


def test_unsupported_envs_are_refused_naming_what_differs():
    assert unsupported(make_env(EnvConfig(name="hopper", id="Hopper-v5"), seed=0)) is None
    with pytest.raises(ValueError, match="transforms are \\[\\].*collection=torchrl"):
        LeanCollector(TransformedEnv(GymEnv("Hopper-v5")), None, frames_per_batch=10, total_frames=10)
    parallel = make_env(EnvConfig(name="hopper", id="Hopper-v5", num_envs=2), seed=0)
    assert "over ParallelEnv" in unsupported(parallel)
    env = make_env(EnvConfig(name="hopper", id="Hopper-v5"), seed=0)
    with pytest.raises(TypeError, match="act\\(observation\\)"):
        LeanCollector(env, lambda td: td, frames_per_batch=10, total_frames=10)
    with pytest.raises(ValueError, match="frames_per_batch=0"):
        LeanCollector(env, _policy(env), frames_per_batch=0, total_frames=10)
    parallel.close()


def test_trainer_runs_are_identical_with_lean_and_torchrl_collection(tmp_path):
    """Same config and seed: the same stored steps, the same networks after reward and SAC updates."""
    trainers = {}
    for collection in ("lean", "torchrl"):
        trainer = Trainer(tiny_config(collection=collection), tmp_path / collection)
        trainer.train()
        assert trainer.agent_updates > 0 and trainer.reward_updates > 0
        trainers[collection] = trainer
    lean, ref = trainers["lean"], trainers["torchrl"]
    n = len(ref.storage)
    assert len(lean.storage) == n == 1000
    for key in ref.storage[:n].keys(True, True):
        assert torch.equal(lean.storage[:n][key], ref.storage[:n][key]), key
    for a, b in zip(lean.agent.loss.parameters(), ref.agent.loss.parameters(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(lean.reward.reward_network.parameters(), ref.reward.reward_network.parameters(), strict=True):
        assert torch.equal(a, b)


def test_collection_lean_is_refused_where_it_cannot_collect_and_auto_falls_back(tmp_path):
    parallel = EnvConfig(name="hopper", id="Hopper-v5", max_episode_steps=200, num_envs=2)
    with pytest.raises(ValueError, match="collection=lean steps one env on the CPU .*env.num_envs=2"):
        tiny_config(env=parallel, collection="lean")
    with pytest.raises(ValueError, match="collection='fast'; expected auto, lean or torchrl"):
        tiny_config(collection="fast")
    trainer = Trainer(tiny_config(env=parallel, algo=Algo.sac), tmp_path / "auto")
    collector = trainer._make_collector()
    assert isinstance(collector, Collector)
    collector.shutdown()
    trainer = Trainer(tiny_config(algo=Algo.sac), tmp_path / "lean")
    assert isinstance(trainer._make_collector(), LeanCollector)
