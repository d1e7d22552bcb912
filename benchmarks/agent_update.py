"""Milliseconds per agent update at the paper's size (batch 100, 2x256), compiled against eager.

    taskset -c 1 python benchmarks/agent_update.py [--agent sac|td3] [--env Hopper-v5] [--updates 1000] [--threads 1]

Times, on random batches of the env's sizes, the compiled update (``sac.impl=compiled``: one
``CompiledSACUpdate`` call, losses, gradients, Adam and the Polyak average; ``td3.impl=compiled``:
``CompiledTD3Update``, the Q-update every call and the actor and target step every second) and the
eager path (SAC: the same losses by ``FusedSACLoss``, ``backward()``, fused Adam, ``SoftUpdate``;
TD3: TorchRL's ``TD3Loss`` as ``td3.impl=torchrl`` runs it), interleaved in blocks, after a
warm-up (the compile time is printed apart). Compare with ``../shared/peers/minimal_sac_update.py``
in the same sitting.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

from torchrl_sors.agents.compiled_sac import CompiledSACUpdate
from torchrl_sors.agents.sac import make_sac
from torchrl_sors.agents.td3 import TD3Agent
from torchrl_sors.config import AgentConfig, SACConfig, TD3Config


def _batches(env, n: int) -> list[TensorDict]:
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    return [
        TensorDict(
            {
                "observation": torch.randn(100, obs_dim),
                "action": torch.rand(100, act_dim) * 2 - 1,
                "next": {
                    "observation": torch.randn(100, obs_dim),
                    "reward": torch.randn(100, 1),
                    "terminated": torch.zeros(100, 1, dtype=torch.bool),
                    "done": torch.zeros(100, 1, dtype=torch.bool),
                },
            },
            batch_size=[100],
        )
        for _ in range(n)
    ]


def _sac_updates(env, schedule: AgentConfig) -> dict:
    cfg = SACConfig(hidden_sizes=[256, 256], qvalue_lr=1e-3)
    _, _, fused, optim, soft_update = make_sac(env, cfg, schedule, reward_key="reward")
    _, _, fused2, optim2, _ = make_sac(env, cfg, schedule, reward_key="reward")
    compiled = CompiledSACUpdate(fused2, optim2, polyak=schedule.polyak)

    def eager(batch):
        out = fused(batch)
        optim.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        optim.step()
        soft_update.step()

    return {"compiled": lambda batch: compiled(*fused2.batch_tensors(batch)), "eager": eager}


def _td3_updates(env, schedule: AgentConfig) -> dict:
    make = lambda impl: TD3Agent(env, TD3Config(impl=impl), schedule, reward_key="reward")  # noqa: E731
    return {"compiled": make("compiled").update, "eager": make("torchrl").update}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agent", choices=["sac", "td3"], default="sac")
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = TransformedEnv(GymEnv(args.env), DoubleToFloat())
    batches = _batches(env, 50)
    updates = (_sac_updates if args.agent == "sac" else _td3_updates)(env, AgentConfig(batch_size=100))
    t0 = time.perf_counter()
    for batch in batches[:2]:  # TD3's second update compiles its actor program
        updates["compiled"](batch)
    print(f"{args.agent} compile (first calls): {time.perf_counter() - t0:.1f} s")

    times = {"compiled": [], "eager": []}
    block = max(2, args.updates // 3 // 2 * 2)  # even: as many actor steps in every block
    for _ in range(3):  # interleaved blocks
        for name, fn in updates.items():
            for batch in batches[:10]:  # warm
                fn(batch)
            t0 = time.perf_counter()
            for i in range(block):
                fn(batches[i % 50])
            times[name].append((time.perf_counter() - t0) / block * 1e3)
    for name, ms in times.items():
        print(f"{args.agent} {name}: {min(ms):.2f} ms per update (blocks: {', '.join(f'{m:.2f}' for m in ms)})")
    print(f"{args.agent} ratio eager / compiled: {min(times['eager']) / min(times['compiled']):.2f}")


if __name__ == "__main__":
    main()
