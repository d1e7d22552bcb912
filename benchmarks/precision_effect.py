"""Effect of the reward step's fast paths on reward learning, on the replay buffer of a real run.

    python benchmarks/precision_effect.py RUN_DIR [--steps 300] [--threads 1]

Loads the latest checkpoint of a SORS run (its replay buffer and episode index), then trains
reward ensembles from the same initialisation on the same sequence of pairs (10 per member, 4
members, the paper's step): plain autograd in fp32 with denormals kept (the reference), then with
denormals flushed (as the trainer runs) the oneDNN kernel in fp32 (the defaults), the oneDNN
kernel in bf16 (`reward.precision=bf16`) and autograd in bf16 (autocast; what `kernel=auto` takes
where oneDNN lacks bf16). Prints for each: the mean loss over
the last 50 steps, the pair accuracy on 500 fixed pairs, the Kendall tau of learned vs true return
over the 50 newest episodes, and ms per SGD step.
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sors import PreferenceLoss, RewardEnsemble, TrajectoryPairSampler, episode_returns
from torchrl_sors.config import apply_preset
from torchrl_sors.envs import make_env
from torchrl_sors.rewards.diagnostics import kendall_tau
from torchrl_sors.saved_config import load_saved
from torchrl_sors.trainer.checkpoint import latest_checkpoint, load_checkpoint
from torchrl_sors.trainer.malloc import keep_freed_memory


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the trainer's default
    cfg = apply_preset(OmegaConf.to_object(load_saved(args.run_dir / "config.yaml")[0]))
    state = load_checkpoint(latest_checkpoint(args.run_dir / "checkpoints"))
    storage = LazyTensorStorage(cfg.buffer_size)
    TensorDictReplayBuffer(storage=storage).load_state_dict(state["replay_buffer"])
    train = TrajectoryPairSampler(num_pairs=10, num_members=4)
    held = TrajectoryPairSampler(num_pairs=500)
    for sampler in (train, held):
        sampler.load_state_dict(state["pair_sampler"])
    torch.manual_seed(0)
    idx, info = held.sample(storage, 500)
    fixed = storage[idx].update(info)
    index, episode_id, _ = train.latest_episodes(50)
    recent = storage[index]
    true_returns = episode_returns(recent["next", "dense_reward"].reshape(-1), episode_id, int(episode_id.max()) + 1)
    print(f"{args.run_dir}: {train.num_episodes} episodes, {len(storage)} steps; {args.steps} SGD steps each")

    base = RewardEnsemble.from_env(make_env(cfg.env, seed=0), preset=cfg.reward.arch.value)
    variants = [  # (name, precision, kernel, flush_denormal)
        ("fp32 autograd, denormals kept", "fp32", "autograd", False),
        ("fp32 onednn, denormals flushed", "fp32", "onednn", True),
        ("bf16 onednn, denormals flushed", "bf16", "onednn", True),
        ("bf16 autograd, denormals flushed", "bf16", "autograd", True),
    ]
    for name, precision, kernel, flush in variants:
        torch.set_flush_denormal(flush)
        net = copy.deepcopy(base)
        loss_fn = PreferenceLoss(net, precision=precision, kernel=kernel)
        optim = torch.optim.AdamW(net.parameters(), lr=cfg.reward.lr, weight_decay=cfg.reward.weight_decay)
        torch.manual_seed(1)
        losses, elapsed = [], 0.0
        for _ in range(args.steps):
            i, info = train.sample(storage, 10)
            sample = storage[i].update(info)
            t0 = time.perf_counter()
            loss = loss_fn(sample)["loss_preference"]
            optim.zero_grad()
            loss.backward()
            optim.step()
            elapsed += time.perf_counter() - t0
            losses.append(loss.item())
        with torch.no_grad():
            accuracy = PreferenceLoss(net)(fixed)["accuracy"].item()
            learned = net.reward(net.inputs(recent)).reshape(-1)
            tau = kendall_tau(episode_returns(learned, episode_id, len(true_returns)), true_returns)
        tail = sum(losses[-50:]) / len(losses[-50:])
        print(
            f"{name}: loss (last 50 steps) {tail:.4f}, pair accuracy {accuracy:.3f}, Kendall tau {tau:.3f}, "
            f"{elapsed / args.steps * 1000:.1f} ms per step"
        )


if __name__ == "__main__":
    main()
