"""Reward learners on frozen episodes: trained with the trainer's own components and schedule,
scored on held-out episodes against the true dense reward.

The online comparison of reward learners goes through RL, where any tiny change of the reward
sends the agent down another path. Here the data is fixed: the complete delayed-reward episodes a
real run stored (:class:`EpisodeDataset`), split into train and held-out episodes. A learner
(:data:`SETTINGS`: SORS's preference loss with its options, RRD) is trained on the train episodes
exactly as a run trains it (the reward source of :func:`~torchrl_sors.rewards.make_reward_source`,
pairs from the real sampler, ``steps_per_round`` SGD steps a round) and :func:`quality` scores it on
the held-out episodes. ``benchmarks/reward_quality.py`` is the command line.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sors.config import EnvConfig, RewardConfig, TrainConfig, apply_preset
from torchrl_sors.envs import make_env
from torchrl_sors.objectives.ranking import episode_returns
from torchrl_sors.rewards.diagnostics import kendall_tau
from torchrl_sors.rewards.rrd import RRDReward
from torchrl_sors.rewards.sors import SORSReward

__all__ = ["EpisodeDataset", "SETTINGS", "quality", "train_offline"]

#: The learners compared: ``RewardConfig`` fields (``source="rrd"``: RRD's decomposition) and
#: ``observation_only`` (a state-only r(s)). Groups of 4 take 5 groups per member: the same 20
#: episodes per SGD step as 10 pairs. ``kK``: each return from K random steps (reward.steps_per_episode).
#: ``sK``: from one random step in each of K strata (reward.subset_draw=stratified); ``sKc``: with the
#: same in-stratum offsets for both episodes of a pair (reward.common_offsets). ``k100p20``: uniform K=100
#: with 20 pairs per member (twice the episodes per SGD step).
SETTINGS: dict[str, dict] = {
    "fp32": {},
    "bf16": {"precision": "bf16"},
    "groups4": {"group_size": 4, "num_pairs": 5},
    "rrd": {"source": "rrd"},
    "paper_net": {"arch": "paper"},
    "state_only": {"observation_only": True},
    **{f"k{k}": {"steps_per_episode": k} for k in (25, 50, 100, 200)},
    **{f"s{k}": {"steps_per_episode": k, "subset_draw": "stratified"} for k in (50, 100, 200)},
    **{f"s{k}c": {"steps_per_episode": k, "subset_draw": "stratified", "common_offsets": True} for k in (50, 100, 200)},
    "k100p20": {"steps_per_episode": 100, "num_pairs": 20},  # uniform K=100, 20 pairs per member
}


@dataclass
class EpisodeDataset:
    """Complete episodes of one env, flat in time order: per step its observation, action and
    dense and delayed rewards; ``lengths`` splits the steps into episodes.

    Examples:
        >>> data = EpisodeDataset("hopper", "Hopper-v5", torch.zeros(5, 11), torch.zeros(5, 3),
        ...                       torch.arange(5.0), torch.tensor([0.0, 1, 0, 0, 9]), torch.tensor([2, 3]))
        >>> data.num_episodes, data.dense_returns.tolist()
        (2, [1.0, 9.0])
        >>> steps = data.steps()
        >>> steps["next", "done"].reshape(-1).tolist(), steps["step_count"].reshape(-1).tolist()
        ([False, True, False, False, True], [0, 1, 0, 1, 2])
    """

    env_name: str
    env_id: str
    observation: torch.Tensor  # [N, obs] float32
    action: torch.Tensor  # [N, act] float32
    dense_reward: torch.Tensor  # [N] float32
    delayed_reward: torch.Tensor  # [N] float32
    lengths: torch.Tensor  # [E] int64, summing to N

    @property
    def num_episodes(self) -> int:
        return self.lengths.numel()

    @property
    def episode_id(self) -> torch.Tensor:
        return torch.repeat_interleave(torch.arange(self.num_episodes), self.lengths)

    @property
    def dense_returns(self) -> torch.Tensor:
        return episode_returns(self.dense_reward.double(), self.episode_id, self.num_episodes)

    @classmethod
    def from_steps(cls, steps, env_name: str, env_id: str) -> EpisodeDataset:
        """The complete episodes (first step to done) among flat stored ``steps`` in write order."""
        traj, start = steps["collector", "traj_ids"].reshape(-1), steps["step_count"].reshape(-1) == 0
        done = steps["next", "done"].reshape(-1)
        keep, lengths = [], []
        for t in traj.unique().tolist():
            rows = (traj == t).nonzero().squeeze(-1)
            if start[rows[0]] and done[rows[-1]] and not done[rows[:-1]].any() and rows.diff().eq(1).all():
                keep.append(rows)
                lengths.append(len(rows))
        rows = torch.cat(keep)
        return cls(
            env_name,
            env_id,
            steps["observation"][rows].float(),
            steps["action"][rows].float(),
            steps["next", "dense_reward"].reshape(-1)[rows].float(),
            steps["next", "reward"].reshape(-1)[rows].float(),
            torch.tensor(lengths),
        )

    def save(self, path: Path) -> None:
        """Compressed ``.npz``: observations and actions in float16 (the same for every learner), rewards float32."""
        np.savez_compressed(
            path,
            env=np.array([self.env_name, self.env_id]),
            observation=self.observation.numpy().astype(np.float16),
            action=self.action.numpy().astype(np.float16),
            dense_reward=self.dense_reward.numpy(),
            delayed_reward=self.delayed_reward.numpy(),
            lengths=self.lengths.numpy(),
        )

    @classmethod
    def load(cls, path: Path) -> EpisodeDataset:
        with np.load(path) as f:
            name, env_id = (str(v) for v in f["env"])
            tensors = [torch.from_numpy(f[k].astype(np.float32)) for k in ("observation", "action")]
            rewards = [torch.from_numpy(f[k]) for k in ("dense_reward", "delayed_reward")]
            return cls(name, env_id, *tensors, *rewards, torch.from_numpy(f["lengths"]).long())

    def episodes(self, which: torch.Tensor) -> EpisodeDataset:
        """The episodes at positions ``which``, in that order."""
        offsets = (self.lengths.cumsum(0) - self.lengths)[which].tolist()
        rows = torch.cat([torch.arange(o, o + n) for o, n in zip(offsets, self.lengths[which].tolist())])
        obs, action = self.observation[rows], self.action[rows]
        dense, delayed = self.dense_reward[rows], self.delayed_reward[rows]
        return replace(
            self,
            observation=obs,
            action=action,
            dense_reward=dense,
            delayed_reward=delayed,
            lengths=self.lengths[which],
        )

    def split(self, held_out: float = 0.3, *, seed: int = 0) -> tuple[EpisodeDataset, EpisodeDataset]:
        """Train and held-out episodes, a random ``held_out`` share of the episodes held out (each in time order)."""
        order = torch.randperm(self.num_episodes, generator=torch.Generator().manual_seed(seed))
        n_test = max(2, round(held_out * self.num_episodes))
        return self.episodes(order[n_test:].sort().values), self.episodes(order[:n_test].sort().values)

    def steps(self) -> TensorDict:
        """The episodes as stored steps: what the samplers index (trajectory ids, step counts, done)."""
        n, episode_id = self.observation.shape[0], self.episode_id
        offsets = (self.lengths.cumsum(0) - self.lengths)[episode_id]
        done = torch.zeros(n, 1, dtype=torch.bool)
        done[self.lengths.cumsum(0) - 1] = True
        return TensorDict(
            {
                "observation": self.observation,
                "action": self.action,
                "step_count": (torch.arange(n) - offsets)[:, None],
                "collector": {"traj_ids": episode_id},
                "next": {
                    "reward": self.delayed_reward[:, None],
                    "dense_reward": self.dense_reward[:, None],
                    "done": done,
                },
            },
            batch_size=[n],
        )


def train_offline(train: EpisodeDataset, setting: str, *, seed: int, rounds: int = 3, steps_per_round: int = 100):
    """A reward learner of :data:`SETTINGS` trained on ``train``'s episodes as a run trains it.

    Returns ``(reward, ms_per_step)``: the reward source (``reward.step_rewards(steps)`` is the
    reward an agent would read) and the mean wall time of one SGD step (pair draw included).
    """
    if setting not in SETTINGS:
        raise ValueError(f"train_offline: setting={setting!r}; expected one of {', '.join(SETTINGS)}.")
    options = dict(SETTINGS[setting])
    observation_only = options.pop("observation_only", False)
    env_cfg = EnvConfig(name=train.env_name, id=train.env_id)
    # fp32 on whole episodes unless the setting says otherwise: the reference every setting is read
    # against (not the trainer's default estimator, which this benchmark chose)
    whole = {"steps_per_episode": None, "subset_draw": "uniform", "common_offsets": False}
    base = {"source": "sors", "steps_per_update": steps_per_round, "precision": "fp32", **whole}
    rc = RewardConfig(**{**base, **options})
    cfg = apply_preset(TrainConfig(env=env_cfg, reward=rc, seed=seed, total_steps=10**9))  # the presets' choices
    env = make_env(env_cfg, seed=seed)  # the specs the nets are built from
    torch.manual_seed(seed)
    storage = LazyTensorStorage(train.observation.shape[0])
    if cfg.reward.source.value == "rrd":
        reward = RRDReward(env, storage, cfg.reward, steps_per_round=steps_per_round)
    else:
        capacity = len(train.observation)
        reward = SORSReward(env, storage, cfg.reward, seed=seed, capacity=capacity, observation_only=observation_only)
    with reward.write_lock():
        TensorDictReplayBuffer(storage=storage).extend(train.steps())
    start = time.perf_counter()
    for _ in range(rounds):
        if isinstance(reward, RRDReward):
            reward.fit(steps_per_round)
        else:
            reward.learner.submit()
            reward.learner.collect()
    ms = (time.perf_counter() - start) * 1e3 / (rounds * steps_per_round)
    env.close()
    return reward, ms


def _pearson(x: torch.Tensor, y: torch.Tensor) -> float:
    return float(torch.corrcoef(torch.stack([x, y]))[0, 1])


def quality(learned: torch.Tensor, dense: torch.Tensor, episode_id: torch.Tensor) -> dict[str, float]:
    """How a learned per-step reward matches the dense one over whole episodes.

    ``tau``: Kendall tau of the learned against the true episode returns (what the preference
    labels ask for). ``step_r``: Pearson r of the per-step rewards. ``within_r``: the same after
    subtracting each episode's mean from both (does r_theta rank the steps inside an episode like
    the dense reward: the shaping an agent gets beyond the ordering of episodes). ``scale``: the
    learned reward's std per step.

    Examples:
        >>> q = quality(torch.tensor([0.0, 1, 2, 5]), torch.tensor([0.0, 2, 4, 3]), torch.tensor([0, 0, 1, 1]))
        >>> q["tau"], round(q["step_r"], 3), round(q["within_r"], 3)   # episodes ordered; steps inside not
        (1.0, 0.632, -0.141)
    """
    learned, dense = learned.reshape(-1).double(), dense.reshape(-1).double()
    n = int(episode_id.max()) + 1
    learned_ret, true_ret = episode_returns(learned, episode_id, n), episode_returns(dense, episode_id, n)
    length = torch.bincount(episode_id, minlength=n).double()
    centred = [v - (r / length)[episode_id] for v, r in ((learned, learned_ret), (dense, true_ret))]
    return {
        "tau": kendall_tau(learned_ret, true_ret),
        "step_r": _pearson(learned, dense),
        "within_r": _pearson(*centred),
        "scale": float(learned.std()),
    }
