"""The trainer's learned rewards over its one storage: SORS's preference-learned ensemble and RRD's
return decomposition, each built from the ``reward`` sub-config, with its diagnostics and state."""

from __future__ import annotations

import functools

import torch
from tensordict.nn import TensorDictModule
from torchrl._utils import timeit
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import Storage
from torchrl.envs import EnvBase
from torchrl.modules import MLP

from torchrl_sors.config import RewardConfig
from torchrl_sors.diagnostics import kendall_tau
from torchrl_sors.group_sampler import TrajectoryGroupSampler
from torchrl_sors.pair_sampler import TrajectoryPairSampler
from torchrl_sors.preference_loss import PreferenceLoss, episode_returns, module_step_rewards
from torchrl_sors.relabel_cache import RelabelCache
from torchrl_sors.reward_ensemble import RewardEnsemble
from torchrl_sors.reward_learner import RewardLearner
from torchrl_sors.reward_relabel import RewardRelabel
from torchrl_sors.rrd import EpisodeSubsetSampler, ReturnDecompositionLoss

__all__ = ["SORSReward", "RRDReward", "latest_episode_steps", "reward_diagnostics"]

#: What RRD's sampler adds per step (the loss reads them).
RRD_INFO = ("episode_id", "episode_return", "episode_length", "subset_size")


class SORSReward:
    """``reward=sors``: the reward ensemble r_theta trained by reward rounds of the preference loss
    on whole-episode pairs (or groups) drawn from ``storage`` (Memarian, Goo et al., IROS 2021,
    Alg. 1), and the relabelling that gives SAC r_theta on its batches.

    Attributes: ``pairs`` (the pair or group sampler: the episode bookkeeping), ``pair_rb`` (a
    buffer over ``storage`` that draws with it), ``learner`` (a :class:`RewardLearner`),
    ``reward_net`` (the relabelling net; a copy of the trained one if ``rc.concurrent``),
    ``relabel`` (a :class:`RewardRelabel` of it) and ``relabel_cache`` (a :class:`RelabelCache`
    over it with ``rc.relabel_cache``, else None: then append ``relabel`` to the agent's buffer).
    The trainer builds it; see :class:`~torchrl_sors.trainer.Trainer` for a run.

    Examples:
        >>> from torchrl.collectors import Collector
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_sors.config import EnvConfig, TrainConfig, apply_preset
        >>> from torchrl_sors.envs import make_env
        >>> cfg = apply_preset(TrainConfig(env=EnvConfig(name="hopper", id="Hopper-v5", max_episode_steps=30)))
        >>> cfg.reward.steps_per_update = 3
        >>> env = make_env(cfg.env, seed=0)
        >>> storage = LazyTensorStorage(1000)
        >>> reward = SORSReward(env, storage, cfg.reward, capacity=1000)
        >>> steps = next(iter(Collector(env, None, frames_per_batch=300, total_frames=300)))  # random actions
        >>> with reward.pairs.lock:  # the trainer's writes take the sampler's lock
        ...     _ = TensorDictReplayBuffer(storage=storage).extend(steps)
        >>> reward.pairs.ready
        True
        >>> reward.learner.submit()
        >>> done = reward.learner.collect()  # one reward round: 3 SGD steps, each on fresh pairs
        >>> done["steps"], 0.0 <= done["accuracy"] <= 1.0
        (3, True)
        >>> sorted(reward_diagnostics(reward, storage, episodes=5))
        ['reward/kendall_tau', 'reward/learned_mean', 'reward/learned_std']
    """

    def __init__(
        self,
        env: EnvBase,
        storage: Storage,
        rc: RewardConfig,
        *,
        seed: int = 0,
        capacity: int,
        flush_denormal: bool = True,
        device=None,
    ):
        # The labels order episodes by the same (discounted or not) return as the loss: Eq. (1).
        # A concurrent learner draws pairs on its own thread from its own generator (set on the
        # sampler only: `pair_rb.set_rng` would also give it to the shared storage, whose
        # generator drives the SAC buffer's RandomSampler in the main thread).
        # group_size > 2: groups of k episodes for the listwise (Plackett-Luce) loss
        common = {
            "num_members": rc.num_members if rc.per_member_pairs else None,
            "discount": rc.discount,
            "generator": torch.Generator().manual_seed(seed + 7919) if rc.concurrent else None,
        }
        if rc.group_size == 2:
            self.pairs = TrajectoryPairSampler(num_pairs=rc.num_pairs, **common)
        else:
            self.pairs = TrajectoryGroupSampler(num_groups=rc.num_pairs, group_size=rc.group_size, **common)
        self.pair_rb = TensorDictReplayBuffer(storage=storage, sampler=self.pairs, batch_size=rc.num_pairs)
        net = RewardEnsemble.from_env(env, preset=rc.arch.value, num_members=rc.num_members).to(device)
        loss = PreferenceLoss(
            net,
            discount=rc.discount,
            precision=rc.precision,
            kernel=rc.kernel,
            chunk_size=rc.chunk_size,
            group_size=rc.group_size,
        )
        decay = [p for n, p in net.named_parameters() if not n.endswith("bias")]
        no_decay = [p for n, p in net.named_parameters() if n.endswith("bias")]
        optim = torch.optim.AdamW(
            [{"params": decay, "weight_decay": rc.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=rc.lr,
            fused=True,  # one kernel for all parameters: 0.10 against 0.31 ms per step (1 thread)
        )
        # Pairs are drawn and gathered under the sampler's lock, which the trainer's writes take too:
        # safe with the background learner. Only the keys the loss reads are gathered (a pair
        # sample is up to 80,000 steps: all stored keys took ~16 ms on HalfCheetah).
        draw = self.pairs.sample_pairs if rc.group_size == 2 else self.pairs.sample_groups
        sample = functools.partial(draw, storage, keys=net.in_keys)
        self.learner = RewardLearner(
            loss, optim, sample, steps=rc.steps_per_update, concurrent=rc.concurrent, flush_denormal=flush_denormal
        )
        self.reward_net = self.learner.reward_net  # relabels; a copy of the trained net if concurrent
        self.relabel = RewardRelabel(self.reward_net)  # fresh r_theta on every batch ...
        # ... computed once per stored row and reward round
        self.relabel_cache = RelabelCache(self.relabel, capacity) if rc.relabel_cache else None

    def step_rewards(self, steps) -> torch.Tensor:
        """r_theta of every row of ``steps`` (the relabelling net's), flat."""
        return self.reward_net.reward(self.reward_net.inputs(steps)).reshape(-1)

    def state_dict(self) -> dict:
        """The learner's and the sampler's state (a round in flight is finished first)."""
        return {"reward_learner": self.learner.state_dict(), "pair_sampler": self.pairs.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.pairs.load_state_dict(state["pair_sampler"])
        self.learner.load_state_dict(state["reward_learner"])
        if "pair_rng" in state and self.pairs.generator is not None:  # checkpoints of earlier versions
            self.pairs.generator.set_state(state["pair_rng"])


class RRDReward:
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
        >>> loss = reward.update(5)  # 5 least-squares steps on step subsets of stored episodes
        >>> loss >= 0.0
        True
        >>> _ = buffer.append_transform(reward.relabel)
        >>> buffer.sample(4)["next", "learned_reward"].shape
        torch.Size([4, 1])
    """

    def __init__(self, env: EnvBase, storage: Storage, rc: RewardConfig, *, device=None):
        self.sampler = EpisodeSubsetSampler(subset_size=rc.rrd_subset_size)
        self.rb = TensorDictReplayBuffer(storage=storage, sampler=self.sampler, batch_size=rc.rrd_episodes)
        mlp = MLP(out_features=1, num_cells=list(rc.rrd_hidden_sizes), activation_class=torch.nn.ReLU, device=device)
        self.reward_net = TensorDictModule(mlp, in_keys=["observation", "action"], out_keys=["learned_reward"])
        with torch.no_grad():
            self.reward_net(env.fake_tensordict().to(device))  # initialise the lazy layers
        self.loss = ReturnDecompositionLoss(self.reward_net)
        self.optim = torch.optim.Adam(self.reward_net.parameters(), lr=rc.rrd_lr)
        self.relabel = RewardRelabel(self.reward_net)

    def update(self, steps: int) -> float:
        """``steps`` least-squares steps, each on a fresh sample; returns their mean loss."""
        keys = [*self.reward_net.in_keys, ("next", "done")]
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
        return module_step_rewards(self.reward_net, steps, (steps.numel(),), "RRD diagnostics")

    def state_dict(self) -> dict:
        return {
            "reward_net": self.reward_net.state_dict(),
            "optim": self.optim.state_dict(),
            "sampler": self.sampler.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.reward_net.load_state_dict(state["reward_net"])
        self.optim.load_state_dict(state["optim"])
        self.sampler.load_state_dict(state["sampler"])


def latest_episode_steps(reward: SORSReward | RRDReward, storage: Storage, episodes: int):
    """The steps of the ``episodes`` newest complete stored episodes, gathered under the episode
    bookkeeping's lock: ``(steps, episode_id, n)``, ``episode_id`` (0 = the oldest of the ``n``)
    on the steps' device."""
    index_of = reward.pairs if isinstance(reward, SORSReward) else reward.sampler
    with index_of.lock:
        index, episode_id, _ = index_of.latest_episodes(episodes)
        steps = storage[index]
    n = int(episode_id.max()) + 1
    return steps, episode_id.to(steps.device or "cpu"), n  # the bookkeeping is on the CPU


@torch.no_grad()
def reward_diagnostics(reward: SORSReward | RRDReward, storage: Storage, episodes: int) -> dict[str, float]:
    """Kendall tau between learned and true returns of the ``episodes`` newest complete episodes,
    and the learned reward's per-step mean and std over their steps."""
    steps, episode_id, n = latest_episode_steps(reward, storage, episodes)
    learned = reward.step_rewards(steps)
    true = steps["next", "dense_reward"].reshape(-1)
    tau = kendall_tau(episode_returns(learned, episode_id, n), episode_returns(true, episode_id, n))
    return {
        "reward/kendall_tau": tau,
        "reward/learned_mean": learned.mean().item(),
        "reward/learned_std": learned.std().item(),
    }
