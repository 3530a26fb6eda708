"""The autoencoder's learning-rate schedule per epoch: the reference's plateau controller
(cvmljax.training.plateau) or our fixed cosine ones, and the reference's early stop."""

from __future__ import annotations

import math

from cvmljax.core.config import TrainConfig
from cvmljax.training.plateau import PlateauConfig, PlateauState, at_floor


def plateau_config(train: TrainConfig) -> PlateauConfig:
    return PlateauConfig(
        factor=train.plateau_factor,
        patience=train.plateau_patience,
        threshold=train.plateau_threshold,
        min_lr=train.lr_floor,
    )


def cosine_lr(train: TrainConfig, epoch: int) -> float:
    """The lr of `epoch` (0-based) under train.lr_schedule="cosine": half a cosine per epoch
    from train.learning_rate at epoch 0 down to train.lr_floor at train.max_epochs (PyTorch's
    CosineAnnealingLR stepped once per epoch, T_max = max_epochs, eta_min = lr_floor)."""
    return _half_cosine(train, epoch, train.max_epochs)


def constant_cosine_lr(train: TrainConfig, epoch: int) -> float:
    """The lr of `epoch` under train.lr_schedule="constant_cosine": train.learning_rate until the
    last round(decay_fraction * max_epochs) epochs, which anneal it as cosine_lr does over that
    span (a warmup-free "warmup-stable-decay"): a short run keeps the constant lr's progress and
    still ends at a small lr, which the plateau controller reaches only once the loss stalls."""
    span = max(1, min(train.max_epochs, round(train.decay_fraction * train.max_epochs)))
    start = train.max_epochs - span
    return train.learning_rate if epoch < start else _half_cosine(train, epoch - start, span)


def _half_cosine(train: TrainConfig, epoch: int, span: int) -> float:
    floor, top = train.lr_floor, train.learning_rate
    return floor + (top - floor) * 0.5 * (1.0 + math.cos(math.pi * epoch / span))


def epoch_lr(train: TrainConfig, epoch: int, plateau: PlateauState) -> float:
    """The lr that epoch `epoch` trains with: the plateau controller's, or the schedule's."""
    if train.lr_schedule == "cosine":
        return cosine_lr(train, epoch)
    if train.lr_schedule == "constant_cosine":
        return constant_cosine_lr(train, epoch)
    return plateau.lr


def should_stop_early(plateau: PlateauState, pcfg: PlateauConfig, epochs_since_best: int, patience: int) -> bool:
    """The reference's stop: the lr is at its floor and `patience` epochs passed without a new
    best validation loss (a new best is strict, `val < best`, as for keeping the best weights;
    the plateau controller keeps its own best with PyTorch's relative threshold)."""
    return at_floor(plateau, pcfg) and epochs_since_best >= patience
