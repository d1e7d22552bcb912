"""SORS's reward rounds (preference SGD steps on fresh pairs), in the caller's thread or beside it."""

from __future__ import annotations

import copy
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import torch
from tensordict import TensorDictBase
from torchrl._utils import timeit

from torchrl_sors.objectives.preference_loss import PreferenceLoss

__all__ = ["RewardLearner"]


class RewardLearner:
    """Runs reward rounds: ``steps`` SGD steps of a :class:`PreferenceLoss`, each on a fresh sample.

    A round is what SORS does every ``reward.update_every`` env steps (paper Sec. VI: 100 steps on
    10 pairs per member). With ``concurrent=False``, :meth:`submit` runs the round at once and the
    relabelling network *is* the trained one. With ``concurrent=True`` the round runs on a
    background thread (its torch ops release the GIL, so on a 2-core CPU it overlaps the SAC
    updates); the relabelling network is then a separate copy that :meth:`collect` updates when the
    round is done. The trainer collects a round at the next reward update, so SAC learns from a
    reward one round staler than in the plain schedule. Nothing else changes: same pairs, same
    number of steps, whole episodes.

    With ``concurrent=True``, ``sample`` runs on the background thread while the caller keeps
    writing to the buffer, so it must not read rows that a write replaces meanwhile. With a
    :class:`~torchrl_sors.TrajectoryPairSampler` that takes two public pieces: sample with
    ``functools.partial(sampler.sample_pairs, storage)`` (draw and gather under ``sampler.lock``)
    and write under the same lock, either ``with sampler.lock: rb.extend(data)`` or once
    ``sampler.share_lock(rb)``; give the sampler its own ``generator``, as torch's global one is
    not meant to be shared between threads. The trainer does exactly this.

    Args:
        loss (PreferenceLoss): the loss; its ``reward_network`` is the one trained.
        optimizer (torch.optim.Optimizer): over ``loss.reward_network``'s parameters.
        sample (callable): returns one batch of pairs.

    Keyword Args:
        steps (int): SGD steps per round. Defaults to 100.
        concurrent (bool): run rounds on a background thread. Defaults to False.
        flush_denormal (bool, optional): ``torch.set_flush_denormal`` for the background thread
            (the flag is per thread); ``None`` leaves the thread's default. Defaults to None.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_sors import PreferenceLoss, RewardEnsemble
        >>> net = RewardEnsemble(3)
        >>> def sample():
        ...     return TensorDict(observation=torch.randn(8, 2), action=torch.randn(8, 1),
        ...                       episode_id=torch.arange(4).repeat_interleave(2),
        ...                       pair_label=torch.ones(8), batch_size=[8])
        >>> learner = RewardLearner(PreferenceLoss(net), torch.optim.Adam(net.parameters()), sample,
        ...                         steps=5, concurrent=True)
        >>> learner.submit()
        >>> metrics = learner.collect()   # waits for the round, then copies it into learner.reward_network
        >>> sorted(metrics), metrics["steps"]
        (['accuracy', 'loss', 'return_gap', 'steps'], 5)
        >>> learner.reward_network is net
        False
        >>> learner.close()
    """

    def __init__(
        self,
        loss: PreferenceLoss,
        optimizer: torch.optim.Optimizer,
        sample: Callable[[], TensorDictBase],
        *,
        steps: int = 100,
        concurrent: bool = False,
        flush_denormal: bool | None = None,
    ):
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"RewardLearner: steps={steps!r} must be a positive integer.")
        self.loss, self.optimizer, self.sample = loss, optimizer, sample
        self.steps, self.concurrent = steps, concurrent
        self.trained_network = loss.reward_network
        #: The network that relabels SAC batches: the trained one, or its last collected copy.
        self.reward_network = copy.deepcopy(self.trained_network) if concurrent else self.trained_network
        self._flush_denormal = flush_denormal
        self._executor: ThreadPoolExecutor | None = None  # started by the first concurrent submit
        self._future: Future | None = None
        self._done: dict[str, float] | None = None  # metrics of a finished round not collected yet

    def _round(self) -> dict[str, float]:
        totals = torch.zeros(3)
        with timeit("reward_update"):
            for _ in range(self.steps):
                out = self.loss(self.sample())
                self.optimizer.zero_grad()
                out["loss_preference"].backward()
                self.optimizer.step()
                totals += torch.stack([out["loss_preference"].detach(), out["accuracy"], out["return_gap"]])
        if not all(torch.isfinite(p).all() for p in self.trained_network.parameters()):
            raise FloatingPointError("non-finite reward network parameters")
        loss, accuracy, gap = (totals / self.steps).tolist()
        return {"loss": loss, "accuracy": accuracy, "return_gap": gap, "steps": self.steps}

    def submit(self) -> None:
        """Starts a round (runs it, if not concurrent). Only one round is ever in flight."""
        self.wait()
        if self._done is not None:
            raise RuntimeError("RewardLearner: collect() the finished round before submitting another.")
        if not self.concurrent:
            self._done = self._round()
            return
        if self._executor is None:
            flush = self._flush_denormal
            self._executor = ThreadPoolExecutor(
                1,
                thread_name_prefix="sors-reward",
                initializer=None if flush is None else torch.set_flush_denormal,
                initargs=() if flush is None else (flush,),
            )
        self._future = self._executor.submit(self._round)

    def wait(self) -> None:
        """Blocks until no round is in flight; a worker's exception is raised here."""
        if self._future is not None:
            future, self._future = self._future, None
            self._done = future.result()

    @property
    def pending(self) -> bool:
        """Whether a round has been submitted and not collected yet."""
        return self._future is not None or self._done is not None

    def collect(self) -> dict[str, float] | None:
        """Waits for the submitted round, publishes its weights to :attr:`reward_network` and returns
        its mean loss, accuracy and return gap (``None`` if no round was pending)."""
        self.wait()
        done, self._done = self._done, None
        if done is not None and self.reward_network is not self.trained_network:
            with torch.no_grad():
                for published, trained in zip(self.reward_network.parameters(), self.trained_network.parameters()):
                    published.copy_(trained)
        return done

    # ---- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Waits for a round in flight, then returns the trained and relabelling nets' state."""
        self.wait()
        state = {"trained_network": self.trained_network.state_dict(), "optimizer": self.optimizer.state_dict()}
        if self.reward_network is not self.trained_network:
            state["reward_network"] = self.reward_network.state_dict()
        if self._done is not None:
            state["done"] = dict(self._done)
        return state

    def load_state_dict(self, state: dict) -> None:
        self.wait()
        trained = state["trained_network"] if "trained_network" in state else state["trained_net"]  # earlier name
        self.trained_network.load_state_dict(trained)
        self.optimizer.load_state_dict(state["optimizer"])
        self.reward_network.load_state_dict(state.get("reward_network", state.get("reward_net", trained)))
        self._done = state.get("done")

    def close(self) -> None:
        """Waits for a round in flight and stops the background thread (a later submit starts a new one)."""
        try:
            self.wait()
        finally:
            if self._executor is not None:
                self._executor.shutdown(wait=True)
                self._executor = None
