"""Per-step cost of collection: the trainer's TorchRL path against a TensorDict-free loop.

    taskset -c 1 python benchmarks/collection_floor.py [--steps 3000]

Four loops on Hopper-v5 with the SAC actor of the trainer (untrained, 2x256), each for
``--steps`` env steps: TorchRL's ``Collector`` over the trainer's env (``make_env``: StepCounter,
DoubleToFloat, DelayedReward, RewardSum) with the ``TanhNormalSampler`` policy; the trainer's
``LeanCollector`` over the same env; the same policy and env in a bare ``step_and_maybe_reset``
loop; and a loop with no TensorDict at all (gymnasium's env, the actor net on a tensor, the
delayed reward in Python, rows written into preallocated tensors), a floor, not a component.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_sors.agents.sac import TanhNormalSampler, make_sac
from torchrl_sors.config import EnvConfig, SACConfig
from torchrl_sors.envs import make_env
from torchrl_sors.envs.lean_collector import LeanCollector


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000)
    n = parser.parse_args().steps
    torch.set_num_threads(1)
    env = make_env(EnvConfig(name="hopper", id="Hopper-v5"), seed=0)
    actor, *_ = make_sac(env, SACConfig(hidden_sizes=[256, 256], qvalue_lr=1e-3), reward_key="reward")
    spec = env.action_spec_unbatched
    net = actor.module[0].module
    policy = TanhNormalSampler(net, spec.space.low, spec.space.high)

    collector = Collector(env, policy, frames_per_batch=50, total_frames=n, exploration_type=ExplorationType.RANDOM)
    t0 = time.perf_counter()
    for _ in collector:
        pass
    collector.shutdown()
    print(f"Collector + TorchRL env:            {(time.perf_counter() - t0) / n * 1e3:.3f} ms/step")

    collector = LeanCollector(env, policy, frames_per_batch=50, total_frames=n)
    t0 = time.perf_counter()
    for _ in collector:
        pass
    print(f"LeanCollector (collection=lean):    {(time.perf_counter() - t0) / n * 1e3:.3f} ms/step")

    td = env.reset()
    t0 = time.perf_counter()
    with set_exploration_type(ExplorationType.RANDOM):
        for _ in range(n):
            _, td = env.step_and_maybe_reset(policy(td))
    print(f"bare policy + step_and_maybe_reset: {(time.perf_counter() - t0) / n * 1e3:.3f} ms/step")

    gym_env = gym.make("Hopper-v5")
    obs, _ = gym_env.reset(seed=0)
    rows = 50
    store = [torch.empty(rows, 11), torch.empty(rows, 3), torch.empty(rows, 11), torch.empty(rows), torch.empty(rows)]
    acc, count, t = 0.0, 0, 0
    t0 = time.perf_counter()
    with torch.no_grad():
        for i in range(n):
            o = torch.from_numpy(obs).float()
            loc, scale = net(o)
            a = torch.tanh(loc + torch.randn_like(loc) * scale)
            nxt, r, term, trunc, _ = gym_env.step(a.numpy())
            t, count, acc = t + 1, count + 1, acc + r
            end = term or trunc or t >= 1000
            pay = end or count % 20 == 0
            j = i % rows
            store[0][j], store[1][j], store[2][j] = o, a, torch.from_numpy(nxt)
            store[3][j], store[4][j] = (acc if pay else 0.0), float(end)
            acc = 0.0 if pay else acc
            obs = nxt
            if end:
                (obs, _), t, count = gym_env.reset(), 0, 0
    print(f"TensorDict-free loop (floor):       {(time.perf_counter() - t0) / n * 1e3:.3f} ms/step")


if __name__ == "__main__":
    main()
