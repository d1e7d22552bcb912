"""The training loop, its checkpoints and its runtime settings."""

from torchrl_sors.trainer.loop import NonFiniteError, Trainer

__all__ = ["NonFiniteError", "Trainer"]
