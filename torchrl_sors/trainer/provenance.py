"""Provenance of a run: which code, on which machine, at each start, resume and stop.

``RUN_DIR/provenance.jsonl`` gets one JSON object per line: a ``start`` record when the run starts
and at every resume (:func:`record_start`), a ``stop`` record when it stops (:func:`record_stop`).
The file is only ever appended to (an older line is never rewritten), each record flushed and
fsync'd. :func:`read_provenance` reads it back, skipping a line torn by a crash mid-write;
:func:`summary` and :func:`describe` say which commits and CPUs one run ran on (``plot --details``).

Nothing here imports torch at module level (plot reads provenance without it), and no probe can
fail the run: a git, ``/proc/cpuinfo`` or torch query that fails records ``None``.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import socket
import subprocess
import warnings
from enum import Enum
from pathlib import Path
from typing import Literal

__all__ = ["FILENAME", "NO_RECORD", "NO_STOP", "record_start", "record_stop", "read_provenance"]
__all__ += ["summary", "describe"]

FILENAME = "provenance.jsonl"
#: What ``plot --details`` says of a run directory without the file.
NO_RECORD = "no provenance record (run made before provenance.jsonl)"
#: What a start record with no stop record after it means.
NO_STOP = "no stop record: killed or still running"
#: Distribution names whose versions a start records (``python`` is the interpreter's).
PACKAGES = ("torch", "torchrl", "tensordict", "gymnasium", "mujoco", "hydra-core")
#: ``/proc/cpuinfo`` flags recorded, under the names a record gives them.
CPU_FLAGS = {"avx512f": "avx512f", "amx": "amx_tile", "avx512_bf16": "avx512_bf16"}
GIT_TIMEOUT_S = 5.0
PACKAGE_DIR = Path(__file__).resolve().parents[1]  # torchrl_sors/


def _now() -> str:
    """The current time, ISO-8601 in UTC with a ``+00:00`` offset (``2026-01-01T12:00:00.123+00:00``)."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")


def _git(*args: str, cwd: Path = PACKAGE_DIR) -> str | None:
    """``git -C cwd ARGS`` stdout, stripped; ``None`` on any failure (no git, not a checkout, timeout)."""
    # GIT_OPTIONAL_LOCKS=0: `git status` then never takes index.lock, so it cannot collide with a commit
    env = {**os.environ, "GIT_OPTIONAL_LOCKS": "0", "GIT_TERMINAL_PROMPT": "0"}
    try:
        done = subprocess.run(
            ["git", "-C", str(cwd), *args],
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT_S,
            env=env,
            stdin=subprocess.DEVNULL,
            check=False,
        )
    except (OSError, subprocess.SubprocessError, ValueError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def git_state(package_dir: Path = PACKAGE_DIR) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the git checkout the package's source is in; ``(None, None)`` outside one.

    The package counts as in a checkout only if its ``__init__.py`` is tracked there: a wheel
    installed into a virtual environment inside some other checkout gets ``None``, not that
    checkout's commit. ``dirty`` is whether tracked files have uncommitted changes (untracked files,
    such as a run's own results, do not count)."""
    if _git("ls-files", "--error-unmatch", "--", "__init__.py", cwd=package_dir) is None:
        return None, None
    commit = _git("rev-parse", "HEAD", cwd=package_dir)
    if commit is None:
        return None, None
    status = _git("status", "--porcelain", "--untracked-files=no", cwd=package_dir)
    return commit, None if status is None else bool(status)


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except Exception:  # PackageNotFoundError, or a broken distribution's metadata
        return None


def versions() -> dict[str, str | None]:
    """The interpreter's and the main dependencies' versions (``None`` for a package not installed).

    >>> sorted(versions())
    ['gymnasium', 'hydra-core', 'mujoco', 'python', 'tensordict', 'torch', 'torchrl']
    """
    return {"python": platform.python_version(), **{name: _version(name) for name in PACKAGES}}


def _cpuinfo() -> tuple[str | None, set[str]]:
    """The first ``model name`` and the first ``flags`` line's flags of ``/proc/cpuinfo`` (Linux)."""
    model, flags = None, set()
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return None, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip() or None
        elif key in ("flags", "Features") and not flags:  # Features: the arm64 kernel's name
            flags = set(value.split())
    return model, flags


def cpu() -> dict:
    """The CPU the process runs on: model, cores, the cores it may use, matrix/vector features, and
    the instruction set torch's CPU kernels dispatch to."""
    model, flags = _cpuinfo()
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        affinity = None
    try:
        import torch

        capability = torch.backends.cpu.get_cpu_capability()
    except Exception:
        capability = None
    return {
        "model": model or platform.processor() or None,
        "cores": os.cpu_count(),
        "affinity": affinity,
        "features": {name: flag in flags for name, flag in CPU_FLAGS.items()},
        "torch_capability": capability,
    }


def _get(cfg, dotted: str):
    """``cfg.a.b`` read with getattr (``None`` where a level is missing), an Enum as its value."""
    for name in dotted.split("."):
        cfg = getattr(cfg, name, None)
    return cfg.value if isinstance(cfg, Enum) else cfg


def _gpu(device) -> str | None:
    if not str(device or "").startswith("cuda"):
        return None
    try:
        import torch

        return torch.cuda.get_device_name(torch.device(device))
    except Exception:
        return None


def _append(run_dir, record: dict) -> dict:
    """Appends ``record`` as one line to ``run_dir/provenance.jsonl``, flushed and fsync'd."""
    path = Path(run_dir) / FILENAME
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(record, default=str) + "\n"
    with path.open("a", encoding="utf-8") as f:
        if f.tell() > 0:  # a crash mid-write left no newline: end that torn line, do not extend it
            with path.open("rb") as g:
                g.seek(-1, os.SEEK_END)
                if g.read(1) != b"\n":
                    line = "\n" + line
        f.write(line)
        f.flush()
        os.fsync(f.fileno())
    return record


def record_start(
    run_dir, cfg, *, argv: list[str], resumed_from: int | None, collection: str, overrides: list[str] | None = None
) -> dict:
    """Appends a ``start`` record to ``run_dir/provenance.jsonl`` and returns it.

    ``cfg`` is the run's resolved :class:`~torchrl_sors.config.TrainConfig` (read with getattr, so
    a field it lacks records ``None``); ``argv`` the command line; ``overrides`` this job's Hydra
    overrides (in a multirun, ``argv`` is the launcher's process); ``resumed_from`` the env step of
    the checkpoint the run goes on from (``None`` for a fresh start); ``collection`` how the loop
    collects, as resolved (``lean`` or ``torchrl``). Git is asked about the package's own source
    (``None`` outside a checkout); see docs/run_directory.md, "Provenance", for every field."""
    commit, dirty = git_state()
    record = {
        "event": "start",
        "time": _now(),
        "resumed_from_step": None if resumed_from is None else int(resumed_from),
        "commit": commit,
        "dirty": dirty,
        "package_version": _version("torchrl_sors"),
        "versions": versions(),
        "cpu": cpu(),
        "gpu": _gpu(_get(cfg, "device")),
        "impl": {
            "reward_kernel": _get(cfg, "reward.kernel"),
            "reward_precision": _get(cfg, "reward.precision"),
            "sac_impl": _get(cfg, "sac.impl"),
            "td3_impl": _get(cfg, "td3.impl"),
            "collection": collection,
            "num_threads": _get(cfg, "num_threads"),
            "reward_concurrent": _get(cfg, "reward.concurrent"),
        },
        "argv": [str(a) for a in argv],
        "overrides": None if overrides is None else [str(o) for o in overrides],
        "pid": os.getpid(),
        "host": socket.gethostname(),
    }
    return _append(run_dir, record)


def record_stop(run_dir, *, step: int, how: Literal["finished", "signal", "error"], detail: str | None = None) -> dict:
    """Appends a ``stop`` record (the env step reached, how the run stopped, e.g. the signal or the
    error as ``detail``) to ``run_dir/provenance.jsonl`` and returns it."""
    if how not in ("finished", "signal", "error"):
        raise ValueError(f"record_stop: how={how!r}; expected finished, signal or error.")
    record = {"event": "stop", "time": _now(), "step": int(step), "how": how, "detail": detail, "pid": os.getpid()}
    return _append(run_dir, record)


def read_provenance(run_dir) -> list[dict]:
    """The records of ``run_dir/provenance.jsonl`` in order; ``[]`` if there is no such file.

    A line that is not a JSON object (torn by a crash mid-write) is skipped with a warning."""
    path = Path(run_dir) / FILENAME
    if not path.is_file():
        return []
    records = []
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:
            record = None
        if not isinstance(record, dict):
            warnings.warn(f"{path}:{number}: skipping a torn or invalid line: {line[:60]!r}", stacklevel=2)
            continue
        records.append(record)
    return records


def _cpu_key(record: dict) -> tuple:
    info = record.get("cpu") or {}
    features = info.get("features") or {}
    return info.get("model"), tuple(sorted(name for name, on in features.items() if on))


def summary(records: list[dict]) -> dict:
    """What ``records`` (of one run, :func:`read_provenance`) say about the code and machines it ran on.

    ``commits``: the distinct commits in order, each with ``dirty`` (True if any start from it was
    dirty); ``cpus``: the distinct (model, features on) pairs; ``gpus``: the distinct GPU names;
    ``mixed_commits`` / ``mixed_cpus``: whether there are several; ``starts``: per start, the step it
    resumed from, its commit and CPU model, and ``stop``: how it stopped (its stop record; ``None``
    where none followed from the same process).

    >>> s = summary([{"event": "start", "pid": 1, "commit": "a", "dirty": False}, {"event": "stop", "pid": 1,
    ...     "step": 5, "how": "finished"}, {"event": "start", "pid": 2, "commit": "b", "resumed_from_step": 5}])
    >>> [c["commit"] for c in s["commits"]], s["mixed_commits"], [x["stop"] for x in s["starts"]][1]
    (['a', 'b'], True, None)
    """
    commits: dict = {}
    cpus: dict = {}
    gpus: list = []
    starts: list[dict] = []
    for record in records:
        if record.get("event") == "start":
            commit, dirty = record.get("commit"), record.get("dirty")
            before = commits.get(commit, False)
            commits[commit] = True if True in (before, dirty) else (None if before is None or dirty is None else False)
            key = _cpu_key(record)
            cpus.setdefault(key, {"model": key[0], "features": list(key[1])})
            if record.get("gpu") and record["gpu"] not in gpus:
                gpus.append(record["gpu"])
            starts.append(
                {
                    "time": record.get("time"),
                    "resumed_from_step": record.get("resumed_from_step"),
                    "commit": commit,
                    "cpu": key[0],
                    "pid": record.get("pid"),
                    "stop": None,
                }
            )
        elif record.get("event") == "stop" and starts:
            last = starts[-1]
            if last["stop"] is None and last["pid"] == record.get("pid"):
                last["stop"] = {key: record.get(key) for key in ("step", "how", "detail")}
    return {
        "commits": [{"commit": c, "dirty": d} for c, d in commits.items()],
        "cpus": list(cpus.values()),
        "gpus": gpus,
        "mixed_commits": len(commits) > 1,
        "mixed_cpus": len(cpus) > 1,
        "starts": starts,
    }


def _commit_text(commit: dict) -> str:
    name = "not a git checkout" if commit["commit"] is None else str(commit["commit"])[:10]
    return name + {True: " (dirty)", None: " (dirty: unknown)", False: ""}[commit["dirty"]]


def _cpu_text(info: dict) -> str:
    return f"{info['model'] or 'unknown CPU'} ({', '.join(info['features']) or 'no AVX-512/AMX'})"


def _stop_text(start: dict) -> str:
    begin = "start" if start["resumed_from_step"] is None else f"resume@{start['resumed_from_step']}"
    stop = start["stop"]
    if stop is None:
        return f"{begin}: {NO_STOP}"
    end = f"{stop['how']}@{stop['step']}"
    return f"{begin}: {end}" + (f" ({stop['detail']})" if stop.get("detail") else "")


def describe(records: list[dict]) -> dict[str, str]:
    """Short texts of :func:`summary` for a table: ``commit``, ``cpu`` and ``starts``, a leading
    ``MIXED: N commits`` / ``MIXED: N CPUs`` where one run ran on several; :data:`NO_RECORD` as
    ``commit`` (the others ``-``) where there are no start records.

    >>> describe([])["commit"]
    'no provenance record (run made before provenance.jsonl)'
    """
    s = summary(records)
    if not s["starts"]:
        return {"commit": NO_RECORD, "cpu": "-", "starts": "-"}
    commits = ", ".join(map(_commit_text, s["commits"]))
    cpus = "; ".join(map(_cpu_text, s["cpus"])) + "".join(f"; GPU {g}" for g in s["gpus"])
    return {
        "commit": (f"MIXED: {len(s['commits'])} commits: " if s["mixed_commits"] else "") + commits,
        "cpu": (f"MIXED: {len(s['cpus'])} CPUs: " if s["mixed_cpus"] else "") + cpus,
        "starts": "; ".join(map(_stop_text, s["starts"])),
    }
