"""The reward sources the trainer trains an agent on (:class:`RewardSource`): the env's delayed and
dense rewards, IRCR's guidance reward, and the learned rewards of SORS and RRD."""

from __future__ import annotations

from torchrl_sors.config import RewardSource as Choice
from torchrl_sors.rewards.base import RewardSource
from torchrl_sors.rewards.env_rewards import DelayedEnvReward, DenseEnvReward
from torchrl_sors.rewards.ircr import IRCRReward
from torchrl_sors.rewards.reward_learner import RewardLearner
from torchrl_sors.rewards.rrd import RRDReward
from torchrl_sors.rewards.sors import SORSReward

__all__ = [
    "DelayedEnvReward",
    "DenseEnvReward",
    "IRCRReward",
    "RRDReward",
    "RewardLearner",
    "RewardSource",
    "SORSReward",
    "REWARD_SOURCES",
    "make_reward_source",
]


#: ``reward.source`` -> its class (a new source: its module, a line here, a ``conf/reward/`` YAML)
REWARD_SOURCES: dict[Choice, type[RewardSource]] = {
    Choice.sors: SORSReward,
    Choice.rrd: RRDReward,
    Choice.ircr: IRCRReward,
    Choice.delayed: DelayedEnvReward,
    Choice.dense: DenseEnvReward,
}


def make_reward_source(cfg, env, storage) -> RewardSource:
    """The reward source ``cfg.reward.source`` names, built over the run's ``storage``.

    ``cfg`` is the run's :class:`~torchrl_sors.config.TrainConfig` (the learned rewards read its
    ``reward``, ``seed``, ``buffer_size``, ``device`` and the agent's round size)."""
    rc = cfg.reward
    if rc.source == Choice.sors:
        return SORSReward(
            env,
            storage,
            rc,
            seed=cfg.seed,
            capacity=cfg.buffer_size,
            device=cfg.device,
        )
    if rc.source == Choice.rrd:
        return RRDReward(env, storage, rc, steps_per_round=cfg.agent.updates_per_round, device=cfg.device)
    return REWARD_SOURCES[rc.source]()
