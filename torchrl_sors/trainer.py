"""The SORS training loop (and its SAC baselines), readable top to bottom.

One loop serves the paper's three lines: ``algo=sors`` trains SAC on the learned reward r_theta,
``algo=sac`` on the delayed env reward, ``algo=sac_dense`` on the true dense reward. The schedule
(Memarian, Goo et al., IROS 2021, Sec. VI; defaults in :mod:`torchrl_sors.config`): after
``warmup_steps``, every ``reward.update_every`` env steps ``reward.steps_per_update`` SGD steps of
the preference loss, and every ``sac.update_every`` env steps ``sac.updates_per_round`` SAC
updates; with SORS the SAC updates start after the first reward update.
"""

from __future__ import annotations

import contextlib
import functools
import time
import uuid
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from torchrl._utils import timeit
from torchrl.collectors import AsyncCollector, Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.record.loggers import MLFlowLogger, TensorboardLogger, WandbLogger, get_logger
from tqdm import tqdm

from torchrl_sors.agent import TanhNormalSampler, make_sac
from torchrl_sors.checkpoint import (
    CheckpointError,
    env_rng_state,
    load_latest_intact,
    rng_state,
    save_checkpoint,
    set_env_rng_state,
    set_rng_state,
    to_device,
    truncate_logs,
)
from torchrl_sors.compiled_sac import METRICS, CompiledSACUpdate
from torchrl_sors.config import (
    ALGOS,
    Agent,
    RewardSource,
    TrainConfig,
    check_device_available,
    default_threads,
    run_label,
)
from torchrl_sors.envs import make_env
from torchrl_sors.heap import keep_freed_memory
from torchrl_sors.ircr import EpisodeStepSampler, GuidanceReward
from torchrl_sors.lean_collector import LeanCollector
from torchrl_sors.lean_collector import unsupported as lean_unsupported
from torchrl_sors.relabel_cache import RelabelCache
from torchrl_sors.reward_sources import RRDReward, SORSReward, reward_diagnostics
from torchrl_sors.td3_agent import TD3Agent

__all__ = ["Trainer", "NonFiniteError"]

#: What the agent learns from, per reward source (the env reward is never overwritten).
REWARD_KEY = {
    RewardSource.sors: "learned_reward",
    RewardSource.rrd: "learned_reward",
    RewardSource.ircr: "guidance_reward",
    RewardSource.delayed: "reward",
    RewardSource.dense: "dense_reward",
}
# Policy outputs and the transforms' running state: no update reads them from the buffer, and
# leaving them out makes every sample gather ~1/3 less (SAC batches and 80k-row pair batches alike).
NOT_STORED = tuple(
    (*prefix, key)
    for prefix in ((), ("next",))
    for key in ("episode_reward", "episode_dense_reward", "delayed_reward_sum", "delayed_reward_steps")
) + ("loc", "scale")


class NonFiniteError(FloatingPointError):
    """A loss, reward or parameter became non-finite; the run stops, keeping its last checkpoint."""


def _crossed(before: int, after: int, interval: int) -> bool:
    """Whether a multiple of ``interval`` lies in ``(before, after]``."""
    return after // interval > before // interval


def _mean(values: list) -> float:
    return float(torch.tensor(values, dtype=torch.float64).mean()) if values else float("nan")


class Trainer:
    """Builds everything a run needs from a :class:`~torchrl_sors.config.TrainConfig` and trains.

    Writes into ``run_dir``: ``logs/scalars/**.csv`` (TorchRL's CSVLogger), ``wandb/`` (offline
    by default) and ``checkpoints/``. If ``run_dir`` holds a checkpoint, training continues from it.
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path):
        check_device_available(cfg.device)
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.source = cfg.reward.source
        self.sors, self.rrd, self.ircr = (
            self.source == s for s in (RewardSource.sors, RewardSource.rrd, RewardSource.ircr)
        )
        torch.set_num_threads(cfg.num_threads or default_threads(cfg))
        torch.set_flush_denormal(cfg.flush_denormal)  # this thread's; RewardLearner sets its own
        if cfg.keep_freed_memory:
            keep_freed_memory()  # process-wide
        torch.manual_seed(cfg.seed)
        device = cfg.device
        self.env = make_env(cfg.env, seed=cfg.seed, device=device)
        self.eval_env = make_env(cfg.env, seed=cfg.seed + 1_000_003, num_envs=1, device=device)
        reward_key = REWARD_KEY[self.source]
        self.td3, self.sac_loss, self.sac_step = None, None, None  # sac.impl=compiled: one program per update
        self.relabel_cache: RelabelCache | None = None  # reward.relabel_cache (algo=sors)
        if cfg.agent == Agent.td3:
            self.td3 = TD3Agent(self.env, cfg.td3, cfg.sac, reward_key=reward_key, device=device)
            self.actor, self.collect_policy = self.td3.actor, self.td3.collect_policy
        else:
            self.actor, self.sac_loss, self.update_loss, self.sac_optim, self.target_update = make_sac(
                self.env, cfg.sac, reward_key=reward_key, device=device, compile=cfg.compile
            )
            # Collection writes the actor's actions without building its TanhNormal (the same numbers).
            spec = self.env.action_spec_unbatched.to(device)
            self.collect_policy = TanhNormalSampler(self.actor.module[0].module, spec.space.low, spec.space.high)
            if cfg.sac.impl == "compiled":
                self.sac_step = CompiledSACUpdate(self.update_loss, self.sac_optim, polyak=cfg.sac.polyak)
        # One storage for the agent's transitions and the reward learner's episodes: every step held once.
        self.storage = LazyTensorStorage(cfg.buffer_size, device=device)
        if self.ircr:  # the agent's batches: steps of complete episodes, rewarded by their return
            self.ircr_sampler = EpisodeStepSampler()
            self.sac_rb = TensorDictReplayBuffer(storage=self.storage, sampler=self.ircr_sampler)
            self.sac_rb.append_transform(GuidanceReward(self.ircr_sampler))
        else:
            self.sac_rb = TensorDictReplayBuffer(storage=self.storage)  # batch sizes given per sample
        if self.rrd:  # an MLP fitted by return decomposition, relabelling every agent batch
            self.rrd_reward = RRDReward(self.env, self.storage, cfg.reward, device=device)
            self.rrd_sampler, self.reward_net = self.rrd_reward.sampler, self.rrd_reward.reward_net
            self.sac_rb.append_transform(self.rrd_reward.relabel)
        if self.sors:  # the preference-learned ensemble, and SAC's batches relabelled with it
            self.sors_reward = SORSReward(
                self.env,
                self.storage,
                cfg.reward,
                seed=cfg.seed,
                capacity=cfg.buffer_size,
                flush_denormal=cfg.flush_denormal,
                device=device,
            )
            self.pairs, self.pair_rb = self.sors_reward.pairs, self.sors_reward.pair_rb
            self.reward_learner, self.reward_net = self.sors_reward.learner, self.sors_reward.reward_net
            self.relabel_cache = self.sors_reward.relabel_cache
            if self.relabel_cache is None:
                self.sac_rb.append_transform(self.sors_reward.relabel)
        self.env_steps = self.sac_updates = self.reward_updates = self.episodes = 0  # sac_updates: the agent's
        self.wall_before = 0.0  # training seconds of earlier sessions of a resumed run
        self._wall_start = time.perf_counter()
        self.wandb_id = uuid.uuid4().hex[:8]
        self.stop_signal: int | None = None  # set by a signal handler: checkpoint and stop
        self._train_returns: list[tuple[float, float]] = []
        self._metrics: dict[str, float] = {}  # latest update metrics, logged every log_interval
        self._last_eval: dict[str, float] = {}
        found = load_latest_intact(self.run_dir / "checkpoints")  # a corrupt newest one falls back, warned
        if found is not None:
            self.load_state(found[1])
            if self.env_steps > cfg.total_steps:
                raise CheckpointError(
                    f"the checkpoint {found[0].name} is at env step {self.env_steps}, past total_steps="
                    f"{cfg.total_steps}; pass total_steps >= {self.env_steps} to continue the run."
                )
        self._first_sac_update = self.sac_updates  # this session's first update compiles: timed apart
        self.loggers = self._make_loggers()

    # ---- the loop ------------------------------------------------------------------------------
    def train(self) -> dict[str, float]:
        cfg = self.cfg
        for index in self._episode_indexes():  # a new collector restarts its trajectory ids
            index.drop_open_episodes()  # open episodes never end
        collector = self._make_collector()
        self._first_sac_update = self.sac_updates
        bar = tqdm(total=cfg.total_steps, initial=self.env_steps, unit="step", disable=not cfg.logger.progress)
        if self.env_steps == 0:
            self._evaluate()  # the untrained policy: where every curve starts
        try:
            for batch in collector:
                before, self.env_steps = self.env_steps, self.env_steps + batch.numel()
                with timeit("replay_extend"), self._write_lock():
                    written = self.sac_rb.extend(batch.reshape(-1).exclude(*NOT_STORED))
                    if self.relabel_cache is not None:
                        self.relabel_cache.invalidate(written)  # rows replaced once the storage is full
                    pairs_ready = self.sors and self.pairs.ready
                self._record_episodes(batch)
                learning = self.env_steps >= cfg.warmup_steps
                if pairs_ready and learning and _crossed(before, self.env_steps, cfg.reward.update_every):
                    self._update_reward()  # timed inside: reward_update (the rounds), reward_wait
                if self.rrd and learning and self.rrd_sampler.ready:
                    self._update_rrd(diagnose=_crossed(before, self.env_steps, cfg.reward.update_every))
                if learning and self._agent_ready():
                    with timeit("sac_update"):
                        self._update_td3() if self.td3 is not None else self._update_sac()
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
            if self.sors:
                self.reward_learner.close()
            self._close_loggers()
        return {**self._metrics, **self._last_eval}

    def _make_collector(self):
        cfg = self.cfg
        random_warmup = cfg.warmup_policy == "random" and self.env_steps < cfg.warmup_steps
        kwargs = {
            "frames_per_batch": cfg.sac.update_every,
            "total_frames": cfg.total_steps - self.env_steps,
            "init_random_frames": cfg.warmup_steps - self.env_steps if random_warmup else None,
        }
        if not cfg.async_collection and self._lean_collection():
            return LeanCollector(self.env, self.collect_policy, **kwargs)  # Collector's batches, ~3x cheaper
        kwargs["exploration_type"] = ExplorationType.RANDOM
        # TorchRL 0.15 warns (FutureWarning) on every Collector that the env lacks an InitTracker,
        # which only recurrent policies need; False keeps the env as it is and the warning away.
        kwargs["auto_register_policy_transforms"] = False
        if not cfg.async_collection:
            return Collector(self.env, self.collect_policy, **kwargs)
        # The env steps in a worker process (another core) while the updates run here, so each
        # batch comes from a policy up to one round of updates older than in the plain loop.
        seed = cfg.seed + self.env_steps
        collector = AsyncCollector(functools.partial(_worker_env, cfg.env, seed), self.collect_policy, **kwargs)
        collector.set_seed(seed)
        if self.sac_step is not None:
            self.sac_step.bind()  # TorchRL may have moved the policy's parameters to shared memory
        return collector

    def _episode_indexes(self) -> list:
        """The episode bookkeepings over the storage (pair sampler, RRD's or IRCR's sampler)."""
        names = ("pairs", "rrd_sampler", "ircr_sampler")
        return [getattr(self, n) for n in names if getattr(self, n, None) is not None]

    def _agent_ready(self) -> bool:
        """A learned reward must exist (one reward update), IRCR's a complete episode."""
        if self.sors or self.rrd:
            return self.reward_updates > 0
        return self.ircr_sampler.ready if self.ircr else True

    def _lean_collection(self) -> bool:
        """``collection=lean`` (refused with the reason where it cannot step this env) or ``auto``."""
        why = lean_unsupported(self.env)
        if self.cfg.collection == "lean" and why is not None:
            raise ValueError(f"config: collection=lean cannot collect here: {why}; use collection=auto or torchrl.")
        return self.cfg.collection != "torchrl" and why is None

    def _periodic(self, before: int) -> None:
        cfg, now = self.cfg, self.env_steps
        done = now >= cfg.total_steps
        if _crossed(before, now, cfg.logger.log_interval) or done:
            with timeit("logging"):
                self._log_train()
        if _crossed(before, now, cfg.eval_interval) or (done and now % cfg.eval_interval):
            with timeit("eval"):
                self._evaluate()
        if _crossed(before, now, cfg.checkpoint_interval) or done:
            with timeit("checkpoint"):
                self.save()

    # ---- updates -------------------------------------------------------------------------------
    def _update_rrd(self, *, diagnose: bool) -> None:
        """One round of RRD least-squares steps (as many as the agent's updates), before the agent's."""
        steps = self.cfg.sac.updates_per_round
        self._metrics["reward/loss_rrd"] = self.rrd_reward.update(steps)
        self.reward_updates += steps
        if diagnose or self.reward_updates == steps:
            self._check_finite("RRD reward parameters", self.reward_net.parameters())
            self._metrics.update(self._reward_diagnostics())

    def _update_td3(self) -> None:
        """agent=td3: a round of TD3 updates on freshly sampled (and relabelled) batches."""
        values: dict[str, list] = {}
        for _ in range(self.cfg.sac.updates_per_round):
            with timeit("sac_sample"):
                batch = self._agent_batch(self.cfg.sac.batch_size)
            for key, value in self.td3.update(batch).items():
                values.setdefault(key, []).append(value)
            self.sac_updates += 1
        self._check_finite("TD3 parameters", self.td3.parameters())
        self._metrics.update({f"td3/{k}": torch.stack(v).mean().item() for k, v in values.items()})

    def _write_lock(self):
        """The pair sampler's lock (a concurrent reward learner gathers pairs meanwhile), if any."""
        return self.pairs.lock if self.sors else contextlib.nullcontext()

    def _update_reward(self) -> None:
        """One reward round. Concurrent: collect the round started at the last reward update (SAC
        then learns from it), start the next; only the first round is waited for at once."""
        learner = self.reward_learner
        if learner.pending:
            with timeit("reward_wait"):
                self._reward_round_done(learner.collect())
        learner.submit()
        if not learner.concurrent or self.reward_updates == 0:
            with timeit("reward_wait"):
                self._reward_round_done(learner.collect())

    def _reward_round_done(self, done: dict[str, float]) -> None:
        if self.relabel_cache is not None:
            self.relabel_cache.invalidate()  # the relabelling net has new weights
        self.reward_updates += done["steps"]
        self._metrics.update({f"reward/{k}": done[k] for k in ("loss", "accuracy", "return_gap")})
        self._metrics.update(self._reward_diagnostics())

    def _reward_diagnostics(self) -> dict[str, float]:
        """Kendall tau between learned and true returns of recent episodes, and the reward's scale."""
        reward = self.sors_reward if self.sors else self.rrd_reward
        return reward_diagnostics(reward, self.storage, self.cfg.reward.kendall_episodes)

    def _update_sac(self) -> None:
        if self.sac_step is not None:
            return self._update_sac_compiled()
        names = METRICS
        totals = torch.zeros(len(names))
        for _ in range(self.cfg.sac.updates_per_round):
            with timeit("sac_sample"):
                batch = self._agent_batch(self.cfg.sac.batch_size)
            # with compile=true, this session's first update compiles forward and backward: timed apart
            first_compiled = self.cfg.compile and self.sac_updates == self._first_sac_update
            with timeit("compile") if first_compiled else contextlib.nullcontext():
                out = self.update_loss(batch)
                loss = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"non-finite SAC loss { ({k: out[k].item() for k in names[:3]}) }")
                self.sac_optim.zero_grad()
                loss.backward()
            self.sac_optim.step()
            self.target_update.step()
            totals += torch.stack([out[k].detach().float().reshape(()) for k in names])
            self.sac_updates += 1
        self._check_finite("SAC parameters", self.sac_loss.parameters())
        self._metrics.update({f"sac/{k}": v for k, v in zip(names, (totals / self.cfg.sac.updates_per_round).tolist())})

    def _sample_round(self, rounds: int) -> tuple[torch.Tensor, ...]:
        """A round's batches from one draw of ``rounds * batch_size`` transitions (as SBX does):
        the same uniform sampling with replacement as ``rounds`` draws, one gather instead of
        ``rounds``; relabelled at once under ``algo=sors`` (the reward does not change in a round).
        Returns ``(obs, action, next_obs, reward, not_terminated)``, each ``[rounds, batch, ...]``."""
        size = self.cfg.sac.batch_size
        data = self._agent_batch(rounds * size).reshape(rounds, size)
        return self.update_loss.batch_tensors(data)

    def _agent_batch(self, batch_size: int) -> TensorDictBase:
        """Uniformly drawn transitions with the agent's reward (the buffer's transforms, or the cache)."""
        if self.relabel_cache is None:
            return self.sac_rb.sample(batch_size=batch_size)
        data, info = self.sac_rb.sample(batch_size=batch_size, return_info=True)
        return self.relabel_cache(data, info["index"])

    def _update_sac_compiled(self) -> None:
        """``sac.impl=compiled``: a round of whole compiled updates, checked for finite losses once."""
        rounds = self.cfg.sac.updates_per_round
        with timeit("sac_sample"):
            batches = self._sample_round(rounds)
        totals = torch.zeros(len(METRICS))
        for i in range(rounds):
            first = self.sac_updates == self._first_sac_update  # compiles (or loads the compiled program)
            with timeit("compile") if first else contextlib.nullcontext():
                totals += self.sac_step(*(t[i] for t in batches))
            self.sac_updates += 1
        mean = totals / rounds
        if not torch.isfinite(mean[:3]).all():  # a non-finite loss anywhere in the round
            raise FloatingPointError(f"non-finite SAC loss {dict(zip(METRICS[:3], mean[:3].tolist()))}")
        self._check_finite("SAC parameters", self.sac_loss.parameters())
        self._metrics.update({f"sac/{k}": v for k, v in zip(METRICS, mean.tolist())})

    @staticmethod
    def _check_finite(what: str, params) -> None:
        if not all(torch.isfinite(p).all() for p in params):
            raise FloatingPointError(f"non-finite {what}")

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
                td = self.eval_env.rollout(self.cfg.env.max_episode_steps, self.actor, break_when_any_done=True)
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
                "counters/sac_updates": self.sac_updates,
                "counters/reward_updates": self.reward_updates,
                "counters/episodes": self.episodes,
            }
        )
        if self.relabel_cache is not None:  # this session's rows computed by the cache (against sac_updates x batch)
            metrics["counters/relabelled_rows"] = self.relabel_cache.computed_rows
        metrics.update({f"time/{k}": v for k, v in timeit.todict(percall=False).items()})
        metrics["time/wall"] = self._wall()
        self._log(metrics)

    def _wall(self) -> float:
        return self.wall_before + time.perf_counter() - self._wall_start

    def _log(self, metrics: dict[str, float]) -> None:
        for logger in self.loggers:
            logger.log_metrics(metrics, step=self.env_steps)

    def _make_loggers(self) -> list:
        """TorchRL's loggers named by ``logger.backends`` (csv always), all appending to this run's
        directory; a resumed run drops (CSV) or hides (TensorBoard) what was logged after its checkpoint."""
        truncate_logs(self.run_dir / "logs" / "scalars", self.env_steps)  # resumed: drop rows after it
        cfg, run_dir = self.cfg.logger, str(self.run_dir)
        loggers = []
        for backend in cfg.active_backends:
            if backend == "csv":  # RUN_DIR/logs/scalars/<group>/<name>.csv, appended to on resume
                loggers.append(get_logger("csv", run_dir, "logs"))
            elif backend == "wandb":  # resumes its run by id (kept in the checkpoint)
                wandb_kwargs = {
                    "offline": cfg.wandb == "offline",
                    "id": self.wandb_id,
                    "project": cfg.project,
                    "log_env_packages": False,
                    "config": OmegaConf.to_container(OmegaConf.structured(self.cfg), resolve=True),
                }
                loggers.append(get_logger("wandb", run_dir, self.run_dir.name, wandb_kwargs=wandb_kwargs))
            elif backend == "tensorboard":  # RUN_DIR/tensorboard/: one event file per session
                logger = get_logger("tensorboard", run_dir, "tensorboard")
                if self.env_steps:  # resumed: what SummaryWriter(purge_step=...) writes, which
                    # TorchRL's logger does not pass: a session start after the checkpoint step,
                    # from which TensorBoard's readers drop the events of earlier sessions
                    from tensorboard.compat.proto.event_pb2 import Event, SessionLog

                    start = SessionLog(status=SessionLog.START)
                    logger.experiment.file_writer.add_event(Event(step=self.env_steps + 1, session_log=start))
                loggers.append(logger)
            elif backend == "mlflow":
                # Built directly, not through get_logger: get_logger points MLflow at a file store,
                # which MLflow >= 3.10 no longer supports (TorchRL's MLFlowLogger docs); a SQLite
                # store in the run directory works offline. A resumed run starts a new MLflow run
                # in the same experiment.
                db = self.run_dir.resolve() / "mlflow.db"
                artifacts = (self.run_dir.resolve() / "mlflow_artifacts").as_uri()
                loggers.append(MLFlowLogger(cfg.project, f"sqlite:///{db}", artifact_location=artifacts))
        return loggers

    def _close_loggers(self) -> None:
        for logger in self.loggers:
            if isinstance(logger, WandbLogger):
                logger.experiment.finish()
            elif isinstance(logger, TensorboardLogger):
                logger.experiment.close()  # flushes the event file
            elif isinstance(logger, MLFlowLogger):
                import mlflow

                mlflow.end_run()

    # ---- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {
            "env_steps": self.env_steps,
            "sac_updates": self.sac_updates,
            "reward_updates": self.reward_updates,
            "episodes": self.episodes,
            "algo": run_label(self.cfg),
            "reward_source": self.source.value,
            "agent": self.cfg.agent.value,
            "env_id": self.cfg.env.id,
            "wandb_id": self.wandb_id,
            "wall": self._wall(),
            "replay_buffer": self.sac_rb.state_dict(),
            "rng": rng_state(),
            "eval_env_rng": env_rng_state(self.eval_env),  # evaluation after a resume as without one
        }
        if self.td3 is not None:
            state["td3"] = self.td3.state_dict()
        else:
            state.update(sac_loss=self.sac_loss.state_dict(), sac_optim=self.sac_optim.state_dict())
        if self.rrd:
            state["rrd"] = self.rrd_reward.state_dict()
        if self.sors:  # reward_learner, pair_sampler (with its generator's state)
            state.update(self.sors_reward.state_dict())
        if self.relabel_cache is not None:
            state["relabel_cache"] = self.relabel_cache.state_dict()
        return state

    def load_state(self, state: dict) -> None:
        # checkpoints of earlier versions name only the algo (a shorthand of a source and the SAC agent)
        source, agent = ALGOS.get(state.get("algo"), (None, None))
        saved = (
            state.get("reward_source", getattr(source, "value", None)),
            state.get("agent", getattr(agent, "value", None)),
        )
        if (*saved, state.get("env_id")) != (self.source.value, self.cfg.agent.value, self.cfg.env.id):
            raise CheckpointError(
                f"checkpoint is for reward={saved[0]} agent={saved[1]} env={state.get('env_id')} "
                f"(algo={state.get('algo')}), not reward={self.source.value} agent={self.cfg.agent.value} "
                f"env={self.cfg.env.id}."
            )
        self.env_steps, self.sac_updates = state["env_steps"], state["sac_updates"]
        self.reward_updates, self.episodes, self.wandb_id = (
            state["reward_updates"],
            state["episodes"],
            state["wandb_id"],
        )
        self.wall_before = state.get("wall", 0.0)
        if self.td3 is not None:
            self.td3.load_state_dict(state["td3"])
        else:
            self.sac_loss.load_state_dict(state["sac_loss"])
            self.sac_optim.load_state_dict(state["sac_optim"])
        if self.sac_step is not None:
            self.sac_step.bind()  # the optimiser's state tensors were replaced
        # Checkpoints load on the CPU; the stored transitions go back to the storage's device.
        rb_state = dict(state["replay_buffer"])
        rb_state["_storage"] = to_device(rb_state["_storage"], self.storage.device)
        self.sac_rb.load_state_dict(rb_state)
        if self.sors:
            self.sors_reward.load_state_dict(state)
        if self.relabel_cache is not None and "relabel_cache" in state:  # else every row is recomputed
            self.relabel_cache.load_state_dict(state["relabel_cache"])
        if self.rrd:
            self.rrd_reward.load_state_dict(state["rrd"])
        for index in self._episode_indexes():
            index.drop_open_episodes()  # the envs restart: their unfinished episodes never end
        set_rng_state(state["rng"])
        self.env.set_seed(self.cfg.seed + self.env_steps)
        if "eval_env_rng" in state:  # older checkpoints: the eval env starts from its seed
            set_env_rng_state(self.eval_env, state["eval_env_rng"])

    def save(self) -> Path:
        return save_checkpoint(self.run_dir / "checkpoints", self.env_steps, self.state_dict())


def _worker_env(cfg, seed: int):
    """The training env in an asynchronous collector's worker process, on one thread."""
    torch.set_num_threads(1)
    return make_env(cfg, seed=seed)
