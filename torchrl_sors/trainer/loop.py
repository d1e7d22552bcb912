"""The SORS training loop (and its baselines), readable top to bottom.

One loop serves every pair of a reward source (:mod:`torchrl_sors.rewards`: SORS's learned
r_theta, RRD, IRCR, the env's delayed or dense reward) and an agent (:mod:`torchrl_sors.agents`:
SAC, TD3); the trainer calls their protocols and never asks which ones it has. The schedule
(Memarian, Goo et al., IROS 2021, Sec. VI; defaults in :mod:`torchrl_sors.config`): after
``warmup_steps``, every collected batch of ``agent.update_every`` env steps the reward source updates
on its own schedule (SORS: ``reward.steps_per_update`` SGD steps of the preference loss every
``reward.update_every`` env steps), then, once the source is ready, the agent runs a round of
``agent.updates_per_round`` updates; with SORS the agent starts after the first reward update.
"""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import torch
from torchrl._utils import timeit
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage
from torchrl.envs import ExplorationType, set_exploration_type
from tqdm import tqdm

from torchrl_sors.agents import make_agent
from torchrl_sors.config import ALGOS, TrainConfig, run_label
from torchrl_sors.envs import make_env
from torchrl_sors.envs.lean_collector import LeanCollector
from torchrl_sors.envs.lean_collector import unsupported as lean_unsupported
from torchrl_sors.rewards import REWARD_SOURCES, make_reward_source
from torchrl_sors.rewards.base import crossed
from torchrl_sors.trainer.checkpoint import (
    CheckpointError,
    env_rng_state,
    load_latest_intact,
    rng_state,
    save_checkpoint,
    set_env_rng_state,
    set_rng_state,
    to_device,
)
from torchrl_sors.trainer.loggers import close_loggers, make_loggers
from torchrl_sors.trainer.malloc import keep_freed_memory
from torchrl_sors.trainer.runtime import check_device_available, default_threads

__all__ = ["Trainer", "NonFiniteError"]

# Policy outputs and the transforms' running state: no update reads them from the buffer, and
# leaving them out makes every sample gather ~1/3 less (SAC batches and 80k-row pair batches alike).
NOT_STORED = tuple(
    (*prefix, key)
    for prefix in ((), ("next",))
    for key in ("episode_reward", "episode_dense_reward", "delayed_reward_sum", "delayed_reward_steps")
) + ("loc", "scale")


class NonFiniteError(FloatingPointError):
    """A loss, reward or parameter became non-finite; the run stops, keeping its last checkpoint."""


def _mean(values: list) -> float:
    return float(torch.tensor(values, dtype=torch.float64).mean()) if values else float("nan")


class Trainer:
    """Builds everything a run needs from a :class:`~torchrl_sors.config.TrainConfig` and trains.

    ``reward`` is the run's :class:`~torchrl_sors.rewards.RewardSource`, ``agent`` its
    :class:`~torchrl_sors.agents.Agent`; both share one storage of every collected step. Writes
    into ``run_dir``: ``logs/scalars/**.csv`` (TorchRL's CSVLogger; other loggers per
    ``logger.backends``) and ``checkpoints/``. If ``run_dir`` holds a checkpoint, training continues from it.
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path):
        check_device_available(cfg.device)
        self.cfg, self.run_dir = cfg, Path(run_dir)
        torch.set_num_threads(cfg.num_threads or default_threads(cfg))
        # Saturating tanh nets make denormal fp32 values: flushed to zero they cost nothing (this
        # thread's setting; RewardLearner sets its own). glibc keeps freed memory mapped (process-wide):
        # each reward step's multi-megabyte arrays are not page-faulted afresh. docs/speed.md: figures.
        torch.set_flush_denormal(True)
        keep_freed_memory()
        torch.manual_seed(cfg.seed)
        self.env = make_env(cfg.env, seed=cfg.seed, device=cfg.device)
        self.eval_env = make_env(cfg.env, seed=cfg.seed + 1_000_003, num_envs=1, device=cfg.device)
        # One storage for the agent's transitions and the reward learner's episodes: every step held once.
        self.storage = LazyTensorStorage(cfg.buffer_size, device=cfg.device)
        self.agent = make_agent(
            cfg, self.env, reward_key=REWARD_SOURCES[cfg.reward.source].key
        )  # before the source: RNG order
        self.reward = make_reward_source(cfg, self.env, self.storage)
        self.agent_rb = self.reward.agent_buffer(self.storage)  # the agent's batches
        self.env_steps = self.episodes = 0
        self.wall_before = 0.0  # training seconds of earlier sessions of a resumed run
        self._wall_start = time.perf_counter()
        # TorchRL's timeit is process-wide: a Hydra multirun's jobs share it, so each run starts its own
        # count; a resumed run adds the seconds its checkpoint recorded per phase.
        timeit.reset()
        self.phase_times_before: dict[str, float] = {}
        self.wandb_id = uuid.uuid4().hex[:8]
        self.stop_signal: int | None = None  # set by a signal handler: checkpoint and stop
        self._train_returns: list[tuple[float, float]] = []
        self._metrics: dict[str, float] = {}  # latest update metrics, logged every log_interval
        self._last_eval: dict[str, float] = {}
        found = load_latest_intact(self.run_dir / "checkpoints")  # a corrupt newest one falls back, warned
        self.resumed_from: Path | None = None if found is None else found[0]  # the checkpoint loaded
        if found is not None:
            self.load_state(found[1])
            if self.env_steps > cfg.total_steps:
                raise CheckpointError(
                    f"the checkpoint {found[0].name} is at env step {self.env_steps}, past total_steps="
                    f"{cfg.total_steps}; pass total_steps >= {self.env_steps} to continue the run."
                )
        self.loggers = make_loggers(
            cfg, self.run_dir, env_steps=self.env_steps, wandb_id=self.wandb_id, resumed=found is not None
        )

    @property
    def agent_updates(self) -> int:
        """The agent's updates so far (SAC's or TD3's)."""
        return self.agent.updates

    @property
    def reward_updates(self) -> int:
        """The reward source's SGD steps so far (0 for an env reward)."""
        return self.reward.updates

    # ---- the loop ------------------------------------------------------------------------------
    def train(self) -> dict[str, float]:
        cfg = self.cfg
        for index in self.reward.episode_indexes():  # a new collector restarts its trajectory ids
            index.drop_open_episodes()  # open episodes never end
        collector = self._make_collector()
        self.agent.begin_session()
        bar = tqdm(total=cfg.total_steps, initial=self.env_steps, unit="step", disable=not cfg.logger.progress)
        if self.env_steps == 0:
            self._evaluate()  # the untrained policy: where every curve starts
        try:
            for batch in collector:
                before, self.env_steps = self.env_steps, self.env_steps + batch.numel()
                with timeit("replay_extend"), self.reward.write_lock():
                    self.reward.written(self.agent_rb.extend(batch.reshape(-1).exclude(*NOT_STORED)))
                self._record_episodes(batch)
                if self.env_steps >= cfg.warmup_steps:
                    self._metrics.update(self.reward.update(before, self.env_steps))  # timed inside
                    if self.reward.ready:
                        with timeit("agent_update"):
                            self._metrics.update(self.agent.update_round(self._agent_sample))
                collector.update_policy_weights_()
                self._periodic(before)
                bar.update(batch.numel())
                if self.stop_signal is not None:
                    self.save()
                    break
        except FloatingPointError as err:
            raise NonFiniteError(f"stopped at env step {self.env_steps}: {err}") from None
        finally:
            bar.close()
            collector.shutdown()
            self.reward.close()
            close_loggers(self.loggers)
        return {**self._metrics, **self._last_eval}

    def _agent_sample(self, batch_size: int):
        """Uniformly drawn transitions with the agent's reward."""
        return self.reward.sample(self.agent_rb, batch_size)

    def _make_collector(self):
        cfg = self.cfg
        random_warmup = cfg.warmup_policy == "random" and self.env_steps < cfg.warmup_steps
        kwargs = {
            "frames_per_batch": cfg.agent.update_every,
            "total_frames": cfg.total_steps - self.env_steps,
            "init_random_frames": cfg.warmup_steps - self.env_steps if random_warmup else None,
        }
        if self._lean_collection():
            return LeanCollector(self.env, self.agent.collect_policy, **kwargs)  # Collector's batches, ~3x cheaper
        kwargs["exploration_type"] = ExplorationType.RANDOM
        # TorchRL 0.15 warns (FutureWarning) on every Collector that the env lacks an InitTracker,
        # which only recurrent policies need; False keeps the env as it is and the warning away.
        kwargs["auto_register_policy_transforms"] = False
        return Collector(self.env, self.agent.collect_policy, **kwargs)

    def _lean_collection(self) -> bool:
        """``collection=lean`` (refused with the reason where it cannot step this env) or ``auto``."""
        why = lean_unsupported(self.env)
        if self.cfg.collection == "lean" and why is not None:
            raise ValueError(f"config: collection=lean cannot collect here: {why}; use collection=auto or torchrl.")
        return self.cfg.collection != "torchrl" and why is None

    def _periodic(self, before: int) -> None:
        cfg, now = self.cfg, self.env_steps
        done = now >= cfg.total_steps
        if crossed(before, now, cfg.logger.log_interval) or done:
            with timeit("logging"):
                self._log_train()
        if crossed(before, now, cfg.eval_interval) or (done and now % cfg.eval_interval):
            with timeit("eval"):
                self._evaluate()
        if crossed(before, now, cfg.checkpoint_interval) or done:
            with timeit("checkpoint"):
                self.save()

    # ---- evaluation and logging ----------------------------------------------------------------
    def _record_episodes(self, batch) -> None:
        done = batch["next", "done"]
        true = batch["next", "episode_dense_reward"][done].tolist()
        delayed = batch["next", "episode_reward"][done].tolist()
        self._train_returns += list(zip(true, delayed))
        self.episodes += len(true)

    @torch.no_grad()
    def _evaluate(self) -> None:
        true, delayed, lengths = [], [], []
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in range(self.cfg.eval_episodes):
                td = self.eval_env.rollout(self.cfg.env.max_episode_steps, self.agent.actor, break_when_any_done=True)
                true.append(td["next", "dense_reward"].sum().item())
                delayed.append(td["next", "reward"].sum().item())
                lengths.append(td.numel())
        returns = torch.tensor(true)
        self._last_eval = {
            "eval/true_return": returns.mean().item(),
            "eval/true_return_std": returns.std(unbiased=False).item(),
            "eval/delayed_return": _mean(delayed),
            "eval/episode_length": _mean(lengths),
        }
        self._log(self._last_eval)

    def _log_train(self) -> None:
        metrics = dict(self._metrics)
        if self._train_returns:
            true, delayed = zip(*self._train_returns)
            metrics.update({"train/true_return": _mean(true), "train/delayed_return": _mean(delayed)})
            self._train_returns.clear()
        metrics.update(
            {
                "counters/agent_updates": self.agent_updates,
                "counters/reward_updates": self.reward_updates,
                "counters/episodes": self.episodes,
            }
        )
        metrics.update(self.reward.counters())
        metrics.update({f"time/{k}": v for k, v in self._phase_times().items()})
        metrics["time/wall"] = self._wall()
        self._log(metrics)

    def _wall(self) -> float:
        return self.wall_before + time.perf_counter() - self._wall_start

    def _phase_times(self) -> dict[str, float]:
        """Seconds spent per timed phase over the whole run, earlier starts of a resumed run included."""
        times = dict(self.phase_times_before)
        for phase, seconds in timeit.todict(percall=False).items():
            times[phase] = times.get(phase, 0.0) + seconds
        return times

    def _log(self, metrics: dict[str, float]) -> None:
        for logger in self.loggers:
            logger.log_metrics(metrics, step=self.env_steps)

    # ---- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        cfg = self.cfg
        state = {
            "env_steps": self.env_steps,
            "agent_updates": self.agent_updates,
            "reward_updates": self.reward_updates,
            "episodes": self.episodes,
            "run_label": run_label(cfg),
            "reward_source": cfg.reward.source.value,
            "agent": cfg.agent.name.value,
            "env_id": cfg.env.id,
            "wandb_id": self.wandb_id,
            "wall": self._wall(),
            "phase_times": self._phase_times(),
            "replay_buffer": self.agent_rb.state_dict(),
            "rng": rng_state(),
            "eval_env_rng": env_rng_state(self.eval_env),  # evaluation after a resume as without one
        }
        state.update(self.agent.checkpoint_state())
        state.update(self.reward.state_dict())
        return state

    def load_state(self, state: dict) -> None:
        cfg = self.cfg
        # checkpoints of earlier versions name only the algo (a shorthand of a source and the SAC agent)
        label = state.get("run_label", state.get("algo"))
        source, agent = ALGOS.get(label, (None, None))
        saved = (
            state.get("reward_source", getattr(source, "value", None)),
            state.get("agent", getattr(agent, "value", None)),
        )
        if (*saved, state.get("env_id")) != (cfg.reward.source.value, cfg.agent.name.value, cfg.env.id):
            raise CheckpointError(
                f"checkpoint is for reward={saved[0]} agent={saved[1]} env={state.get('env_id')} "
                f"({label}), not reward={cfg.reward.source.value} agent={cfg.agent.name.value} "
                f"env={cfg.env.id}."
            )
        self.env_steps, self.episodes, self.wandb_id = state["env_steps"], state["episodes"], state["wandb_id"]
        self.agent.updates = state.get("agent_updates", state.get("sac_updates"))  # earlier: sac_updates
        self.reward.updates = state["reward_updates"]
        self.wall_before = state.get("wall", 0.0)
        self.phase_times_before = dict(state.get("phase_times", {}))  # absent from earlier checkpoints
        self.agent.load_checkpoint_state(state)
        # Checkpoints load on the CPU; the stored transitions go back to the storage's device.
        rb_state = dict(state["replay_buffer"])
        rb_state["_storage"] = to_device(rb_state["_storage"], self.storage.device)
        self.agent_rb.load_state_dict(rb_state)
        self.reward.load_state_dict(state)
        for index in self.reward.episode_indexes():
            index.drop_open_episodes()  # the envs restart: their unfinished episodes never end
        set_rng_state(state["rng"])
        self.env.set_seed(cfg.seed + self.env_steps)
        if "eval_env_rng" in state:  # older checkpoints: the eval env starts from its seed
            set_env_rng_state(self.eval_env, state["eval_env_rng"])

    def save(self) -> Path:
        return save_checkpoint(self.run_dir / "checkpoints", self.env_steps, self.state_dict())
