"""The training loop, its checkpoints and its runtime settings."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torchrl_sors.trainer.loop import NonFiniteError, Trainer

__all__ = ["NonFiniteError", "Trainer"]


def __getattr__(name: str):
    # imported on first use: the CLI reads trainer.runtime and validates its config before torch loads
    if name in __all__:
        from torchrl_sors.trainer import loop

        return getattr(loop, name)
    raise AttributeError(f"module 'torchrl_sors.trainer' has no attribute {name!r}")
