"""Every reward source (sors, rrd, ircr, delayed, dense) with every agent (sac, td3), one trainer."""

import pytest
import torch

from tests.test_trainer import tiny_config
from torchrl_sors.config import Agent, RewardConfig, RewardSource, run_label
from torchrl_sors.rewards import REWARD_SOURCES
from torchrl_sors.trainer import Trainer
from torchrl_sors.trainer.checkpoint import latest_checkpoint

COMBOS = [(source, agent) for source in RewardSource for agent in Agent]


def _cfg(source, agent, total_steps=1000):
    cfg = tiny_config(agent=agent)
    cfg.reward.source = source  # tiny_config resolved algo=sors: set the pair by hand, as reward=/agent= do
    cfg.algo, cfg.total_steps = None, total_steps
    return cfg


@pytest.mark.parametrize(("source", "agent"), COMBOS, ids=[f"{s.value}-{a.value}" for s, a in COMBOS])
def test_every_reward_source_and_agent_trains_checkpoints_and_resumes(tmp_path, source, agent):
    cfg = _cfg(source, agent)
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    assert trainer.agent_updates > 0  # the agent learned
    learned = source in (RewardSource.sors, RewardSource.rrd)
    assert (trainer.reward_updates > 0) == learned
    assert latest_checkpoint(tmp_path / "checkpoints") is not None
    batch = trainer._agent_sample(8)  # what the agent is given
    assert ("next", REWARD_SOURCES[source].key) in batch.keys(True)  # what the agent reads is in its batches
    assert torch.isfinite(batch["next", REWARD_SOURCES[source].key]).all()
    if source == RewardSource.ircr:  # normalised returns of complete episodes
        guidance = batch["next", "guidance_reward"]
        assert ((guidance >= 0) & (guidance <= 1)).all()
    cfg = _cfg(source, agent, total_steps=1500)
    resumed = Trainer(cfg, tmp_path)
    assert resumed.env_steps == 1000
    resumed.train()
    assert resumed.env_steps == 1500 and resumed.agent_updates > trainer.agent_updates
    if cfg.agent.name == Agent.td3:
        assert "td3/loss_qvalue" in resumed._metrics and "td3/loss_actor" in resumed._metrics


def test_a_checkpoint_of_another_source_or_agent_is_refused(tmp_path):
    from torchrl_sors.trainer.checkpoint import CheckpointError

    Trainer(_cfg(RewardSource.delayed, Agent.td3), tmp_path).train()
    with pytest.raises(CheckpointError, match="reward=delayed agent=td3 .* not reward=delayed agent=sac"):
        Trainer(_cfg(RewardSource.delayed, Agent.sac), tmp_path)


def test_algo_is_the_shorthand_of_a_source_and_an_agent():
    assert run_label(tiny_config()) == "sors"
    cfg = _cfg(RewardSource.rrd, Agent.sac)
    assert run_label(cfg) == "rrd_sac"
    with pytest.raises(ValueError, match="algo=sac means reward=delayed agent=sac"):
        tiny_config(algo="sac", agent=Agent.td3)


@pytest.mark.parametrize("source", [RewardSource.rrd, RewardSource.ircr])
def test_the_agent_reads_its_source_s_reward_and_nothing_else(tmp_path, source):
    """NaN in the other reward entries does not reach the update; NaN in its own entry does."""
    cfg = _cfg(source, Agent.sac, total_steps=600)
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    clean_sample = trainer.agent_rb.sample
    read = REWARD_SOURCES[source].key

    def poisoned(keys):
        def sample(**kwargs):
            batch = clean_sample(**kwargs)
            for key in keys:
                batch["next", key] = torch.full_like(batch["next", "reward"], float("nan"))
            return batch

        return sample

    trainer.agent_rb.sample = poisoned({"learned_reward", "reward", "dense_reward", "guidance_reward"} - {read})
    trainer.agent.update_round(trainer._agent_sample)
    trainer.agent_rb.sample = poisoned([read])
    with pytest.raises(FloatingPointError, match="non-finite SAC loss"):
        trainer.agent.update_round(trainer._agent_sample)


def test_listwise_groups_train_through_the_trainer(tmp_path):
    """reward.group_size=4: groups of 4 episodes and the Plackett-Luce loss, the same schedule."""
    from torchrl_sors.data.group_sampler import TrajectoryGroupSampler

    cfg = tiny_config()
    cfg.reward.group_size = 4
    trainer = Trainer(cfg, tmp_path)
    trainer.train()
    assert isinstance(trainer.reward.pairs, TrajectoryGroupSampler) and trainer.reward.pairs.group_size == 4
    assert trainer.reward.learner.loss.group_size == 4
    assert trainer.reward_updates > 0 and trainer.agent_updates > 0
    assert 0.0 <= trainer._metrics["reward/accuracy"] <= 1.0
    with pytest.raises(ValueError, match="group_size=1 must be an integer >= 2"):
        RewardConfig(group_size=1)
