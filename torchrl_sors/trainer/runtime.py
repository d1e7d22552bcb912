"""Runtime settings of a run: the device it may use and its intra-op threads."""

from __future__ import annotations

import os

from torchrl_sors.config import RewardSource, TrainConfig

__all__ = ["available_cores", "check_device_available", "default_threads", "omp_threads"]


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


def omp_threads() -> int | None:
    """``OMP_NUM_THREADS`` as a count (its first entry), or None where it is unset."""
    given = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if not given:
        return None
    if not given.isdigit() or int(given) < 1:
        given = os.environ["OMP_NUM_THREADS"]
        raise ValueError(f"OMP_NUM_THREADS={given!r}; expected a positive integer, or unset it.")
    return int(given)


def default_threads(cfg: TrainConfig, *, jobs: int = 1) -> int:
    """Intra-op threads when ``num_threads`` is None, halved with ``reward.concurrent`` (two training
    threads share them): ``OMP_NUM_THREADS`` where it is set, the per-process count PyTorch itself
    reads (joblib's workers, a scheduler or a test runner hand out cores this way; at most the cores
    here), else the cores this process may use, shared by ``jobs`` parallel runs."""
    cores = available_cores()
    if jobs < 0:  # joblib's convention: -1 all cores, -2 all but one, ...
        jobs = max(1, cores + 1 + jobs)
    omp = omp_threads()
    threads = min(cores, omp) if omp is not None else max(1, cores // max(1, jobs))
    if cfg.reward.source == RewardSource.sors and cfg.reward.concurrent:
        threads = max(1, threads // 2)
    return threads
