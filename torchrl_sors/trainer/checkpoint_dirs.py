"""Checkpoint directories by training step, read from their names. No torch here: the CLI reads them
to refuse a resume before torch loads (:mod:`torchrl_sors.trainer.resume`), and the checkpoint code
rotates and falls back by them (:mod:`torchrl_sors.trainer.checkpoint`)."""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["by_step", "step_of"]

_NAME = re.compile(r"step_(\d+)")  # step_000001500 as written; step_1500 (a hand copy) is read too


def step_of(path: Path) -> int | None:
    """The training step in a checkpoint directory's name (``step_<N>``, zero-padded or not), or None
    for anything else (a ``.tmp_*`` write in progress, the ``latest`` pointer, other files)."""
    match = _NAME.fullmatch(path.name)
    return int(match.group(1)) if match and path.is_dir() else None


def by_step(root: Path) -> list[tuple[int, Path]]:
    """The checkpoint directories in ``root`` with their steps, newest (highest step) first, whatever
    their names' padding (``step_100000`` is newer than ``step_20000``)."""
    found = [(step, p) for p in root.iterdir() if (step := step_of(p)) is not None] if root.is_dir() else []
    return sorted(found, key=lambda item: (-item[0], item[1].name))
