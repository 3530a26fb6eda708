"""Latents of augmented copies of the training crops: what the heads learn the encoder's drift from.

The autoencoder trains on augmented crops against clean targets, so it learns to map a crop with
a shifted window, an occluder or another exposure close to the clean crop's latent, but not all
the way: on photographs the latents drift further (docs/experiments.md, Real LM-O). The rotation MLP
is fitted on the clean training latents and never sees that drift. These
functions encode `copies` augmented versions of every crop through the frozen encoder, each
drawn by the autoencoder's own training input (cvmljax.training.train.augment_inputs: the same preset,
probabilities and background replacement), so that a read-out can be fitted on the clean
latents and their augmented copies together (`heads.augmented_copies`; docs/method.md, Heads and KNN).

Arrays in, arrays out; the same seed gives the same copies.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cvmljax.core.config import TrainConfig
from cvmljax.training import train as train_lib


class AugmentedLatentsError(ValueError):
    """Bad input to augmented_latents, in one line."""


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _augment_encode(
    graphdef, train_cfg: TrainConfig, keep_window: bool, state, key, crops_BxSxSx3, masks_BxSxS, backgrounds
):
    model = nnx.merge(graphdef, state)
    crops = train_lib.augment_inputs(
        train_cfg, key, train_lib.to_unit_float(crops_BxSxSx3), masks_BxSxS, backgrounds, keep_window=keep_window
    )
    mu, _ = model.encode(crops, train=False)
    return mu.astype(jnp.float32)


def augmented_latents(
    model,
    train_cfg: TrainConfig,
    crops_NxSxSx3,
    *,
    copies: int,
    seed: int,
    masks_NxSxS=None,
    backgrounds=None,
    keep_window: bool = False,
) -> np.ndarray:
    """mu (copies, N, L) float32 of `copies` augmented versions of each uint8 crop (N, S, S, 3)
    (a NumPy array or a shards LazyArray, any array indexable by an index array).

    model: an nnx autoencoder or its (graphdef, state) pair, used in inference mode. Each copy
    visits the crops in its own random order in batches of train_cfg.batch_size (the last one
    padded with rows from the start of that order), so a patch pasted from "another crop of the
    batch" comes from a random crop, as in training. masks (N, S, S) uint8 and backgrounds
    (P, S, S, 3) uint8: needed when train_cfg.background_prob > 0. keep_window: the preset's window
    shift and scale left out (train.augment_inputs), so every copy keeps its crop's box: the copies
    that the heads reading the box (centre MLP, depth KNN) can fit on.
    """
    graphdef, state = model if isinstance(model, tuple) else nnx.split(model)
    crops = crops_NxSxSx3  # rows are read batch by batch: a shards LazyArray is never loaded whole
    shape, dtype = tuple(crops.shape), np.dtype(crops.dtype)
    if len(shape) != 4 or shape[1] != shape[2] or shape[3] != 3 or dtype != np.uint8:
        raise AugmentedLatentsError(f"augmented_latents: expected uint8 crops (N, S, S, 3), got {dtype} {shape}")
    n = shape[0]
    if n == 0 or copies < 1:
        raise AugmentedLatentsError(f"augmented_latents: need crops and copies >= 1, got {n} crops and {copies} copies")
    with_bg = train_cfg.background_prob > 0
    if with_bg and (masks_NxSxS is None or backgrounds is None):
        raise AugmentedLatentsError(
            "augmented_latents: train.background_prob > 0 needs the crops' masks and backgrounds"
        )
    masks = masks_NxSxS if with_bg else None
    bank = jnp.asarray(backgrounds, jnp.uint8) if with_bg else None
    batch = int(min(train_cfg.batch_size, n))
    base = jax.random.key(int(seed))
    out = None
    for c in range(copies):
        order = np.random.default_rng([int(seed), c]).permutation(n)
        padded = np.concatenate([order, order[: (-n) % batch]])
        for b, start in enumerate(range(0, len(padded), batch)):
            rows = padded[start : start + batch]
            key = jax.random.fold_in(jax.random.fold_in(base, c), b)
            mu = _augment_encode(
                graphdef, train_cfg, bool(keep_window), state, key, jnp.asarray(np.asarray(crops[rows], np.uint8)),
                None if masks is None else jnp.asarray(np.asarray(masks[rows], np.uint8)), bank,
            )  # fmt: skip
            mu = np.asarray(mu)
            if out is None:
                out = np.empty((copies, n, mu.shape[1]), np.float32)
            keep = start + np.arange(len(rows)) < n  # the padding rows are dropped
            out[c, rows[keep]] = mu[keep]
    return out
