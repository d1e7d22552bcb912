"""Env steps per second of the full training loop at the paper's schedule, with the time split.

    python benchmarks/throughput.py --env Hopper-v5 --algo sors --threads 1 --steps 3000 [key=value ...]

Runs the real trainer (2000 warm-up steps, then 50 SAC updates every 50 steps, 100 reward SGD
steps every 1000) and, like the Stable-Baselines3 peer (../shared/peers/sb3_sac_throughput.py),
times the window from 100 steps after warm-up to the end. Evaluation and checkpoints are switched
off; extra ``key=value`` arguments override the config (e.g. ``sac.impl=torchrl``,
``reward.precision=bf16``). Prints one line: steps/s and seconds per phase in the window
("collect" is the rest: env steps, policy inference and the collector).
"""

from __future__ import annotations

import time

PROCESS_START = time.perf_counter()  # before the heavy imports: the whole start-up is reported

import argparse  # noqa: E402
import tempfile  # noqa: E402

from omegaconf import OmegaConf  # noqa: E402
from torchrl._utils import timeit  # noqa: E402

from torchrl_sors.config import TrainConfig, apply_preset  # noqa: E402
from torchrl_sors.trainer import Trainer  # noqa: E402

PHASES = ("agent_update", "agent_sample", "reward_update", "reward_wait", "replay_extend", "logging")


class TimedTrainer(Trainer):
    """Records the wall clock and the phase totals at the start and the end of the timed window."""

    start_step = 0
    marks: dict = {}

    def _periodic(self, before: int) -> None:
        if "start" not in self.marks and self.env_steps >= self.start_step:
            self.marks["start"] = (time.perf_counter(), self.env_steps, _phases())
        if self.env_steps >= self.cfg.total_steps:
            self.marks["end"] = (time.perf_counter(), self.env_steps, _phases())
        super()._periodic(before)


def _phases() -> dict:
    return {k: v[1] for k, v in timeit._REG.items()}  # total seconds so far, per phase


WARMUP = 2000  # env steps before the timed window (and 100 more after it starts)


def window_config(env_id: str, algo: str | None, threads: int, steps: int, overrides: list[str]) -> TrainConfig:
    """The trainer's config for a timed window of ``steps`` env steps after the warm-up, evaluation,
    checkpoints and logging switched off; ``overrides`` are ``key=value`` strings."""
    cfg = OmegaConf.merge(
        OmegaConf.structured(TrainConfig),
        {
            "env": {"name": env_id.split("-")[0].lower(), "id": env_id},
            "algo": algo,
            "num_threads": threads,
            "total_steps": WARMUP + 100 + steps,
            "eval_interval": 10**9,
            "eval_episodes": 1,
            "checkpoint_interval": 10**9,
            "logger": {"wandb": "disabled", "progress": False, "log_interval": 10**9},
        },
        OmegaConf.from_dotlist(overrides),
    )
    return apply_preset(OmegaConf.to_object(cfg))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--algo", default="sors", choices=["sors", "sac", "sac_dense", "none"],
                        help="the shorthand; 'none' with reward.source=... agent=... overrides")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=3000, help="timed env steps")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    cfg = window_config(args.env, None if args.algo == "none" else args.algo, args.threads, args.steps, args.overrides)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = TimedTrainer(cfg, run_dir)
        built = time.perf_counter() - PROCESS_START
        trainer.start_step = WARMUP + 100
        trainer.train()
    (t0, s0, p0), (t1, s1, p1) = trainer.marks["start"], trainer.marks["end"]
    wall = t1 - t0
    split = {k: p1.get(k, 0.0) - p0.get(k, 0.0) for k in PHASES}
    split["agent_update"] -= split["agent_sample"]  # sampling is timed inside the agent update round
    split["collect"] = wall - sum(split.values())
    parts = " ".join(f"{k}={v:.1f}s" for k, v in split.items())
    extra = f" {' '.join(args.overrides)}" if args.overrides else ""
    compile_s = p1.get("compile", 0.0)
    compiled = f"; compile (first update, before the window) {compile_s:.1f} s" if compile_s else ""
    startup = f"; start-up (imports, env, nets) {built:.1f} s, process {time.perf_counter() - PROCESS_START:.1f} s"
    print(
        f"torchrl_sors {args.algo} {args.env} threads={args.threads}{extra}: "
        f"{(s1 - s0) / wall:.1f} env steps/s over {s1 - s0} steps ({wall:.1f} s; {parts}){compiled}{startup}"
    )


if __name__ == "__main__":
    main()
