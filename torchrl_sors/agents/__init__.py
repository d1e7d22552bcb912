"""The agents (:class:`Agent`): SAC (TorchRL's SACLoss, and the compiled update) and TD3."""

from __future__ import annotations

from torchrl_sors.agents.base import Agent
from torchrl_sors.agents.sac import SACAgent, TanhNormalSampler, make_sac
from torchrl_sors.agents.td3 import TD3Agent

__all__ = ["Agent", "SACAgent", "TD3Agent", "TanhNormalSampler", "make_agent", "make_sac"]


def make_agent(cfg, env, *, reward_key: str) -> Agent:
    """The agent ``cfg.agent.name`` names (``sac`` or ``td3``) for ``env``, reading ``("next", reward_key)``.

    ``cfg`` is the run's :class:`~torchrl_sors.config.TrainConfig`: ``agent.*`` holds the schedule
    both agents share, ``sac.*`` and ``td3.*`` each agent's own settings."""
    from torchrl_sors.config import Agent as Choice

    if cfg.agent.name == Choice.td3:
        return TD3Agent(env, cfg.td3, cfg.agent, reward_key=reward_key, device=cfg.device)
    return SACAgent(env, cfg.sac, cfg.agent, reward_key=reward_key, device=cfg.device)
