"""Milliseconds per reward SGD step at the paper's size: 10 pairs x 2 episodes x 1000 steps x 4 members.

    python benchmarks/reward_update.py [--threads 1] [--repeats 10] [--in-features 23]
                                       [--heap keep|default] [--kernels autograd onednn]
                                       [--check-inputs on|off|both] [--discount 1.0]

Each member gets its own 10 pairs (the released code), so one step runs every member over 20,000
steps: 80,000 (s, a) rows through the ensemble, forward and backward, then AdamW. Prints one line per
(preset, path, precision): the plain autograd path (`reward.kernel=autograd`; bf16 by autocast) and the
whole-batch oneDNN path (`reward.kernel=onednn`, what `auto` picks on CPUs with AVX-512). `in_features` defaults
to HalfCheetah-v5's 17 + 6. `--heap keep`
(default, as the trainer's `keep_freed_memory=true`) keeps freed memory mapped; `default` is glibc's.
`--check-inputs both` times each path with and without `PreferenceLoss`'s input checks (ids without
gaps, one label and member per pair, contiguous episodes with `--discount` < 1), their steps
interleaved, and prints both medians and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_sors import PreferenceLoss, RewardEnsemble
from torchrl_sors.modules.onednn_kernel import onednn_available
from torchrl_sors.trainer.malloc import keep_freed_memory


def make_sample(in_features: int, *, num_pairs=10, members=4, length=1000) -> TensorDict:
    episodes = 2 * num_pairs * members
    episode_id = torch.arange(episodes).repeat_interleave(length)
    label = torch.randint(0, 2, (episodes // 2,)).float()
    return TensorDict(
        observation=torch.randn(episodes * length, in_features - 6),
        action=torch.randn(episodes * length, 6),
        episode_id=episode_id,
        pair_label=label[episode_id // 2],
        member_id=episode_id // (2 * num_pairs),
        batch_size=[episodes * length],
    )


def _step(loss_fn, optim, sample):
    out = loss_fn(sample)
    optim.zero_grad()
    out["loss_preference"].backward()
    optim.step()


def time_step(loss_fn, optim, sample, repeats: int) -> float:
    for _ in range(2):  # warm-up
        _step(loss_fn, optim, sample)
    t0 = time.perf_counter()
    for _ in range(repeats):
        _step(loss_fn, optim, sample)
    return (time.perf_counter() - t0) / repeats * 1000


def time_interleaved(runs, sample, repeats: int) -> list[float]:
    """Median ms per step of each (loss_fn, optim) in `runs`, their steps taken in turn."""
    for loss_fn, optim in runs:
        for _ in range(2):  # warm-up
            _step(loss_fn, optim, sample)
    times = [[] for _ in runs]
    for _ in range(repeats):
        for (loss_fn, optim), out in zip(runs, times):
            t0 = time.perf_counter()
            _step(loss_fn, optim, sample)
            out.append(time.perf_counter() - t0)
    return [statistics.median(t) * 1000 for t in times]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--in-features", type=int, default=23)
    parser.add_argument("--episode-steps", type=int, default=1000)
    parser.add_argument("--heap", choices=["keep", "default"], default="keep")
    parser.add_argument("--kernels", nargs="*", default=["autograd", "onednn"], help="paths to time")
    parser.add_argument("--presets", nargs="*", default=["released", "paper"])
    parser.add_argument("--precisions", nargs="*", default=["fp32", "bf16"])
    parser.add_argument("--check-inputs", choices=["on", "off", "both"], default="on")
    parser.add_argument("--discount", type=float, default=1.0)
    args = parser.parse_args()
    if args.heap == "keep":
        keep_freed_memory()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the trainer's default
    torch.manual_seed(0)
    sample = make_sample(args.in_features, length=args.episode_steps)
    rows = f"rows={sample.numel()} (4 members x 20 episodes x {args.episode_steps} steps)"
    print(f"threads={args.threads} heap={args.heap} {rows} discount={args.discount} check_inputs={args.check_inputs}")
    paths = [k for k in ("autograd", "onednn") if k in args.kernels and (k != "onednn" or onednn_available())]
    checks = {"on": [True], "off": [False], "both": [True, False]}[args.check_inputs]
    for preset in args.presets:
        for kernel in paths:
            for precision in args.precisions:
                runs = []
                for check in checks:
                    torch.manual_seed(0)
                    net = RewardEnsemble(args.in_features, preset=preset)
                    options = {"kernel": kernel, "discount": args.discount}
                    loss_fn = PreferenceLoss(net, precision=precision, check_inputs=check, **options)
                    runs.append((loss_fn, torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-5)))
                name = f"preset={preset:8s} {kernel:15s} precision={precision}"
                if len(runs) == 1:
                    ms = time_step(*runs[0], sample, args.repeats)
                    print(f"{name}: {ms:7.1f} ms per reward SGD step")
                else:
                    on, off = time_interleaved(runs, sample, args.repeats)
                    print(
                        f"{name}: checks on {on:7.2f} ms, off {off:7.2f} ms per reward SGD step (medians), "
                        f"ratio {on / off:.4f}"
                    )


if __name__ == "__main__":
    main()
