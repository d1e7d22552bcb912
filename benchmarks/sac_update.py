"""Milliseconds per SAC update at the paper's size (batch 100, 2x256), compiled against eager.

    taskset -c 1 python benchmarks/sac_update.py [--env Hopper-v5] [--updates 1000] [--threads 1]

Times, on random batches of the env's sizes, ``sac.impl=compiled`` (one ``CompiledSACUpdate``
call: losses, gradients, Adam and the Polyak average) and the same losses eager (``FusedSACLoss``,
``backward()``, fused Adam, ``SoftUpdate``), interleaved, after a warm-up (the compile time is
printed apart). Compare with ``../shared/peers/minimal_sac_update.py`` in the same sitting.
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

from torchrl_sors.agents.compiled_sac import CompiledSACUpdate
from torchrl_sors.agents.sac import make_sac
from torchrl_sors.config import SACConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    env = TransformedEnv(GymEnv(args.env), DoubleToFloat())
    cfg = SACConfig(hidden_sizes=[256, 256], qvalue_lr=1e-3)
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    batches = [
        (
            torch.randn(100, obs_dim),
            torch.rand(100, act_dim) * 2 - 1,
            torch.randn(100, obs_dim),
            torch.randn(100),
            torch.ones(100),
        )
        for _ in range(50)
    ]
    _, _, fused, optim, soft_update = make_sac(env, cfg, reward_key="reward")
    _, _, fused2, optim2, _ = make_sac(env, cfg, reward_key="reward")
    compiled = CompiledSACUpdate(fused2, optim2, polyak=cfg.polyak)
    t0 = time.perf_counter()
    compiled(*batches[0])
    print(f"compile (first call): {time.perf_counter() - t0:.1f} s")

    def eager(batch):
        out = fused.losses(*batch)
        optim.zero_grad()
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        optim.step()
        soft_update.step()

    times = {"compiled": [], "eager": []}
    for _ in range(3):  # interleaved blocks
        for name, fn in (("compiled", compiled), ("eager", eager)):
            for batch in batches[:10]:  # warm
                fn(*batch) if name == "compiled" else fn(batch)
            t0 = time.perf_counter()
            for i in range(args.updates // 3):
                batch = batches[i % 50]
                fn(*batch) if name == "compiled" else fn(batch)
            times[name].append((time.perf_counter() - t0) / (args.updates // 3) * 1e3)
    for name, ms in times.items():
        print(f"{name}: {min(ms):.2f} ms per update (blocks: {', '.join(f'{m:.2f}' for m in ms)})")
    print(f"ratio eager / compiled: {min(times['eager']) / min(times['compiled']):.2f}")


if __name__ == "__main__":
    main()
