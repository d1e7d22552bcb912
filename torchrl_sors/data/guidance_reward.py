"""IRCR's guidance reward: every step credited with its episode's normalised return.

Gangwani, Zhou, Peng: "Learning Guidance Rewards with Trajectory-space Smoothing", NeurIPS 2020.
Iterative Relative Credit Refinement (IRCR) trains an off-policy agent (SAC) on a *guidance
reward*: each transition of a trajectory gets that trajectory's return, min-max normalised over
the trajectories in the replay buffer (the paper's Alg. 2, line 18), a smoothed surrogate of a
sparse or delayed env reward. The authors' code also keeps a min-heap buffer of the best
trajectories and credits each transition with its trajectory's *per-step mean* reward; this module
implements the paper's return on the one shared storage.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.replay_buffers import Storage
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from torchrl_sors.data.episode_index import EpisodeIndex

__all__ = ["TrajectoryStepSampler", "GuidanceReward"]


class TrajectoryStepSampler(EpisodeIndex):
    """Draws steps uniformly among the steps of the stored complete episodes, each with its episode's return.

    The sampler of the SAC buffer under IRCR (Gangwani, Zhou, Peng, NeurIPS 2020): a step is
    drawn uniformly, with replacement, among all steps of the complete, intact episodes in the
    storage (the bookkeeping of :class:`~torchrl_sors.EpisodeIndex`: an open episode, or one that
    lost a step to the circular overwrite, is never drawn), so every drawn step has an episode
    return. Besides every stored entry, the sample holds per step:

    - ``"episode_return"`` (float32, ``[B]``): the sparse return ``sum_t discount**t r_t`` of
      ``reward_key`` over the step's episode.

    :class:`GuidanceReward` turns it into the guidance reward. Steps of episodes still open are
    not drawn until their episode ends (the paper also stores whole trajectories).

    Keyword Args:
        discount (float): discount of the episode return; the paper's return is undiscounted.
            Defaults to 1.0.
        generator (torch.Generator, optional): the generator of the draws; ``None`` uses the
            buffer's, else torch's global one. Kept in :meth:`state_dict`. Defaults to ``None``.
        traj_key / done_key / reward_key / start_key (NestedKey): the bookkeeping entries, as in
            :class:`~torchrl_sors.EpisodeIndex`.

    Raises:
        RuntimeError: on :meth:`sample` while no complete episode is stored; see :attr:`ready`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> sampler = TrajectoryStepSampler()
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler, batch_size=8)
        >>> steps = TensorDict(  # episodes of 1 and 3 steps (returns 1.0 and 3.0), then an open one
        ...     {"collector": {"traj_ids": torch.tensor([0, 1, 1, 1, 2])},
        ...      "next": {"reward": torch.tensor([[1.0], [1.0], [1.0], [1.0], [9.0]]),
        ...               "done": torch.tensor([[True], [False], [False], [True], [False]])}},
        ...     batch_size=[5])
        >>> _ = rb.extend(steps)
        >>> batch = rb.sample()
        >>> batch["episode_return"].shape, set(batch["episode_return"].tolist()) <= {1.0, 3.0}
        (torch.Size([8]), True)
        >>> bool((batch["index"] < 4).all())   # the open episode's step (row 4) is never drawn
        True
    """

    _file_name = "episode_step_sampler.pt"

    def sample(self, storage: Storage, batch_size: int):
        with self.lock:
            lengths, returns = self.complete_episodes()
            if lengths.numel() == 0:
                raise RuntimeError(
                    f"{type(self).__name__}: no complete episode is stored; steps are drawn only from "
                    "complete episodes. Check `sampler.ready` before sampling."
                )
            ends = lengths.cumsum(0)
            gen = self._draw_generator()
            u = torch.randint(int(ends[-1]), (batch_size,), generator=gen, device=gen.device if gen else "cpu").cpu()
            episodes = torch.searchsorted(ends, u, right=True)  # the episode holding flat step u
            index = self.step_rows(episodes, u - (ends - lengths)[episodes])
        info = {"episode_return": returns[episodes].float()}
        return index, self._sample_info(info, storage)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(discount={self.discount}, episodes={self.num_episodes}, open={len(self._open)})"


class GuidanceReward(Transform):
    """Replay-buffer transform: IRCR's guidance reward of each sampled step.

    The guidance reward of a step (Gangwani, Zhou, Peng, NeurIPS 2020, Alg. 2, line 18) is the
    return ``R`` of its episode, min-max normalised over the returns of all complete episodes the
    sampler holds: ``(R - R_min) / (R_max - R_min)``, in ``[0, 1]``. When every stored episode has
    the same return (``R_max == R_min``, e.g. a single episode), no episode is better than another
    and the guidance reward is 0 for all steps (the limit of ``(R - R_min) / (R_max - R_min + eps)``).
    The range is read when the batch is transformed; should a write on another thread change it
    in between, the value is clipped to ``[0, 1]``.

    Appended to the buffer whose sampler is ``sampler`` (an :class:`TrajectoryStepSampler`, which
    writes ``"episode_return"``), it writes ``[B, 1]`` float32 under ``out_key``; the env reward is
    never overwritten. SAC reads it with ``SACLoss.set_keys(reward="guidance_reward")``. The sampler
    is held by reference.

    Args:
        sampler (EpisodeIndex): the sampler of the buffer (its complete episodes give the range).

    Keyword Args:
        return_key (NestedKey): the sampled step's episode return. Defaults to ``"episode_return"``.
        out_key (NestedKey): where the guidance reward goes. Defaults to ``("next", "guidance_reward")``.
        check_finite (bool): raise ``FloatingPointError`` on a non-finite return. Defaults to True.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> sampler = TrajectoryStepSampler()
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler, batch_size=6)
        >>> rb.append_transform(GuidanceReward(sampler))  # doctest: +ELLIPSIS
        TensorDictReplayBuffer(...)
        >>> steps = TensorDict(  # three one-step episodes with returns 1, 2 and 5
        ...     {"collector": {"traj_ids": torch.tensor([0, 1, 2])},
        ...      "next": {"reward": torch.tensor([[1.0], [2.0], [5.0]]), "done": torch.ones(3, 1, dtype=torch.bool)}},
        ...     batch_size=[3])
        >>> _ = rb.extend(steps)
        >>> batch = rb.sample()
        >>> expected = {1.0: 0.0, 2.0: 0.25, 5.0: 1.0}
        >>> all(expected[r] == g for r, g in zip(batch["episode_return"].tolist(),
        ...                                      batch["next", "guidance_reward"].squeeze(-1).tolist()))
        True
    """

    def __init__(
        self,
        sampler: EpisodeIndex,
        *,
        return_key: NestedKey = "episode_return",
        out_key: NestedKey = ("next", "guidance_reward"),
        check_finite: bool = True,
    ):
        if not isinstance(sampler, EpisodeIndex):
            raise TypeError(
                f"GuidanceReward: sampler={type(sampler).__name__} must be an EpisodeIndex (e.g. the "
                "TrajectoryStepSampler of the buffer) to know the stored episodes' returns."
            )
        if unravel_key(out_key) in (("next", "reward"), "reward"):
            raise ValueError(
                f"GuidanceReward: out_key={out_key!r} would overwrite the env reward; write the guidance "
                "reward under its own key (the default is ('next', 'guidance_reward'))."
            )
        super().__init__(in_keys=[return_key], out_keys=[out_key])
        self.sampler = sampler
        self.check_finite = check_finite

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase):
            raise RuntimeError(
                "GuidanceReward is a replay-buffer transform (rb.append_transform(...)); in an env a "
                "step's episode return is not known yet."
            )
        super().set_container(container)

    def return_range(self) -> tuple[float, float]:
        """``(R_min, R_max)`` over the sampler's complete episodes (float32-rounded, like the sampled returns)."""
        returns = self.sampler.complete_episodes().returns.float()
        if returns.numel() == 0:
            raise RuntimeError("GuidanceReward: the sampler holds no complete episode; check `sampler.ready`.")
        return float(returns.min()), float(returns.max())

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.in_keys[0]
        ret = tensordict.get(key, None)
        if ret is None:
            raise KeyError(
                f"GuidanceReward: the batch has no {key!r} entry (each step's episode return). "
                "TrajectoryStepSampler writes it; set return_key= if yours is named otherwise."
            )
        low, high = self.return_range()
        if self.check_finite and not (torch.isfinite(ret).all() and abs(low) + abs(high) < float("inf")):
            raise FloatingPointError(
                f"GuidanceReward: non-finite episode return (sampled {ret.flatten()[:5].tolist()}..., "
                f"stored range [{low}, {high}])."
            )
        ret = ret.to(torch.float64)
        # equal returns (R_max == R_min): no episode is better than another, 0 for all
        guidance = ((ret - low) / (high - low)).clamp(0.0, 1.0) if high > low else torch.zeros_like(ret)
        tensordict.set(self.out_keys[0], guidance.float().reshape(*tensordict.batch_size, 1))
        return tensordict

    def _step(self, tensordict, next_tensordict):
        raise RuntimeError("GuidanceReward is a replay-buffer transform and cannot be used in an env.")

    def _reset(self, tensordict, tensordict_reset):
        raise RuntimeError("GuidanceReward is a replay-buffer transform and cannot be used in an env.")
