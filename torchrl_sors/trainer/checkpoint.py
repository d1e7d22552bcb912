"""Atomic, pickle-free checkpoints of a training run, and what a resume needs besides: logs cut
back to the checkpoint's step, loaded state moved to the storage's device."""

from __future__ import annotations

import copy
import json
import os
import random
import shutil
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_sors.trainer.checkpoint_dirs import by_step as _by_step

__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "rng_state",
    "set_rng_state",
    "latest_checkpoint",
    "load_latest_intact",
    "env_rng_state",
    "set_env_rng_state",
    "to_device",
    "truncate_logs",
]

FORMAT = "torchrl_sors-checkpoint-v1"
KEEP = 2  # checkpoints kept on disk; the older one is a fallback, never needed for atomicity


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, truncated or not one of ours."""


def rng_state() -> dict:
    """torch (and CUDA), numpy and python RNG states, as tensors and ints only (loadable with weights_only)."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos), "gauss": [has_gauss, gauss]},
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], *n["gauss"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(root: Path, step: int, state: dict[str, Any]) -> Path:
    """Writes ``state`` (tensors and plain containers only) as ``root/step_<step>``, atomically.

    The checkpoint is written to a temporary directory, synced, renamed into place, and only then
    named in ``root/latest`` (itself replaced atomically): a crash at any point leaves the
    previous checkpoint in use.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".tmp_step_{step:09d}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        with open(tmp / "state.pt", "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
            size = os.fstat(f.fileno()).st_size  # a truncated copy shows without reading the state
        (tmp / "meta.json").write_text(json.dumps({"format": FORMAT, "step": step, "state_bytes": size}))
        _fsync_dir(tmp)
    except (OSError, RuntimeError) as err:  # disk full, file-size limit: torch.save raises either
        shutil.rmtree(tmp, ignore_errors=True)
        kept = latest_checkpoint(root)
        raise CheckpointError(
            f"could not write the checkpoint of step {step} to {root} ({type(err).__name__}: {err}); "
            + (f"the previous checkpoint {kept.name} is kept." if kept else "no earlier checkpoint exists.")
        ) from None
    final = root / f"step_{step:09d}"
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    pointer = root / "latest.tmp"
    pointer.write_text(final.name)
    os.replace(pointer, root / "latest")
    _fsync_dir(root)
    _rotate(root, final)
    return final


def _looks_intact(path: Path) -> bool:
    """Whether ``path`` would load, judged without reading its state (a buffer of gigabytes): a
    meta.json of this format, and a state.pt of the size it recorded that ends with its zip
    directory, as ``torch.save`` writes it (checkpoints of earlier versions record no size)."""
    try:
        meta = json.loads((path / "meta.json").read_text())
        size = (path / "state.pt").stat().st_size
    except (OSError, ValueError):
        return False
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or not isinstance(meta.get("step"), int):
        return False
    if meta.get("state_bytes", size) != size:
        return False
    return size > 0 and zipfile.is_zipfile(path / "state.pt")


def _rotate(root: Path, written: Path) -> None:
    """Deletes the checkpoints older than the ``KEEP`` newest steps that look intact (``written``,
    just synced, counts without a look): a corrupt one never stands in for an older one that loads,
    and newer corrupt ones (a broken copy) stay until the run rewrites or outgrows their step."""
    found = _by_step(root)
    intact: list[int] = []  # distinct steps, newest first: a same-step copy is no fallback
    for step, path in found:
        if len(intact) < KEEP and step not in intact and (path == written or _looks_intact(path)):
            intact.append(step)
    if len(intact) < KEEP:
        return
    for step, path in found:
        if path != written and step < intact[-1]:
            shutil.rmtree(path, ignore_errors=True)


def _pointed(root: Path) -> Path | None:
    """The directory that ``root/latest`` names, existing or not; None without a pointer."""
    pointer = root / "latest"
    name = pointer.read_text().strip() if pointer.is_file() else ""
    return root / name if name else None


def latest_checkpoint(root: Path) -> Path | None:
    """The checkpoint named by ``root/latest``; where that pointer is missing or names a directory
    since deleted, the newest by step that looks intact (or else the newest by step); None when no
    checkpoint was written yet."""
    root = Path(root)
    named = _pointed(root)
    if named is not None and named.is_dir():
        return named
    found = [path for _, path in _by_step(root)]
    return next((path for path in found if _looks_intact(path)), found[0] if found else None)


def load_latest_intact(root: Path) -> tuple[Path, dict[str, Any]] | None:
    """The newest checkpoint under ``root`` that loads, with its state; None where none was written.

    ``root/latest`` is tried first, then the other kept checkpoints, newest (highest step) first,
    also where the pointer is missing or names a deleted directory: a corrupt newest checkpoint (a
    truncated copy, a failing disk) falls back to the previous one with a warning that names what
    was skipped. Raises :class:`CheckpointError` when no kept checkpoint loads.
    """
    root = Path(root)
    named = _pointed(root)
    candidates = [path for _, path in _by_step(root)]
    skipped = []
    if named is not None and named.is_dir():
        candidates = [named] + [p for p in candidates if p != named]
    elif named is not None:
        skipped.append(f"{named} (named by {root / 'latest'}) does not exist.")
    if not candidates and not skipped:
        return None
    for path in candidates:
        try:
            state = load_checkpoint(path)
        except CheckpointError as err:
            skipped.append(str(err))
            continue
        if skipped:
            warnings.warn(
                f"skipped {len(skipped)} checkpoint(s): {' '.join(skipped)} Resuming from {path}.", stacklevel=2
            )
        return path, state
    raise CheckpointError(f"no kept checkpoint in {root} loads: {' '.join(skipped)}")


def env_rng_state(env) -> str:
    """The random state of a TorchRL ``GymEnv``'s gymnasium env (its reset noise), as JSON text:
    its generator's 128-bit integers do not fit a tensor, and a checkpoint holds no pickled objects."""
    return json.dumps(env.base_env._env.unwrapped.np_random.bit_generator.state)


def set_env_rng_state(env, state: str) -> None:
    """Restores what :func:`env_rng_state` returned: the env's next resets draw what they would have."""
    env.base_env._env.unwrapped.np_random.bit_generator.state = json.loads(state)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Loads a checkpoint directory written by :func:`save_checkpoint`, without unpickling objects."""
    path = Path(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{path} is not a torchrl_sors checkpoint (meta.json unreadable: {err}).") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else meta
        raise CheckpointError(f"{path} has format {found!r}; this version reads {FORMAT!r}.")
    if not isinstance(meta.get("step"), int):
        raise CheckpointError(f"{path}: meta.json has step {meta.get('step')!r}; expected an integer.")
    recorded, state_file = meta.get("state_bytes"), path / "state.pt"
    if recorded is not None and state_file.is_file() and state_file.stat().st_size != recorded:
        raise CheckpointError(
            f"{state_file} is corrupt or truncated: {state_file.stat().st_size} bytes, meta.json recorded {recorded}."
        )
    try:
        state = torch.load(path / "state.pt", weights_only=True, map_location="cpu")
    except Exception as err:  # truncated or corrupt file, or a foreign object in it
        raise CheckpointError(f"{path / 'state.pt'} is corrupt or truncated: {type(err).__name__}: {err}") from None
    if state.get("env_steps") != meta["step"]:
        raise CheckpointError(f"{path}: state step {state.get('env_steps')} disagrees with meta.json {meta['step']}.")
    return state


def to_device(state, device: torch.device):
    """``state`` (nested dicts and lists of tensors) with every tensor on ``device``."""
    if isinstance(state, torch.Tensor):
        return state.to(device)
    if isinstance(state, dict):  # a copy, keeping the type and attributes (a state dict's `_metadata`)
        out = copy.copy(state)
        for key, value in state.items():
            out[key] = to_device(value, device)
        return out
    if isinstance(state, (list, tuple)):
        return type(state)(to_device(value, device) for value in state)
    return state


def truncate_logs(scalars_dir: Path, step: int) -> None:
    """Drops CSV rows logged after ``step`` (by a run killed after its last checkpoint); ``step=-1``
    drops every row (a fresh start in the directory of an attempt killed before its first one)."""
    for path in Path(scalars_dir).rglob("*.csv"):
        rows = path.read_text().splitlines()
        kept = [row for row in rows if row and int(row.split(",", 1)[0]) <= step]
        if len(kept) != len(rows):
            tmp = path.with_suffix(".csv.tmp")
            tmp.write_text("".join(row + "\n" for row in kept))
            tmp.replace(path)
