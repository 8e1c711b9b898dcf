"""Training: :class:`TrainConfig` (the recipe), :class:`Trainer` and :func:`train` (one fold),
checkpoints, DDP, and LocalizationNet's training (:mod:`fastv2c.train.localizer`)."""

__all__ = ["TrainConfig", "TrainResult", "Trainer", "fast_profile", "train"]


def __getattr__(name: str):
    # Imported on first use: the trainer brings in torch.compile's machinery (seconds of start-up),
    # which commands that use only the localizer or the recipe (localize, evaluate) need not import.
    if name in ("TrainConfig", "fast_profile"):
        from fastv2c.train import config as home
    elif name in ("Trainer", "TrainResult", "train"):
        from fastv2c.train import trainer as home
    else:
        raise AttributeError(f"module 'fastv2c.train' has no attribute {name!r}")
    return getattr(home, name)


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
