"""Atomic, pickle-free checkpoints of a training run."""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "rng_state", "set_rng_state", "latest_checkpoint"]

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
    tmp.mkdir()
    with open(tmp / "state.pt", "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    (tmp / "meta.json").write_text(json.dumps({"format": FORMAT, "step": step}))
    _fsync_dir(tmp)
    final = root / f"step_{step:09d}"
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    pointer = root / "latest.tmp"
    pointer.write_text(final.name)
    os.replace(pointer, root / "latest")
    _fsync_dir(root)
    for old in sorted(root.glob("step_*"))[:-KEEP]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(root: Path) -> Path | None:
    """The directory named by ``root/latest``, or None when no checkpoint was written yet."""
    pointer = Path(root) / "latest"
    if not pointer.is_file():
        return None
    return Path(root) / pointer.read_text().strip()


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Loads a checkpoint directory written by :func:`save_checkpoint`, without unpickling objects."""
    path = Path(path)
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{path} is not a torchrl_sors checkpoint (meta.json unreadable: {err}).") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} has format {meta.get('format')!r}; this version reads {FORMAT!r}.")
    try:
        state = torch.load(path / "state.pt", weights_only=True, map_location="cpu")
    except Exception as err:  # truncated or corrupt file, or a foreign object in it
        raise CheckpointError(f"{path / 'state.pt'} is corrupt or truncated: {type(err).__name__}: {err}") from None
    if state.get("env_steps") != meta["step"]:
        raise CheckpointError(f"{path}: state step {state.get('env_steps')} disagrees with meta.json {meta['step']}.")
    return state
