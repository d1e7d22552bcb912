"""Peak RSS of a 1M-step replay storage on Humanoid-v5: SAC alone vs SORS (pair sampler attached).

    python benchmarks/memory.py [--steps 1000000]

Each mode runs in its own subprocess: it builds the trainer's storage (one LazyTensorStorage shared
by the SAC buffer and, for SORS, the pair buffer), fills it with real Humanoid-v5 steps from the
project's env stack (a 1000-step random rollout, repeated with fresh trajectory ids), draws SAC
batches and, for SORS, runs 10 reward SGD steps on pair samples (the trainer's default kernel),
and reports its peak resident memory. Both modes keep freed memory mapped, as the trainer does
(`keep_freed_memory=true`).
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys

import torch


def fill_and_measure(mode: str, steps: int) -> None:
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_sors import PreferenceLoss, RewardEnsemble, TrajectoryPairSampler
    from torchrl_sors.config import EnvConfig
    from torchrl_sors.envs import make_env
    from torchrl_sors.trainer.malloc import keep_freed_memory

    keep_freed_memory()

    env = make_env(EnvConfig(name="humanoid", id="Humanoid-v5"), seed=0)
    chunk = env.rollout(1000, break_when_any_done=False)
    chunk["collector", "traj_ids"] = chunk["next", "done"].reshape(-1).long().cumsum(0).roll(1).clamp_min(0)
    chunk["collector", "traj_ids"][0] = 0
    per_chunk = int(chunk["collector", "traj_ids"].max()) + 1
    storage = LazyTensorStorage(steps)
    sac_rb = TensorDictReplayBuffer(storage=storage, batch_size=100)
    if mode == "sors":
        pairs = TrajectoryPairSampler(num_pairs=10, num_members=4)
        pair_rb = TensorDictReplayBuffer(storage=storage, sampler=pairs, batch_size=10)
    for i in range(steps // chunk.numel()):
        data = chunk.clone()
        data["collector", "traj_ids"] += i * per_chunk
        sac_rb.extend(data)
    for _ in range(50):
        sac_rb.sample()
    if mode == "sors":
        net = RewardEnsemble.from_env(env)
        loss_fn = PreferenceLoss(net)
        optim = torch.optim.AdamW(net.parameters())
        for _ in range(10):
            loss = loss_fn(pair_rb.sample())["loss_preference"]
            optim.zero_grad()
            loss.backward()
            optim.step()
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    extra = f"({pairs.num_episodes} episodes indexed)" if mode == "sors" else ""
    print(f"{mode} {peak_mib:.0f} {extra}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--mode", choices=["sac", "sors"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.mode:
        torch.set_num_threads(1)
        return fill_and_measure(args.mode, args.steps)
    peaks = {}
    for mode in ("sac", "sors"):
        out = subprocess.run(
            [sys.executable, __file__, "--mode", mode, "--steps", str(args.steps)],
            capture_output=True, text=True, check=True,
        ).stdout.strip().splitlines()[-1]  # fmt: skip
        name, mib, *rest = out.split(" ", 2)
        peaks[name] = float(mib)
        print(f"{name:4s}: peak RSS {float(mib):8.0f} MiB {rest[0] if rest else ''}")
    print(f"ratio sors / sac: {peaks['sors'] / peaks['sac']:.3f} ({args.steps} Humanoid-v5 steps)")


if __name__ == "__main__":
    main()
