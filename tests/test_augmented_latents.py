"""Augmented latents: the autoencoder's own training input, encoded by the frozen encoder."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from flax import nnx

from cvmljax.core import config
from cvmljax.nn import models
from cvmljax.training import augmented_latents, encode


@pytest.fixture(scope="module")
def tiny_model():
    return models.build_autoencoder(config.tiny().model, nnx.Rngs(0))


def _crops(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(n, 32, 32, 3), dtype=np.uint8)


def _train(**changes) -> config.TrainConfig:
    return dataclasses.replace(config.tiny().train, batch_size=4, **changes)


def test_without_augmentation_every_copy_is_the_clean_latent(tiny_model):
    # 11 crops in batches of 4: shuffled, padded and put back in place, row for row.
    crops = _crops(11)
    mu = augmented_latents.augmented_latents(tiny_model, _train(augment=False), crops, copies=3, seed=0)
    clean = encode.encode_shards(tiny_model, crops, batch_size=4)
    assert mu.shape == (3, 11, 8) and mu.dtype == np.float32
    for copy in mu:
        np.testing.assert_allclose(copy, clean, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("preset", ["real", "paper"])
def test_augmented_copies_differ_from_the_clean_latent_and_from_each_other(tiny_model, preset):
    crops = _crops(9, seed=1)
    cfg = _train(augment=True, augment_preset=preset, augment_prob=1.0)
    mu = augmented_latents.augmented_latents(tiny_model, cfg, crops, copies=2, seed=0)
    clean = encode.encode_shards(tiny_model, crops, batch_size=4)
    moved = np.abs(mu - clean[None]).max(axis=2)  # (copies, N)
    assert (moved > 1e-4).mean() > 0.5  # most crops drew some change
    assert np.abs(mu[0] - mu[1]).max() > 1e-4
    # The same seed gives the same copies; another seed others.
    again = augmented_latents.augmented_latents(tiny_model, cfg, crops, copies=2, seed=0)
    np.testing.assert_array_equal(again, mu)
    other = augmented_latents.augmented_latents(tiny_model, cfg, crops, copies=2, seed=1)
    assert np.abs(other - mu).max() > 1e-4


def test_background_replacement_needs_masks_and_patches(tiny_model):
    cfg = _train(augment=False, background_prob=1.0)
    crops = _crops(4)
    with pytest.raises(augmented_latents.AugmentedLatentsError, match="masks and backgrounds"):
        augmented_latents.augmented_latents(tiny_model, cfg, crops, copies=1, seed=0)
    masks = np.zeros((4, 32, 32), np.uint8)
    masks[:, 8:24, 8:24] = 1
    bank = np.full((2, 32, 32, 3), 200, np.uint8)
    mu = augmented_latents.augmented_latents(
        tiny_model, cfg, crops, copies=1, seed=0, masks_NxSxS=masks, backgrounds=bank
    )
    clean = encode.encode_shards(tiny_model, crops, batch_size=4)
    assert np.abs(mu[0] - clean).max() > 1e-4  # the surroundings were replaced


@pytest.mark.parametrize(
    "crops, copies, match",
    [
        (np.zeros((2, 32, 32, 3), np.float32), 1, "uint8 crops"),
        (np.zeros((0, 32, 32, 3), np.uint8), 1, "need crops"),
        (np.zeros((2, 32, 32, 3), np.uint8), 0, "copies >= 1"),
    ],
)
def test_bad_input_is_refused_in_one_line(tiny_model, crops, copies, match):
    with pytest.raises(augmented_latents.AugmentedLatentsError, match=match):
        augmented_latents.augmented_latents(tiny_model, _train(), crops, copies=copies, seed=0)
