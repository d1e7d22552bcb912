import functools
import os

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, DoubleToFloat, GymEnv, RewardSum, SerialEnv, StepCounter, TransformedEnv

from torchrl_sors import DelayedReward

torch.set_num_threads(1)
# Under pytest-xdist each worker's CLI runs get that worker's share of the cores (the trainer's
# default_threads reads OMP_NUM_THREADS): without it every run takes all of them, oversubscribed.
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _workers > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, len(os.sched_getaffinity(0)) // _workers)))


def make_hopper(max_steps: int | None = None, delay: int | None = 20):
    """Hopper-v5 with the project's transform stack (StepCounter before DelayedReward)."""
    return TransformedEnv(
        GymEnv("Hopper-v5"),
        Compose(StepCounter(max_steps=max_steps), DoubleToFloat(), DelayedReward(delay), RewardSum()),
    )


def _hopper_with_counter(max_steps):
    return TransformedEnv(GymEnv("Hopper-v5"), StepCounter(max_steps=max_steps))


def collect(num_envs: int, frames: int, *, frames_per_batch: int = 60, seed: int = 0, max_steps=None):
    """Random-policy Hopper batches from a Collector over `num_envs` serial envs (flat steps)."""
    if num_envs == 1:
        env = make_hopper(max_steps)
    else:
        inner = functools.partial(_hopper_with_counter, max_steps)
        env = TransformedEnv(SerialEnv(num_envs, inner), Compose(DoubleToFloat(), DelayedReward(20), RewardSum()))
    env.set_seed(seed)
    torch.manual_seed(seed)
    collector = Collector(env, None, frames_per_batch=frames_per_batch, total_frames=frames)
    try:
        yield from (batch.reshape(-1) for batch in collector)
    finally:
        collector.shutdown()


@pytest.fixture
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="module")
def hopper():
    """Hopper-v5 with float32 observations, for spec-reading tests."""
    env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
    env.set_seed(0)
    return env


@pytest.fixture(scope="session")
def hopper_batches():
    """About 3000 flat random-policy steps from 3 interleaved envs, as collector batches."""
    return list(collect(3, 3000))
