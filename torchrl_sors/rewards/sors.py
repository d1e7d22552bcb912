"""``reward=sors``: the preference-learned reward ensemble r_theta of SORS (Memarian, Goo et al.,
IROS 2021, Alg. 1) as a reward source: reward rounds on whole-episode pairs drawn from the one
storage, and SAC's batches relabelled with r_theta."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase
from torchrl._utils import timeit
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers import Storage
from torchrl.envs import EnvBase

from torchrl_sors.config import RewardConfig
from torchrl_sors.data.group_sampler import TrajectoryGroupSampler
from torchrl_sors.data.pair_sampler import TrajectoryPairSampler
from torchrl_sors.data.relabel_cache import RelabelCache
from torchrl_sors.data.reward_relabel import RewardRelabel
from torchrl_sors.modules.reward_ensemble import RewardEnsemble
from torchrl_sors.objectives.preference_loss import PreferenceLoss
from torchrl_sors.rewards.base import RewardSource, crossed
from torchrl_sors.rewards.diagnostics import reward_diagnostics
from torchrl_sors.rewards.reward_learner import RewardLearner

__all__ = ["SORSReward"]


class SORSReward(RewardSource):
    """``reward=sors``: the reward ensemble r_theta trained by reward rounds of the preference loss
    on whole-episode pairs (or groups) drawn from ``storage`` (Memarian, Goo et al., IROS 2021,
    Alg. 1), and the relabelling that gives SAC r_theta on its batches.

    Attributes: ``pairs`` (the pair or group sampler: the episode bookkeeping), ``pair_rb`` (a
    buffer over ``storage`` that draws with it), ``learner`` (a :class:`RewardLearner`),
    ``reward_network`` (the relabelling net; a copy of the trained one if ``rc.concurrent``),
    ``relabel`` (a :class:`RewardRelabel` of it) and ``relabel_cache`` (a :class:`RelabelCache`
    over it: each stored row's r_theta computed once per reward round, through ``relabel``).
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
        >>> reward.ready  # the agent waits for the first reward round of the trainer's schedule
        False
    """

    key = "learned_reward"

    def __init__(
        self,
        env: EnvBase,
        storage: Storage,
        rc: RewardConfig,
        *,
        seed: int = 0,
        capacity: int,
        flush_denormal: bool = True,
        observation_only: bool = False,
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
            "steps_per_episode": rc.steps_per_episode,
            # the draw of K steps; with whole episodes (None) there is none to choose
            "subset_draw": "uniform" if rc.steps_per_episode is None else rc.subset_draw,
            "common_offsets": rc.common_offsets,
        }
        if rc.group_size == 2:
            self.pairs = TrajectoryPairSampler(num_pairs=rc.num_pairs, **common)
        else:
            self.pairs = TrajectoryGroupSampler(num_groups=rc.num_pairs, group_size=rc.group_size, **common)
        self.pair_rb = TensorDictReplayBuffer(storage=storage, sampler=self.pairs, batch_size=rc.num_pairs)
        # observation_only: a state-only r(s) (the offline reward benchmark compares it with r(s, a))
        net = RewardEnsemble.from_env(
            env, preset=rc.arch.value, num_members=rc.num_members, observation_only=observation_only
        ).to(device)
        loss = PreferenceLoss(
            net,
            discount=rc.discount,
            precision=rc.precision,
            kernel=rc.kernel,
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
        self.reward_network = self.learner.reward_network  # relabels; a copy of the trained net if concurrent
        self.relabel = RewardRelabel(self.reward_network)  # fresh r_theta on every batch ...
        # ... computed once per stored row and reward round
        self.relabel_cache = RelabelCache(self.relabel, capacity)
        self.storage, self.update_every, self.kendall_episodes = storage, rc.update_every, rc.kendall_episodes

    # ---- the reward-source protocol ------------------------------------------------------------
    def write_lock(self):
        return self.pairs.lock  # a concurrent reward learner gathers pairs meanwhile

    def written(self, index: torch.Tensor) -> None:
        self.relabel_cache.invalidate(index)  # rows replaced once the storage is full

    @property
    def ready(self) -> bool:
        return self.updates > 0  # SAC starts after the first reward round (Alg. 1)

    def update(self, before: int, after: int) -> dict[str, float]:
        """A reward round every ``reward.update_every`` env steps, once pairs can be drawn.
        Concurrent: collect the round started at the last reward update (SAC then learns from it),
        start the next; only the first round is waited for at once."""
        if not (self.pairs.ready and crossed(before, after, self.update_every)):
            return {}
        metrics: dict[str, float] = {}
        if self.learner.pending:
            with timeit("reward_wait"):
                metrics.update(self._round_done(self.learner.collect()))
        self.learner.submit()
        if not self.learner.concurrent or self.updates == 0:
            with timeit("reward_wait"):
                metrics.update(self._round_done(self.learner.collect()))
        return metrics

    def _round_done(self, done: dict[str, float]) -> dict[str, float]:
        self.relabel_cache.invalidate()  # the relabelling net has new weights
        self.updates += done["steps"]
        metrics = {f"reward/{k}": done[k] for k in ("loss", "accuracy", "return_gap")}
        metrics.update(reward_diagnostics(self, self.storage, self.kendall_episodes))
        return metrics

    def sample(self, buffer: TensorDictReplayBuffer, batch_size: int) -> TensorDictBase:
        data, info = buffer.sample(batch_size=batch_size, return_info=True)
        return self.relabel_cache(data, info["index"])

    def episode_indexes(self) -> list:
        return [self.pairs]

    def counters(self) -> dict[str, float]:
        return {"counters/relabelled_rows": self.relabel_cache.computed_rows}  # this session's rows

    def close(self) -> None:
        self.learner.close()

    def step_rewards(self, steps) -> torch.Tensor:
        """r_theta of every row of ``steps`` (the relabelling net's), flat."""
        return self.reward_network.reward(self.reward_network.inputs(steps)).reshape(-1)

    def state_dict(self) -> dict:
        """The learner's, the sampler's and the cache's state (a round in flight is finished first)."""
        return {
            "reward_learner": self.learner.state_dict(),
            "pair_sampler": self.pairs.state_dict(),
            "relabel_cache": self.relabel_cache.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.pairs.load_state_dict(state["pair_sampler"])
        self.learner.load_state_dict(state["reward_learner"])
        if "pair_rng" in state and self.pairs.generator is not None:  # checkpoints of earlier versions
            self.pairs.generator.set_state(state["pair_rng"])
        if "relabel_cache" in state:  # else every row is recomputed
            self.relabel_cache.load_state_dict(state["relabel_cache"])
