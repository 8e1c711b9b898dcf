"""Training: :class:`TrainConfig` (the recipe), :class:`Trainer` and :func:`train` (one fold),
checkpoints, DDP, and LocalizationNet's training (:mod:`fastv2c.train.localizer`)."""

from fastv2c.train.config import TrainConfig, fast_profile
from fastv2c.train.trainer import Trainer, TrainResult, train

__all__ = ["TrainConfig", "TrainResult", "Trainer", "fast_profile", "train"]
