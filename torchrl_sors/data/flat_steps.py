"""The replay-buffer transform that writes flat, checked steps into an episode storage."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from torchrl_sors.data._episode_layout import _group_steps, _layout_problem, _no_start_message, _run_ids

__all__ = ["FlatSteps"]


class FlatSteps(Transform):
    """Replay-buffer transform: what a buffer writes into an episode storage, flattened and checked before it is stored.

    The episode samplers (:class:`~torchrl_sors.EpisodeIndex` and its subclasses, e.g.
    :class:`~torchrl_sors.TrajectoryPairSampler`) share the storage of the buffer that is written
    (the SAC buffer) and need it to hold flat steps. TorchRL tells a buffer's sampler about a write
    only after the storage holds it (the writer writes, then calls ``mark_update`` on every buffer
    of the storage), so a sampler can refuse a write but not undo it; the inverse transforms of the
    buffer that is extended are the step TorchRL runs before the write. Give this transform to that
    buffer (``transform=FlatSteps()`` or ``rb.append_transform(FlatSteps())``):

    - a batch with several batch dims, e.g. the ``[num_envs, T]`` rollouts that
      ``Collector(batched_env, ..., replay_buffer=rb)`` extends the buffer with, is written flat:
      env after env, each env's steps in time order (as TorchRL's ``FlattenTensorDict`` does); the
      collector's trajectory ids keep each env's episodes apart. One step (batch ``[]``, ``rb.add``)
      is written as it is; flat steps without trajectory ids (``rb.extend(env.rollout(...))``) are
      taken as the samplers take them (episodes from the done flags, see
      :class:`~torchrl_sors.EpisodeIndex`), and need a start entry unless ``start_key=None``;
    - the steps are checked as an :class:`~torchrl_sors.EpisodeIndex` checks them (the trajectory id, done and
      reward entries present; within the write no trajectory id starts a new episode after its
      first step or goes on after its end): a refused write raises before anything is stored.

    A refused write's steps are never stored: an episode they belonged to is never sampled when the
    index can see the gap (an integer ``start_key`` such as ``StepCounter``'s ``"step_count"``);
    without a start entry, call ``drop_open_episodes()`` on the samplers after catching a refusal.
    A batched env's per-step ``rb.add`` (a collector's ``extend_buffer=False``) cannot be flattened
    here (TorchRL writes an ``add`` as one item); the sampler refuses it after the write. Sampling
    (forward) is the identity.

    Keyword Args:
        traj_key / done_key / reward_key / start_key (NestedKey): as in :class:`~torchrl_sors.EpisodeIndex`;
            ``start_key`` is checked only when the written data holds it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_sors.data.episode_index import EpisodeIndex
        >>> storage = LazyTensorStorage(100)
        >>> sac_rb = TensorDictReplayBuffer(storage=storage, transform=FlatSteps(), batch_size=4)
        >>> index = EpisodeIndex()
        >>> _ = TensorDictReplayBuffer(storage=storage, sampler=index)
        >>> rollout = TensorDict(  # 2 envs x 3 steps; env 1 ends an episode on its last step
        ...     {"collector": {"traj_ids": torch.tensor([[0, 0, 0], [1, 1, 1]])},
        ...      "next": {"reward": torch.ones(2, 3, 1),
        ...               "done": torch.tensor([[False, False, False], [False, False, True]])[..., None]}},
        ...     batch_size=[2, 3])
        >>> _ = sac_rb.extend(rollout)
        >>> len(storage), index.num_episodes
        (6, 1)
        >>> bad = rollout.clone()
        >>> bad["next", "done"][0, 0] = True  # trajectory 0 goes on after its end
        >>> sac_rb.extend(bad)
        Traceback (most recent call last):
        ...
        ValueError: FlatSteps: trajectory id 0 has a step after its episode's end in one write; ...
        >>> len(storage)  # nothing was written
        6
    """

    def __init__(
        self,
        *,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        reward_key: NestedKey = ("next", "reward"),
        start_key: NestedKey | None = "step_count",
    ):
        super().__init__(in_keys=[], out_keys=[])
        self.traj_key, self.done_key, self.reward_key, self.start_key = traj_key, done_key, reward_key, start_key

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase):
            raise RuntimeError(
                "FlatSteps is a replay-buffer transform (rb.append_transform(...)), not an env transform."
            )
        super().set_container(container)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # sampling: the identity

    _call = forward

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        steps = tensordict.reshape(-1) if tensordict.ndim > 1 else tensordict
        n = steps.numel()
        required = [self.traj_key, self.done_key, self.reward_key]
        missing = [key for key in required if steps.get(key, None) is None]
        if missing and (missing != [self.traj_key] or tensordict.ndim > 1):
            raise KeyError(
                f"FlatSteps: the written data lacks {', '.join(map(str, missing))}, which the episode samplers "
                "read. Trajectory ids come from a Collector (track_traj_ids=True, the default); without them, "
                "only flat writes of one env's consecutive steps (rb.extend(env.rollout(...)) of an unbatched "
                "env) can be tracked, from the done flags: a [num_envs, T] write needs them to keep the envs' "
                f"episodes apart. Entries present: {', '.join(sorted(map(str, steps.keys(True, True))))}."
            )
        start = None if self.start_key is None else steps.get(self.start_key, None)
        if start is not None:
            start = start.reshape(n, -1)[:, 0]
            start = start if start.dtype == torch.bool else start == 0
        done = steps.get(self.done_key).reshape(n, -1).any(-1)
        if missing:  # flat steps without trajectory ids: the samplers number them from the done flags
            if start is None and self.start_key is not None:
                raise ValueError(_no_start_message("FlatSteps", self.traj_key, self.start_key))
            traj = _run_ids(done, start)
        else:
            traj = steps.get(self.traj_key).reshape(n)
        problem = _layout_problem("FlatSteps", _group_steps(traj), done, start)
        if problem is not None:
            raise ValueError(problem)
        return steps
