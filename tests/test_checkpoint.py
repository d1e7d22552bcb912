"""Checkpoint rotation and fallback go by training step, not by directory name, and never lose the
newest checkpoint that loads. Small real checkpoints written by ``save_checkpoint``; no training."""

import json
import shutil
from pathlib import Path

import pytest
import torch

from torchrl_sors.trainer.checkpoint import (
    FORMAT,
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    load_latest_intact,
    save_checkpoint,
)


def _state(step: int) -> dict:
    return {"env_steps": step, "weights": torch.arange(64.0) + step}


def _place(root: Path, step: int, name: str | None = None) -> Path:
    """A checkpoint of ``step`` written by ``save_checkpoint`` elsewhere and moved into ``root`` as
    ``name`` (a hand copy: ``root``'s pointer and its other checkpoints are left as they are)."""
    staged = save_checkpoint(root.parent / f"staging_{step}", step, _state(step))
    root.mkdir(exist_ok=True)
    return Path(shutil.move(staged, root / (name or staged.name)))


def _truncate(checkpoint: Path, keep: float = 0.5) -> None:
    state = checkpoint / "state.pt"
    state.write_bytes(state.read_bytes()[: int(state.stat().st_size * keep)])


def _as_old_format(checkpoint: Path) -> None:
    """meta.json as versions before the recorded file size wrote it."""
    step = json.loads((checkpoint / "meta.json").read_text())["step"]
    (checkpoint / "meta.json").write_text(json.dumps({"format": FORMAT, "step": step}))


def _names(root: Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.name != "latest")


def test_rotation_keeps_the_newest_by_step_past_nine_digits(tmp_path):
    for step in (999_999_998, 999_999_999, 1_000_000_000):  # step_1000000000 sorts first by name
        save_checkpoint(tmp_path, step, _state(step))
    assert _names(tmp_path) == ["step_1000000000", "step_999999999"]
    assert load_latest_intact(tmp_path)[0].name == "step_1000000000"


def test_rotation_orders_hand_copied_names_by_step(tmp_path):
    _place(tmp_path, 9000, "step_9000")
    _place(tmp_path, 20000, "step_20000")
    save_checkpoint(tmp_path, 100000, _state(100000))  # step_000100000 sorts first by name
    assert _names(tmp_path) == ["step_000100000", "step_20000"]


def test_rotation_leaves_temporary_dirs_and_what_is_not_a_checkpoint(tmp_path):
    tmp_path.joinpath(".tmp_step_000000007").mkdir()  # an interrupted write
    tmp_path.joinpath("step_notes").mkdir()
    tmp_path.joinpath("step_5.txt").write_text("not a checkpoint")
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, _state(step))
    assert _names(tmp_path) == [".tmp_step_000000007", "step_000000002", "step_000000003", "step_5.txt", "step_notes"]


def test_rotation_keeps_the_newest_checkpoints_that_load_over_newer_corrupt_ones(tmp_path):
    for step in (500, 1000, 1500):  # a run directory copied with its two newest checkpoints broken
        _place(tmp_path, step)
    _truncate(tmp_path / "step_000001000")
    _truncate(tmp_path / "step_000001500", keep=0)  # size 0
    save_checkpoint(tmp_path, 700, _state(700))  # the run resumed from step 500 checkpoints again
    assert _names(tmp_path) == ["step_000000500", "step_000000700", "step_000001000", "step_000001500"]
    save_checkpoint(tmp_path, 800, _state(800))  # two that load are kept; the corrupt ones stay newer
    assert _names(tmp_path) == ["step_000000700", "step_000000800", "step_000001000", "step_000001500"]
    save_checkpoint(tmp_path, 1000, _state(1000))  # rewrites the corrupt step 1000
    assert _names(tmp_path) == ["step_000000800", "step_000001000", "step_000001500"]
    save_checkpoint(tmp_path, 1200, _state(1200))
    assert _names(tmp_path) == ["step_000001000", "step_000001200", "step_000001500"]
    (tmp_path / "latest").unlink()
    with pytest.warns(UserWarning, match=r"skipped 1 checkpoint\(s\): .*step_000001500/state.pt is corrupt"):
        assert load_latest_intact(tmp_path)[0].name == "step_000001200"


def test_rotation_judges_checkpoints_of_the_old_format_by_their_zip_end(tmp_path):
    for step in (500, 1000):  # meta.json without the file size; step 1000 truncated
        _as_old_format(_place(tmp_path, step))
    _truncate(tmp_path / "step_000001000", keep=0.9)
    save_checkpoint(tmp_path, 1200, _state(1200))
    assert _names(tmp_path) == ["step_000000500", "step_000001000", "step_000001200"]
    assert load_checkpoint(tmp_path / "step_000000500")["env_steps"] == 500  # the old format still loads
    save_checkpoint(tmp_path, 1300, _state(1300))
    assert _names(tmp_path) == ["step_000001200", "step_000001300"]


def test_without_the_latest_pointer_the_fallback_goes_newest_to_oldest_by_step(tmp_path):
    for step in (9000, 20000, 100000):  # by name, newest first: step_9000, step_20000, step_100000
        _place(tmp_path, step, f"step_{step}")
    _truncate(tmp_path / "step_100000")
    assert not (tmp_path / "latest").exists()
    with pytest.warns(UserWarning, match=r"skipped 1 checkpoint\(s\): .*step_100000/state.pt is corrupt"):
        path, state = load_latest_intact(tmp_path)
    assert path == tmp_path / "step_20000" and state["env_steps"] == 20000


def test_a_latest_pointer_to_a_deleted_checkpoint_falls_back_by_step_naming_it(tmp_path):
    _place(tmp_path, 9000, "step_9000")
    _place(tmp_path, 20000, "step_20000")
    (tmp_path / "latest").write_text("step_000030000")
    with pytest.warns(UserWarning, match=r"skipped 1 checkpoint\(s\): .*step_000030000 .*Resuming from .*step_20000"):
        assert load_latest_intact(tmp_path)[0].name == "step_20000"


def test_latest_checkpoint_names_an_existing_one_when_the_pointer_is_missing_or_dangling(tmp_path):
    assert latest_checkpoint(tmp_path / "none") is None
    _place(tmp_path, 9000, "step_9000")
    _place(tmp_path, 20000, "step_20000")
    assert latest_checkpoint(tmp_path) == tmp_path / "step_20000"
    (tmp_path / "latest").write_text("step_000030000")
    assert latest_checkpoint(tmp_path) == tmp_path / "step_20000"
    _truncate(tmp_path / "step_20000")  # the last good one is the newest that looks intact
    assert latest_checkpoint(tmp_path) == tmp_path / "step_9000"
    (tmp_path / "latest").write_text("step_20000")  # a pointer to an existing checkpoint is taken as is
    assert latest_checkpoint(tmp_path) == tmp_path / "step_20000"


def test_a_state_file_of_another_size_than_recorded_is_refused_naming_both(tmp_path):
    path = save_checkpoint(tmp_path, 500, _state(500))
    size = (path / "state.pt").stat().st_size
    assert json.loads((path / "meta.json").read_text()) == {"format": FORMAT, "step": 500, "state_bytes": size}
    with open(path / "state.pt", "ab") as f:
        f.write(b"\0" * 10)
    message = rf"state.pt is corrupt or truncated: {size + 10} bytes, meta.json recorded {size}\."
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(path)
