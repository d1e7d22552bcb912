"""FlatSteps: what it refuses before anything is stored."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sors import TrajectoryPairSampler
from torchrl_sors.data.flat_steps import FlatSteps


def _steps(traj, counts, done, *, start_key="step_count"):
    """Flat steps: trajectory ids, a start entry (a step counter, or a boolean first-step flag), done flags."""
    n = len(traj)
    counts = torch.tensor(counts)[:, None]
    return TensorDict(
        {
            "observation": torch.arange(n, dtype=torch.float32)[:, None],
            start_key: counts if start_key == "step_count" else counts == 0,
            "collector": {"traj_ids": torch.tensor(traj)},
            "next": {"reward": torch.ones(n, 1), "done": torch.tensor(done)[:, None]},
        },
        batch_size=[n],
    )


def _guarded(start_key="step_count"):
    storage = LazyTensorStorage(100)
    sac_rb = TensorDictReplayBuffer(storage=storage, transform=FlatSteps(start_key=start_key), batch_size=4)
    sampler = TrajectoryPairSampler(num_pairs=2, start_key=start_key)
    pair_rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=2)
    return storage, sac_rb, sampler, pair_rb


# Trajectory 7 starts a second episode at its 4th step with no done before it: only the late-start
# check can refuse it (its only done is on its last step, so no step follows an episode end).
LATE_START = dict(traj=[7, 7, 7, 7, 7], counts=[0, 1, 2, 0, 1], done=[False, False, False, False, True])


@pytest.mark.parametrize("start_key", ["step_count", "is_init"])
def test_a_late_episode_start_is_refused_before_anything_is_stored(start_key):
    """Issue 35, item 9: the refusal itself (type, storage untouched, nothing tracked), not its wording."""
    storage, sac_rb, sampler, pair_rb = _guarded(start_key)
    with pytest.raises(ValueError):  # as the storage's first write
        sac_rb.extend(_steps(**LATE_START, start_key=start_key))
    assert len(storage) == 0 and not storage.initialized
    good = torch.cat(
        [
            _steps([0, 0, 0], [0, 1, 2], [False, False, True], start_key=start_key),
            _steps([1, 1], [0, 1], [False, True], start_key=start_key),
        ]
    )
    sac_rb.extend(good)
    before = storage[: len(storage)].clone()
    assert len(storage) == 5 and sampler.num_episodes == 2
    with pytest.raises(ValueError):  # after a write
        sac_rb.extend(_steps(**LATE_START, start_key=start_key))
    assert len(storage) == 5, "a refused write stores nothing"
    assert (storage[:5] == before).all()
    assert sampler.num_episodes == 2 and not sampler._open, "and the samplers see nothing of it"
    # a [num_envs, T] write where env 1 restarts its trajectory late: refused as a whole
    rollout = torch.stack(
        [
            _steps([2, 2, 2], [0, 1, 2], [False, False, True], start_key=start_key),
            _steps([3, 3, 3], [0, 0, 1], [False, False, True], start_key=start_key),
        ]
    )
    with pytest.raises(ValueError):
        sac_rb.extend(rollout)
    assert len(storage) == 5 and sampler.num_episodes == 2
    sac_rb.extend(rollout[:1])  # env 0's steps alone are a whole episode
    assert len(storage) == 8 and sampler.num_episodes == 3


def test_flat_steps_without_trajectory_ids_are_tracked_from_the_done_flags():
    """rb.extend(env.rollout(...)) of one env (no collector, so no trajectory ids) through FlatSteps."""
    storage, sac_rb, sampler, pair_rb = _guarded()
    no_ids = ("collector", "traj_ids")
    steps = _steps([0] * 9, [0, 1, 0, 1, 2, 0, 1, 0, 1], [False, True, False, False, True] + [False] * 4)
    sac_rb.extend(steps.exclude(no_ids))  # 2 whole episodes; a 2-step one cut short (no done); an open one
    sac_rb.extend(_steps([0, 0], [2, 3], [False, True]).exclude(no_ids))  # the open one goes on and ends
    assert len(storage) == 11
    assert sampler.complete_episodes().lengths.tolist() == [2, 3, 4]
    assert pair_rb.sample().numel() > 0
    # a [num_envs, T] write without ids cannot keep the envs' episodes apart: refused, nothing stored
    batched = torch.stack([_steps([0, 0], [0, 1], [False, True]), _steps([1, 1], [0, 1], [False, True])])
    with pytest.raises(KeyError, match=r"lacks \('collector', 'traj_ids'\).*\[num_envs, T\] write needs them"):
        sac_rb.extend(batched.exclude(no_ids))
    assert len(storage) == 11
    # without a start entry either, a rollout cut short would be joined to the next: refused, nothing stored
    storage, sac_rb, sampler, _ = _guarded()
    with pytest.raises(ValueError, match=r"no \('collector', 'traj_ids'\).*StepCounter.*Collector"):
        sac_rb.extend(steps.exclude(no_ids, "step_count"))
    assert len(storage) == 0 and not storage.initialized
