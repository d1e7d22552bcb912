"""Runtime settings of a run: the device it may use and its intra-op threads."""

from __future__ import annotations

import os

from torchrl_sors.config import RewardSource, TrainConfig

__all__ = ["available_cores", "check_device_available", "default_threads"]


def check_device_available(device: str) -> None:
    """Refuses a CUDA ``device`` this machine lacks, when a run starts (a saved config stays loadable)."""
    kind, _, index = device.partition(":")
    if kind == "cuda":
        import torch

        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if int(index or 0) >= count:
            where = f"this machine has {count} CUDA device(s)" if count else "CUDA is not available here"
            raise ValueError(f"config: device={device!r}, but {where}; use device=cpu.")


def available_cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def default_threads(cfg: TrainConfig, *, jobs: int = 1) -> int:
    """Intra-op threads when ``num_threads`` is None: the cores this process may use, shared by
    ``jobs`` parallel runs and, with ``reward.concurrent``, by the two training threads."""
    cores = available_cores()
    if jobs < 0:  # joblib's convention: -1 all cores, -2 all but one, ...
        jobs = max(1, cores + 1 + jobs)
    threads = max(1, cores // max(1, jobs))
    if cfg.reward.source == RewardSource.sors and cfg.reward.concurrent:
        threads = max(1, threads // 2)
    return threads
