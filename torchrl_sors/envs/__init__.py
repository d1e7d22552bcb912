"""Envs: the delayed-reward transform, the delayed-MuJoCo builder, and a lean collector for it."""

from torchrl_sors.envs.delayed_mujoco import make_env
from torchrl_sors.envs.delayed_reward import DelayedReward
from torchrl_sors.envs.lean_collector import LeanCollector

__all__ = ["DelayedReward", "LeanCollector", "make_env"]
