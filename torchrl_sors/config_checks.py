"""The value checks the config dataclasses share (:mod:`torchrl_sors.config`): each raises a
``ValueError`` that names the field, the bad value and what would be valid."""

from __future__ import annotations

import math

__all__ = ["check_device_name", "check_finite", "check_positive", "check_subset"]


def check_finite(obj) -> None:
    """Refuses a NaN or infinite float setting (``sac.actor_lr=nan``) before it reaches an optimiser."""
    for name, value in vars(obj).items():
        values = value if isinstance(value, (list, tuple)) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise ValueError(f"config: {type(obj).__name__}.{name}={value!r} is invalid; it must be a finite number.")


def check_positive(obj, *names: str, allow_zero: bool = False) -> None:
    for name in names:
        value = getattr(obj, name)
        if value is None:
            continue
        if value < 0 or (value == 0 and not allow_zero):
            bound = ">= 0" if allow_zero else "> 0"
            raise ValueError(f"config: {type(obj).__name__}.{name}={value!r} is invalid; it must be {bound}.")


def check_device_name(device: str) -> None:
    kind, _, index = device.partition(":")
    if device != "cpu" and not (kind == "cuda" and (index == "" or index.isdigit())):
        raise ValueError(f"config: device={device!r}; expected cpu or cuda[:N].")


def check_subset(rc) -> None:
    """``reward.steps_per_episode`` (null or K > 0), ``subset_draw`` and ``common_offsets``."""
    steps = rc.steps_per_episode
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps <= 0):
        raise ValueError(
            f"config: reward.steps_per_episode={steps!r}; expected null (whole episodes) or an integer K > 0."
        )
    if rc.subset_draw not in ("uniform", "stratified"):
        raise ValueError(f"config: reward.subset_draw={rc.subset_draw!r}; expected stratified or uniform.")
    if rc.common_offsets not in (None, True, False):
        raise ValueError(f"config: reward.common_offsets={rc.common_offsets!r} must be true, false or null.")
    if rc.common_offsets and (steps is None or rc.subset_draw != "stratified"):
        raise ValueError(
            "config: reward.common_offsets=true shares the in-stratum offsets of reward.subset_draw=stratified "
            f"steps, but reward.subset_draw={rc.subset_draw}, reward.steps_per_episode={_shown(steps)}; set "
            "reward.common_offsets=false, or a stratified draw of K steps."
        )


def _shown(value) -> str:
    return "null" if value is None else str(value)
