"""Where a SORS run's time goes: one reward round and one SAC round by phase, with FLOP floors.

    taskset -c 1 python benchmarks/round_profile.py --env HalfCheetah-v5 --steps 3000 [key=value ...]

Runs the real trainer as ``throughput.py`` does (2000 warm-up steps, then the timed window) with
timers around the objects the trainer calls: the reward learner's pair draw (the subset draw and
the gather of the drawn rows), its loss forward, the rest of its SGD step (backward and AdamW);
the SAC round's buffer sample, the relabelling of its batches and the update; the reward
diagnostics after each round; collection (the rest). Prints each phase per reward round (100 SGD
steps), per SAC round (50 updates on 50 fresh env steps) and per 1000 env steps, its share of the
window, and the floors: each phase's matrix-product FLOPs (counted with
``torch.utils.flop_counter`` on one eager SGD step and one eager SAC update) at this core's
measured fp32 GEMM peak, and MuJoCo's own step time for collection.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import gymnasium as gym
import torch
from throughput import WARMUP, TimedTrainer, window_config
from torch.utils.flop_counter import FlopCounterMode
from torchrl._utils import timeit


class _Timed:
    """``obj`` (a callable) with its calls timed under ``name`` in TorchRL's ``timeit`` registry;
    its other attributes are ``obj``'s."""

    def __init__(self, name: str, obj):
        self._name, self._obj = name, obj

    def __call__(self, *args, **kwargs):
        with timeit(self._name):
            return self._obj(*args, **kwargs)

    def __getattr__(self, attr):
        return getattr(self._obj, attr)


def gemm_peak(size: int = 1024, repeats: int = 20) -> float:
    """fp32 FLOP/s of a large square matmul on this process's threads: the floor's rate."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(3):
        a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - start)


def reward_step_flops(trainer) -> int:
    """Matrix-product FLOPs of one reward SGD step (forward and backward) on a fresh draw."""
    learner = trainer.reward.learner
    sample = learner.sample()
    with FlopCounterMode(display=False) as counter:
        learner.loss(sample)["loss_preference"].backward()
    learner.optimizer.zero_grad()
    return counter.get_total_flops()


def sac_update_flops(trainer) -> int:
    """Matrix-product FLOPs of one SAC update (the eager losses of the compiled update, forward and
    backward) on a batch of the trainer's size."""
    agent = trainer.agent
    batch = trainer.reward.sample(trainer.agent_rb, agent.schedule.batch_size)
    with FlopCounterMode(display=False) as counter:
        out = agent.update_loss(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    return counter.get_total_flops()


def mujoco_step_seconds(env_id: str, steps: int = 3000) -> float:
    """Seconds per step of gymnasium's env alone under random actions: collection's floor."""
    env = gym.make(env_id)
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        if any(env.step(env.action_space.sample())[2:4]):
            env.reset()
    env.close()
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=3000, help="timed env steps (a multiple of 1000)")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    cfg = window_config(args.env, "sors", args.threads, args.steps, args.overrides)
    if cfg.reward.concurrent:  # its round overlaps SAC's: no phase would be its own
        parser.error("reward.concurrent=true runs the reward round beside SAC; profile the plain schedule")
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = TimedTrainer(cfg, run_dir)
        trainer.start_step = WARMUP + 100
        learner, reward = trainer.reward.learner, trainer.reward
        learner.sample = _Timed("reward_draw", learner.sample)
        learner.loss = _Timed("reward_forward", learner.loss)
        reward.relabel_cache = _Timed("relabel", reward.relabel_cache)
        trainer.train()
        (t0, s0, p0), (t1, s1, p1) = trainer.marks["start"], trainer.marks["end"]
        d = {k: p1.get(k, 0.0) - p0.get(k, 0.0) for k in {*p0, *p1}}
        peak = gemm_peak()
        reward_flops, sac_flops = reward_step_flops(trainer), sac_update_flops(trainer)
    wall, steps = t1 - t0, s1 - s0
    rounds = steps // cfg.reward.update_every  # reward rounds in the window
    sac_rounds = steps // cfg.agent.update_every
    sgd, updates = rounds * cfg.reward.steps_per_update, sac_rounds * cfg.agent.updates_per_round
    step_s = mujoco_step_seconds(args.env)
    phases = [  # name, seconds in the window, per what
        ("reward: pair and subset draw, gather", d.get("reward_draw", 0.0), "reward"),
        ("reward: loss forward", d.get("reward_forward", 0.0), "reward"),
        (
            "reward: backward and AdamW",
            d.get("reward_update", 0.0) - d.get("reward_draw", 0.0) - d.get("reward_forward", 0.0),
            "reward",
        ),
        ("reward: diagnostics after the round", d.get("reward_wait", 0.0), "reward"),
        ("SAC: buffer sample", d.get("agent_sample", 0.0) - d.get("relabel", 0.0), "sac"),
        ("SAC: relabel (r_theta of the batch rows)", d.get("relabel", 0.0), "sac"),
        ("SAC: update (compiled)", d.get("agent_update", 0.0) - d.get("agent_sample", 0.0), "sac"),
        ("replay extend", d.get("replay_extend", 0.0), "env"),
    ]
    phases.append(("collection (env steps, policy, the rest)", wall - sum(p[1] for p in phases), "env"))
    floors = {
        "reward forward+backward": reward_flops * sgd / peak,
        "SAC update": sac_flops * updates / peak,
        "MuJoCo steps": step_s * steps,
    }
    per = {"reward": rounds, "sac": sac_rounds, "env": steps / 1000}
    unit = {"reward": "ms / reward round", "sac": "ms / SAC round", "env": "ms / 1000 env steps"}
    extra = f" {' '.join(args.overrides)}" if args.overrides else ""
    print(f"torchrl_sors sors {args.env} threads={args.threads}{extra}: {steps / wall:.1f} env steps/s over {steps}")
    print(f"window {wall:.1f} s: {rounds} reward rounds ({sgd} SGD steps), {sac_rounds} SAC rounds ({updates} updates)")
    print("| phase | ms per unit | unit | share of the window |")
    print("|---|---|---|---|")
    for name, seconds, kind in phases:
        print(f"| {name} | {1000 * seconds / per[kind]:.1f} | {unit[kind]} | {100 * seconds / wall:.1f} % |")
    print(f"fp32 GEMM peak (1024^3 matmul, {args.threads} thread(s)): {peak / 1e9:.1f} GFLOP/s")
    print(
        f"FLOPs: reward SGD step {reward_flops / 1e6:.1f} MFLOP, SAC update {sac_flops / 1e6:.2f} MFLOP; "
        f"MuJoCo step {1e6 * step_s:.1f} us"
    )
    for name, seconds in floors.items():
        print(f"floor {name}: {seconds:.2f} s in the window ({100 * seconds / wall:.1f} % of it)")


if __name__ == "__main__":
    main()
