"""PyTorch's ReduceLROnPlateau, reproduced exactly as a small host-side controller.

The reference steps `torch.optim.lr_scheduler.ReduceLROnPlateau(mode="min", factor=0.5,
patience=30, threshold=1e-4, threshold_mode="rel", cooldown=0, min_lr=1e-6, eps=1e-8)` once per
epoch with the validation loss. optax.contrib.reduce_on_plateau works per update instead, so we
keep PyTorch's bookkeeping here and feed the lr into `optax.inject_hyperparams`.

PyTorch's rules (torch/optim/lr_scheduler.py, `step` and `_reduce_lr`), all kept:
  better      <=> value < best * (1 - threshold)          (mode min, threshold_mode rel)
  better      -> best = value, num_bad_epochs = 0, else num_bad_epochs += 1
  cooldown    -> while counting down, num_bad_epochs is forced to 0
  reduce when num_bad_epochs > patience (so on the (patience + 1)-th bad epoch in a row):
              new_lr = max(lr * factor, min_lr), applied only if lr - new_lr > eps;
              then cooldown_counter = cooldown, num_bad_epochs = 0
The initial best is +inf, so the first epoch is always "better".
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class PlateauState:
    """The controller's state after some epochs; all host floats and ints (checkpointed)."""

    lr: float  # current learning rate
    best: float = math.inf  # best value seen, in PyTorch's thresholded sense
    num_bad_epochs: int = 0  # epochs in a row without a (thresholded) improvement
    cooldown_counter: int = 0  # epochs left in cooldown after a reduction
    last_epoch: int = 0  # how many values have been stepped in


@dataclass(frozen=True)
class PlateauConfig:
    """ReduceLROnPlateau's arguments (mode "min" and threshold_mode "rel" are fixed)."""

    factor: float = 0.5  # lr multiplier on a plateau
    patience: int = 30  # bad epochs tolerated before a reduction
    threshold: float = 1e-4  # relative improvement needed to count as better
    min_lr: float = 1e-6  # floor: the lr never goes below this
    cooldown: int = 0  # epochs after a reduction during which bad epochs are not counted
    eps: float = 1e-8  # reductions smaller than this are skipped (PyTorch's eps)

    def __post_init__(self):
        if not 0.0 < self.factor < 1.0:
            raise ValueError(f"plateau factor: expected 0 < factor < 1, got {self.factor}")
        if self.patience < 0 or self.cooldown < 0:
            raise ValueError(f"plateau patience/cooldown: expected >= 0, got {self.patience}/{self.cooldown}")


def is_better(value: float, best: float, threshold: float) -> bool:
    """PyTorch's mode="min", threshold_mode="rel" comparison."""
    return value < best * (1.0 - threshold)


def plateau_step(state: PlateauState, value: float, cfg: PlateauConfig) -> PlateauState:
    """Steps the controller with one epoch's validation loss; returns the new state."""
    value = float(value)
    best, bad = state.best, state.num_bad_epochs
    if is_better(value, best, cfg.threshold):
        best, bad = value, 0
    else:
        bad += 1
    cooldown = state.cooldown_counter
    if cooldown > 0:
        cooldown -= 1
        bad = 0
    lr = state.lr
    if bad > cfg.patience:
        new_lr = max(lr * cfg.factor, cfg.min_lr)
        if lr - new_lr > cfg.eps:
            lr = new_lr
        cooldown, bad = cfg.cooldown, 0
    return dataclasses.replace(
        state,
        lr=lr,
        best=best,
        num_bad_epochs=bad,
        cooldown_counter=cooldown,
        last_epoch=state.last_epoch + 1,
    )


def at_floor(state: PlateauState, cfg: PlateauConfig) -> bool:
    """True once the lr can no longer be reduced (PyTorch would skip any further reduction)."""
    return state.lr - max(state.lr * cfg.factor, cfg.min_lr) <= cfg.eps
