"""What the training loop feeds on: the AE's train/validation split, each epoch's batch order,
index views of shard sets, and the host -> device batches of the data-parallel mesh.

The last partial training batch of an epoch is dropped, so every step has one fixed shape and
compiles once (at most batch_size - 1 crops sit out an epoch, a different few each epoch since
the order is reshuffled). Validation pads its last batch and masks the padding, so every
validation crop counts exactly once. Each process reads only its own slice of a global batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from cvmljax.core.config import TrainConfig
from cvmljax.data.sharding import batch_sharded


class TrainDataError(ValueError):
    """Training data that cannot be used as given (missing targets, wrong shape, too few crops)."""


def ae_split(data, train_cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(train rows, validation rows) of a shard set for its autoencoder: ShardSet.split with the
    config's seed and val_fraction. `cvml train-ae`, the pose pipeline and the heads (the
    latents' is_val) all use this one rule, so the heads validate on crops the AE never saw."""
    return data.split(seed=train_cfg.seed, val_fraction=train_cfg.val_fraction)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> np.ndarray:
    """(n // batch_size, batch_size) int64 crop indices of one epoch, each row sorted.

    The order depends only on (seed, epoch), so a resumed run sees the same batches. Rows are
    sorted because memory-mapped and combined shard sets read fastest (and some only) in
    increasing order; BatchNorm and the per-sample augmentation do not care about the order
    inside a batch.
    """
    order = np.random.default_rng([seed, epoch]).permutation(n)
    steps = n // batch_size
    return np.sort(order[: steps * batch_size].reshape(steps, batch_size), axis=1)


@dataclass(frozen=True)
class Subset:
    """A sorted index view of a data object with .crops and .targets (e.g. a ShardSet split)."""

    data: Any
    indices: np.ndarray  # sorted int64 indices into data

    @property
    def crops(self):
        return _IndexedArray(self.data.crops, self.indices)

    @property
    def targets(self):
        return None if self.data.targets is None else _IndexedArray(self.data.targets, self.indices)

    @property
    def masks(self):
        masks = getattr(self.data, "masks", None)
        return None if masks is None else _IndexedArray(masks, self.indices)

    @property
    def backgrounds(self):
        return getattr(self.data, "backgrounds", None)  # the bank is the folder's, not per crop

    def __len__(self) -> int:
        return len(self.indices)


@dataclass(frozen=True)
class _IndexedArray:
    array: Any
    indices: np.ndarray

    @property
    def shape(self):
        return (len(self.indices),) + tuple(self.array.shape[1:])

    @property
    def dtype(self):
        return self.array.dtype

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, idx):
        return self.array[self.indices[idx]]


def check_data(data, name: str, image_size: int) -> int:
    """Validates a data object's crops and targets; returns its number of crops."""
    if getattr(data, "targets", None) is None:
        raise TrainDataError(f"{name}: has no reconstruction targets (shards prepared without targets?)")
    want = (image_size, image_size, 3)
    for kind in ("crops", "targets"):
        arr = getattr(data, kind)
        if tuple(arr.shape[1:]) != want or np.dtype(arr.dtype) != np.uint8:
            raise TrainDataError(
                f"{name}.{kind}: expected uint8 (N, {image_size}, {image_size}, 3) to match "
                f"model.image_size={image_size}, got {np.dtype(arr.dtype)} {tuple(arr.shape)}"
            )
    if data.crops.shape[0] != data.targets.shape[0]:
        raise TrainDataError(f"{name}: {data.crops.shape[0]} crops but {data.targets.shape[0]} targets")
    return int(data.crops.shape[0])


def check_backgrounds(data, name: str, image_size: int):
    """The masks and photo patches background replacement needs; returns the patches (P, S, S, 3)."""
    masks, bank = getattr(data, "masks", None), getattr(data, "backgrounds", None)
    if masks is None or bank is None:
        lacks = "object masks" if masks is None else "background patches (backgrounds.npy)"
        raise TrainDataError(
            f"{name}: train.background_prob > 0 needs shards with {lacks}; shards prepared before "
            "masks have none: re-run cvml prep with --overwrite (the demo redoes its own)"
        )
    if tuple(masks.shape) != (data.crops.shape[0], image_size, image_size) or np.dtype(masks.dtype) != np.uint8:
        raise TrainDataError(
            f"{name}.masks: expected uint8 ({data.crops.shape[0]}, {image_size}, {image_size}), "
            f"got {np.dtype(masks.dtype)} {tuple(masks.shape)}"
        )
    if bank.ndim != 4 or tuple(bank.shape[1:]) != (image_size, image_size, 3) or np.dtype(bank.dtype) != np.uint8:
        raise TrainDataError(
            f"{name}.backgrounds: expected uint8 (P, {image_size}, {image_size}, 3), "
            f"got {np.dtype(bank.dtype)} {bank.shape}"
        )
    return np.asarray(bank)


class BatchFeeder:
    """Host uint8 batches (gathered from memmaps) -> device arrays split along "data".

    Each process reads only its own slice of a global batch; jax assembles the global array.
    """

    def __init__(self, data, mesh: Mesh, global_batch: int, with_masks: bool = False):
        n_dev = mesh.devices.size
        self.with_masks = with_masks
        if global_batch % n_dev:
            raise ValueError(f"train.batch_size={global_batch}: expected a multiple of the {n_dev} devices")
        self.data, self.global_batch = data, global_batch
        self.sharding = batch_sharded(mesh)
        per_process = global_batch // jax.process_count()
        self.local = slice(jax.process_index() * per_process, (jax.process_index() + 1) * per_process)

    def _put(self, local_np: np.ndarray) -> jax.Array:
        global_shape = (self.global_batch,) + local_np.shape[1:]
        return jax.make_array_from_process_local_data(self.sharding, local_np, global_shape)

    def batch(self, indices_B: np.ndarray) -> dict:
        local = indices_B[self.local]
        batch = {
            "crops": self._put(np.ascontiguousarray(self.data.crops[local])),
            "targets": self._put(np.ascontiguousarray(self.data.targets[local])),
        }
        if self.with_masks:
            batch["masks"] = self._put(np.ascontiguousarray(self.data.masks[local]))
        return batch

    def mask(self, mask_B: np.ndarray) -> jax.Array:
        return self._put(np.ascontiguousarray(mask_B[self.local]))


def validation_loss(eval_step, state, feeder: BatchFeeder, n_val: int) -> float:
    """Summed squared error over the whole validation set divided by its size (per crop)."""
    B = feeder.global_batch
    sums = []
    for start in range(0, n_val, B):
        idx = np.arange(start, min(start + B, n_val))
        mask = np.zeros(B, np.float32)
        mask[: len(idx)] = 1.0
        padded = np.concatenate([idx, np.full(B - len(idx), idx[-1], idx.dtype)])
        sums.append(eval_step(state, feeder.batch(padded), feeder.mask(mask)))
    total = float(np.sum(np.asarray(jax.device_get(sums), np.float64)))
    return total / n_val
