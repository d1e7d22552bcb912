"""What a resume (``resume=RUN_DIR``, or a rerun of a command into a run directory that holds
checkpoints) may change, and the saved config it goes on with. Torch loads only in
:func:`implementation_here`, after the refusals: a refused resume is answered in about a second,
before any file of the run is touched."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_sors.trainer.checkpoint_dirs import by_step

__all__ = [
    "IMPLEMENTATION",
    "RESUMABLE",
    "ResumeRefused",
    "checkpoint_steps",
    "implementation_here",
    "override_keys",
    "resumable",
    "resumed_config",
]

#: How a run computes, not what it learns: the same updates (to float summation order, or in
#: reward.precision's products), so a run moved to another machine may set them on resume.
IMPLEMENTATION = (
    "num_threads",
    "collection",
    "sac.impl",
    "td3.impl",
    "reward.kernel",
    "reward.precision",
    "reward.concurrent",
)

#: What a resume may change: how long it trains, how it computes (``IMPLEMENTATION``), logging,
#: evaluation and checkpoints. Everything else decides what is learned, and a resume refuses to change it.
RESUMABLE = ("total_steps", "eval_interval", "eval_episodes", "checkpoint_interval", "logger", *IMPLEMENTATION)


class ResumeRefused(ValueError):
    """A resume that would change what the run learns, or that its checkpoints cannot give."""


def resumable(key: str) -> bool:
    """Whether a resume may set ``key`` (``logger.wandb``: yes; ``reward.lr``: no)."""
    return any(key == r or key.startswith(f"{r}.") for r in RESUMABLE)


def checkpoint_steps(run_dir: Path) -> list[int]:
    """The steps of the checkpoint directories under ``run_dir/checkpoints``, newest first, read from
    their names (no checkpoint is loaded). Empty where none was written."""
    return [step for step, _ in by_step(Path(run_dir) / "checkpoints")]


def _meta_step(run_dir: Path, step: int) -> int | None:
    """The step that a checkpoint's meta.json records (None where it is unreadable)."""
    for found, path in by_step(Path(run_dir) / "checkpoints"):
        if found == step:
            try:
                return int(json.loads((path / "meta.json").read_text())["step"])
            except (OSError, ValueError, KeyError, TypeError):
                return None
    return None


def override_keys(hydra_cfg: DictConfig, conf_dir: Path) -> list[str]:
    """The config keys the command line set: each ``key=value``, and every key of each chosen group
    option (``+env=walker2d``: ``env.name``, ``env.id``, ...; ``+experiment=smoke``: its keys)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    keys = []
    for override in OverridesParser.create().parse_overrides(list(hydra_cfg.overrides.task)):
        key = override.key_or_group
        if key == "resume" or key.startswith("hydra"):
            continue
        if key not in hydra_cfg.runtime.choices:  # a plain key
            keys.append(key)
            continue
        option = Path(conf_dir) / key / f"{override.value()}.yaml"
        header = option.read_text().split("\n", 1)[0] if option.is_file() else ""
        package = header.removeprefix("# @package").strip() if header.startswith("# @package") else key
        prefix = "" if package == "_global_" else f"{package}."
        flat = _flatten(OmegaConf.to_container(OmegaConf.load(option))) if option.is_file() else {}
        keys += [f"{prefix}{k}" for k in flat] or [key]
    return list(dict.fromkeys(keys))


def _flatten(tree: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` as ``{"a.b": 1}``."""
    flat = {}
    for name, value in tree.items():
        if isinstance(value, dict) and value:
            flat.update(_flatten(value, f"{prefix}{name}."))
        else:
            flat[f"{prefix}{name}"] = value
    return flat


def resumed_config(saved: DictConfig, given: DictConfig, keys: list[str], run_dir: Path) -> DictConfig:
    """``saved`` (a run's config) with the resumable overrides among ``keys`` taken from ``given``.

    Raises :class:`ResumeRefused` naming every key whose override would change what the run learns
    (repeating the saved value is no change), and a ``total_steps`` below the newest checkpoint's
    step. ``saved`` is changed in place only when nothing is refused."""
    changed, updates = [], {}
    for key in keys:
        value = _value(OmegaConf.select(given, key, default=None, throw_on_missing=False))
        if resumable(key):
            updates[key] = value
            continue
        old = _value(OmegaConf.select(saved, key, default=None, throw_on_missing=False))
        if _plain(value) != _plain(old):
            changed.append(f"{key} (the run has {_plain(old)!r}, the command line {_plain(value)!r})")
    if changed:
        allowed = ", ".join(k + (".*" if k == "logger" else "") for k in RESUMABLE)
        raise ResumeRefused(
            f"cannot change what the run learns: {'; '.join(changed)}. A resume may change only {allowed}; "
            "start a new run (another directory) for the rest."
        )
    steps = checkpoint_steps(run_dir)
    total = updates.get("total_steps", saved.total_steps)
    if steps and total is not None and total < steps[0]:
        step = _meta_step(run_dir, steps[0]) or steps[0]
        raise ResumeRefused(
            f"the newest checkpoint (step {step}) is past total_steps={total}; pass total_steps >= {step} "
            "to continue the run."
        )
    for key, value in updates.items():
        OmegaConf.update(saved, key, value, merge=False)
    return saved


def _value(value):
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def _plain(value):
    """Enums as their values, for comparing the composed config with the saved one."""
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def implementation_here(cfg, given: list[str]) -> list[tuple[str, str]]:
    """On resume, the saved implementation choices (of a :class:`~torchrl_sors.config.TrainConfig`, before
    ``apply_preset``) that this machine cannot run, each set back to ``auto``
    (a run moved from a CPU with oneDNN bf16 kernels to one without): ``(key, saved value)`` pairs.
    A choice the command line gave is left to ``apply_preset``, which refuses it with the rule it breaks."""
    from torchrl_sors.modules.step_rewards import kernel_problem, resolve_precision

    fallback = []
    if "reward.kernel" not in given:
        precision = resolve_precision(cfg.reward.precision, cfg.device)
        if kernel_problem(cfg.reward.kernel, precision, cfg.device) is not None:
            fallback.append(("reward.kernel", cfg.reward.kernel))
            cfg.reward.kernel = "auto"
    return fallback
