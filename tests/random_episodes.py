"""Random-policy Hopper-v5 steps through the repo's delayed-reward env (shared by the IRCR and RRD tests)."""

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import RandomPolicy

from torchrl_sors.config import EnvConfig
from torchrl_sors.envs import make_env


def random_hopper_batches(frames: int, *, seed: int = 0, frames_per_batch: int = 200) -> list:
    """Flat collector batches of ``frames`` random-action steps (episodes of about 23 steps)."""
    env = make_env(EnvConfig(name="hopper", id="Hopper-v5"), seed=seed)
    torch.manual_seed(seed)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=frames_per_batch, total_frames=frames)
    try:
        return [batch.reshape(-1) for batch in collector]
    finally:
        collector.shutdown()
        env.close()


def dense_returns(data) -> dict[int, float]:
    """Dense return of every trajectory id in ``data`` that ends in it (the steps of one collector)."""
    traj = data["collector", "traj_ids"]
    ended = traj[data["next", "done"].reshape(-1)].tolist()
    return {t: float(data["next", "dense_reward"][traj == t].sum()) for t in ended}
