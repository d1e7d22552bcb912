"""``reward=rrd``: randomized return decomposition (Ren et al., ICLR 2022) as a reward source: an
MLP r_theta(s, a) fitted on step subsets of stored complete episodes, relabelling every agent batch."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torchrl._utils import timeit
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import Storage
from torchrl.envs import EnvBase
from torchrl.modules import MLP

from torchrl_sors.config import RewardConfig
from torchrl_sors.data.reward_relabel import RewardRelabel
from torchrl_sors.data.subset_sampler import TrajectorySubsetSampler
from torchrl_sors.objectives.preference_loss import module_step_rewards
from torchrl_sors.objectives.return_decomposition import ReturnDecompositionLoss
from torchrl_sors.rewards.base import RewardSource, crossed
from torchrl_sors.rewards.diagnostics import reward_diagnostics

__all__ = ["RRDReward"]

#: What RRD's sampler adds per step (the loss reads them).
RRD_INFO = ("episode_id", "episode_return", "episode_length", "subset_size")


class RRDReward(RewardSource):
    """``reward=rrd``: an MLP r_theta(s, a) fitted by randomized return decomposition (Ren et al.,
    ICLR 2022) on step subsets of stored complete episodes; ``relabel`` gives it to the agent's
    batches (append it to the agent's buffer). One :meth:`update` is a round of least-squares steps.

    Examples:
        >>> from torchrl.collectors import Collector
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_sors.config import EnvConfig, RewardConfig
        >>> from torchrl_sors.envs import make_env
        >>> env = make_env(EnvConfig(name="hopper", id="Hopper-v5", max_episode_steps=30), seed=0)
        >>> storage = LazyTensorStorage(1000)
        >>> reward = RRDReward(env, storage, RewardConfig(rrd_episodes=2, rrd_subset_size=8))
        >>> buffer = TensorDictReplayBuffer(storage=storage)
        >>> _ = buffer.extend(next(iter(Collector(env, None, frames_per_batch=300, total_frames=300))))
        >>> loss = reward.fit(5)  # 5 least-squares steps on step subsets of stored episodes
        >>> loss >= 0.0
        True
        >>> _ = buffer.append_transform(reward.relabel)
        >>> buffer.sample(4)["next", "learned_reward"].shape
        torch.Size([4, 1])
    """

    key = "learned_reward"

    def __init__(self, env: EnvBase, storage: Storage, rc: RewardConfig, *, steps_per_round: int = 50, device=None):
        self.storage, self.steps_per_round = storage, steps_per_round
        self.update_every, self.kendall_episodes = rc.update_every, rc.kendall_episodes
        self.sampler = TrajectorySubsetSampler(subset_size=rc.rrd_subset_size)
        self.rb = TensorDictReplayBuffer(storage=storage, sampler=self.sampler, batch_size=rc.rrd_episodes)
        mlp = MLP(out_features=1, num_cells=list(rc.rrd_hidden_sizes), activation_class=torch.nn.ReLU, device=device)
        self.reward_network = TensorDictModule(mlp, in_keys=["observation", "action"], out_keys=["learned_reward"])
        with torch.no_grad():
            self.reward_network(env.fake_tensordict().to(device))  # initialise the lazy layers
        self.loss = ReturnDecompositionLoss(self.reward_network)
        self.optim = torch.optim.Adam(self.reward_network.parameters(), lr=rc.rrd_lr)
        self.relabel = RewardRelabel(self.reward_network)

    # ---- the reward-source protocol ------------------------------------------------------------
    def agent_buffer(self, storage: Storage) -> TensorDictReplayBuffer:
        buffer = TensorDictReplayBuffer(storage=storage)
        buffer.append_transform(self.relabel)  # r_theta on every agent batch
        return buffer

    @property
    def ready(self) -> bool:
        return self.updates > 0

    def update(self, before: int, after: int) -> dict[str, float]:
        """One round of ``steps_per_round`` least-squares steps (as many as the agent's updates)
        before each agent round, once a complete episode is stored; diagnostics every
        ``reward.update_every`` env steps and after the first round."""
        if not self.sampler.ready:
            return {}
        metrics = {"reward/loss_rrd": self.fit(self.steps_per_round)}
        self.updates += self.steps_per_round
        if crossed(before, after, self.update_every) or self.updates == self.steps_per_round:
            if not all(torch.isfinite(p).all() for p in self.reward_network.parameters()):
                raise FloatingPointError("non-finite RRD reward parameters")
            metrics.update(reward_diagnostics(self, self.storage, self.kendall_episodes))
        return metrics

    def episode_indexes(self) -> list:
        return [self.sampler]

    def fit(self, steps: int) -> float:
        """``steps`` least-squares steps, each on a fresh sample; returns their mean loss."""
        keys = [*self.reward_network.in_keys, ("next", "done")]
        losses = []
        with timeit("reward_update"):
            for _ in range(steps):
                sample = self.rb.sample().select(*keys, *RRD_INFO, strict=False)
                loss = self.loss(sample)["loss_rrd"]
                self.optim.zero_grad()
                loss.backward()
                self.optim.step()
                losses.append(loss.detach())
        return torch.stack(losses).mean().item()

    def step_rewards(self, steps) -> torch.Tensor:
        """r_theta of every row of ``steps``, flat."""
        return module_step_rewards(self.reward_network, steps, (steps.numel(),), "RRD diagnostics")

    def state_dict(self) -> dict:
        return {"rrd": self.rrd_state()}

    def load_state_dict(self, state: dict) -> None:
        self.load_rrd_state(state["rrd"])

    def rrd_state(self) -> dict:
        return {
            "reward_network": self.reward_network.state_dict(),
            "optim": self.optim.state_dict(),
            "sampler": self.sampler.state_dict(),
        }

    def load_rrd_state(self, state: dict) -> None:
        self.reward_network.load_state_dict(state["reward_network" if "reward_network" in state else "reward_net"])
        self.optim.load_state_dict(state["optim"])
        self.sampler.load_state_dict(state["sampler"])
