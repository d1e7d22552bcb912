"""Builders of the delayed-reward MuJoCo envs used by the trainer."""

from __future__ import annotations

import functools

from torchrl.envs import Compose, DoubleToFloat, EnvCreator, GymEnv, ParallelEnv, RewardSum, StepCounter, TransformedEnv

from torchrl_sors.config import EnvConfig
from torchrl_sors.envs.delayed_reward import DelayedReward

__all__ = ["make_env"]


def _single_env(env_id: str, max_episode_steps: int, device: str) -> TransformedEnv:
    # StepCounter ends episodes inside each env, before DelayedReward (outside), which sees it.
    return TransformedEnv(
        GymEnv(env_id, device=device), Compose(StepCounter(max_steps=max_episode_steps), DoubleToFloat())
    )


def make_env(cfg: EnvConfig, *, seed: int, num_envs: int | None = None, device: str = "cpu") -> TransformedEnv:
    """The env of ``cfg`` with the delayed reward on ``"reward"`` and the dense one on ``"dense_reward"``.

    ``RewardSum`` tracks both returns (``episode_reward``: delayed, ``episode_dense_reward``: true).
    ``num_envs > 1`` steps that many copies in a TorchRL ``ParallelEnv``.
    """
    num_envs = cfg.num_envs if num_envs is None else num_envs
    make = functools.partial(_single_env, cfg.id, cfg.max_episode_steps, device)
    if num_envs == 1:
        env = make().append_transform(Compose(DelayedReward(cfg.delay), RewardSum()))
    else:
        env = TransformedEnv(
            ParallelEnv(num_envs, EnvCreator(make), mp_start_method="spawn"),
            Compose(DelayedReward(cfg.delay), RewardSum()),
        )
    env.set_seed(seed)
    return env
