"""Jittable per-sample augmentation of the autoencoder's INPUT crops (SPEC section 4, Table 2).

Each augmentation is applied to each sample independently with probability `prob`, in the
reference's order: ColorJitter, GaussianBlur, RandomAffine, then (optionally) RandomErasing.
The reference (torchvision) draws one set of parameters per batch; we draw them per sample.

Formulas follow torchvision's tensor functional ops on float images in [0, 1]:
- brightness: clip(f * x); contrast: clip(f * x + (1 - f) * mean(gray(x))); saturation:
  clip(f * x + (1 - f) * gray(x)), gray = 0.2989 R + 0.587 G + 0.114 B. Like torchvision's
  ColorJitter, the three are applied in a random order, drawn per sample (no hue).
- GaussianBlur: 5x5 kernel, one sigma ~ U[0.1, 1.2] for both axes, reflect padding.
- RandomAffine: no rotation or shear, scale ~ U[0.9, 1.1] about the image centre, translation
  ~ U[-10 %, +10 %] of the side rounded to whole pixels (as torchvision does). We resample
  bilinearly (torchvision's default is nearest) with zero fill outside the image.
- RandomErasing (off by default): torchvision's defaults, p = 0.5 (`erasing_prob`), area
  fraction U[0.02, 0.33], log-uniform aspect in [0.3, 3.3], value 0, up to 10 attempts to fit
  the box in the image (none fitting -> no erasing).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

BRIGHTNESS = (0.4, 2.3)
CONTRAST = (0.4, 2.3)
SATURATION = (0.8, 1.2)
BLUR_KERNEL = 5
BLUR_SIGMA = (0.1, 1.2)
TRANSLATE_FRACTION = 0.1
SCALE = (0.9, 1.1)
ERASE_SCALE = (0.02, 0.33)
ERASE_RATIO = (0.3, 3.3)
ERASE_ATTEMPTS = 10
GRAY_WEIGHTS = (0.2989, 0.587, 0.114)


class AugmentParams(NamedTuple):
    """Per-sample parameters, each with a leading batch axis B."""

    jitter: jax.Array  # (B,) bool: apply ColorJitter
    brightness: jax.Array  # (B,) factor
    contrast: jax.Array  # (B,) factor
    saturation: jax.Array  # (B,) factor
    jitter_order: jax.Array  # (B, 3) int: a permutation of (0 brightness, 1 contrast, 2 saturation)
    blur: jax.Array  # (B,) bool: apply GaussianBlur
    sigma: jax.Array  # (B,) px
    affine: jax.Array  # (B,) bool: apply RandomAffine
    translate_xy: jax.Array  # (B, 2) whole px, (dx, dy)
    scale: jax.Array  # (B,)
    erase: jax.Array  # (B,) bool: apply RandomErasing (False where no box fitted)
    erase_box: jax.Array  # (B, 4) int: top row, left column, height, width in px


def _uniform(key, shape, bounds):
    return jax.random.uniform(key, shape, jnp.float32, bounds[0], bounds[1])


def _erase_boxes(key, batch: int, side: int):
    """torchvision RandomErasing.get_params, vectorised over batch and its 10 attempts."""
    k_area, k_ratio, k_i, k_j = jax.random.split(key, 4)
    shape = (batch, ERASE_ATTEMPTS)
    area = side * side * _uniform(k_area, shape, ERASE_SCALE)
    aspect = jnp.exp(_uniform(k_ratio, shape, (math.log(ERASE_RATIO[0]), math.log(ERASE_RATIO[1]))))
    h = jnp.round(jnp.sqrt(area * aspect)).astype(jnp.int32)
    w = jnp.round(jnp.sqrt(area / aspect)).astype(jnp.int32)
    fits = (h < side) & (w < side)
    # randint(0, side - h + 1): a uniform draw scaled to the attempt's own range
    top = jnp.floor(jax.random.uniform(k_i, shape) * (side - h + 1)).astype(jnp.int32)
    left = jnp.floor(jax.random.uniform(k_j, shape) * (side - w + 1)).astype(jnp.int32)
    first = jnp.argmax(fits, axis=1)

    def pick(a):
        return jnp.take_along_axis(a, first[:, None], axis=1)[:, 0]

    box = jnp.stack([pick(top), pick(left), pick(h), pick(w)], axis=1)
    return jnp.any(fits, axis=1), box


@functools.partial(jax.jit, static_argnums=(1, 2), static_argnames=("random_erasing",))
def sample_params(
    key: jax.Array, batch: int, side: int, *, prob: float = 0.3, random_erasing: bool = False, erasing_prob: float = 0.5
) -> AugmentParams:
    """Draws every sample's augmentation parameters for a batch of `side` x `side` images."""
    keys = jax.random.split(key, 12)

    def apply(k, p):
        return jax.random.uniform(k, (batch,)) < p

    max_shift = TRANSLATE_FRACTION * side
    erase_fits, erase_box = _erase_boxes(keys[11], batch, side)
    return AugmentParams(
        jitter=apply(keys[0], prob),
        brightness=_uniform(keys[1], (batch,), BRIGHTNESS),
        contrast=_uniform(keys[2], (batch,), CONTRAST),
        saturation=_uniform(keys[3], (batch,), SATURATION),
        jitter_order=jnp.argsort(jax.random.uniform(keys[4], (batch, 3)), axis=1).astype(jnp.int32),
        blur=apply(keys[5], prob),
        sigma=_uniform(keys[6], (batch,), BLUR_SIGMA),
        affine=apply(keys[7], prob),
        translate_xy=jnp.round(_uniform(keys[8], (batch, 2), (-max_shift, max_shift))),
        scale=_uniform(keys[9], (batch,), SCALE),
        erase=apply(keys[10], erasing_prob if random_erasing else 0.0) & erase_fits,
        erase_box=erase_box,
    )


def _gray(x_HxWx3):
    w = jnp.asarray(GRAY_WEIGHTS, x_HxWx3.dtype)
    return jnp.sum(x_HxWx3 * w[None, None, :], axis=-1, keepdims=True)


def _blend(x, other, factor):
    return jnp.clip(factor * x + (1.0 - factor) * other, 0.0, 1.0)


def _color_jitter(x_HxWx3, brightness, contrast, saturation, order_3):
    ops = (
        lambda x: jnp.clip(brightness * x, 0.0, 1.0),
        lambda x: _blend(x, jnp.mean(_gray(x)), contrast),
        lambda x: _blend(x, _gray(x), saturation),
    )
    x = x_HxWx3
    for step in range(3):
        x = jax.lax.switch(order_3[step], ops, x)
    return x


def _gaussian_blur(x_HxWx3, sigma):
    half = BLUR_KERNEL // 2
    taps = jnp.exp(-0.5 * (jnp.arange(-half, half + 1, dtype=jnp.float32) / sigma) ** 2)
    taps = taps / jnp.sum(taps)
    h, w, _ = x_HxWx3.shape
    padded = jnp.pad(x_HxWx3, ((half, half), (half, half), (0, 0)), mode="reflect")
    rows = sum(taps[k] * padded[k : k + h] for k in range(BLUR_KERNEL))
    return sum(taps[k] * rows[:, k : k + w] for k in range(BLUR_KERNEL))


def _resample_matrix(side, shift, scale):
    """(side, side) bilinear weights: output index i reads input c + (i - c - shift) / scale."""
    centre = (side - 1) / 2.0
    out = jnp.arange(side, dtype=jnp.float32)
    src = centre + (out - centre - shift) / scale
    return jnp.maximum(0.0, 1.0 - jnp.abs(src[:, None] - out[None, :]))


def _affine(x_HxWx3, translate_xy, scale):
    h, w, _ = x_HxWx3.shape
    rows = _resample_matrix(h, translate_xy[1], scale)
    cols = _resample_matrix(w, translate_xy[0], scale)
    hp = jax.lax.Precision.HIGHEST
    y = jnp.einsum("hi,iwc->hwc", rows, x_HxWx3, precision=hp)
    return jnp.einsum("wj,hjc->hwc", cols, y, precision=hp)


def _erase(x_HxWx3, box_4):
    h, w, _ = x_HxWx3.shape
    r = jnp.arange(h)[:, None]
    c = jnp.arange(w)[None, :]
    inside = (r >= box_4[0]) & (r < box_4[0] + box_4[2]) & (c >= box_4[1]) & (c < box_4[1] + box_4[3])
    return jnp.where(inside[:, :, None], 0.0, x_HxWx3)


def _apply_one(x, p: AugmentParams):
    x = jnp.where(p.jitter, _color_jitter(x, p.brightness, p.contrast, p.saturation, p.jitter_order), x)
    x = jnp.where(p.blur, _gaussian_blur(x, p.sigma), x)
    x = jnp.where(p.affine, _affine(x, p.translate_xy, p.scale), x)
    x = jnp.where(p.erase, _erase(x, p.erase_box), x)
    return jnp.clip(x, 0.0, 1.0)


@jax.jit
def apply_params(images_BxSxSx3: jax.Array, params: AugmentParams) -> jax.Array:
    """Applies per-sample parameters; samples whose flags are all False come back unchanged."""
    return jax.vmap(_apply_one)(images_BxSxSx3.astype(jnp.float32), params)


def augment_batch(
    key: jax.Array,
    images_BxSxSx3: jax.Array,
    *,
    prob: float = 0.3,
    random_erasing: bool = False,
    erasing_prob: float = 0.5,
    keep_window: bool = False,
) -> jax.Array:
    """Augmented copies of float images in [0, 1] (jittable; prob and flags may be static).
    keep_window: no affine step (the window's shift and scale), so each copy still shows its
    crop's box; the other draws are unchanged."""
    batch, side = images_BxSxSx3.shape[0], images_BxSxSx3.shape[1]
    if images_BxSxSx3.shape[2] != side:
        raise ValueError(f"augment_batch: expected square images BxSxSx3, got {images_BxSxSx3.shape}")
    params = sample_params(key, batch, side, prob=prob, random_erasing=random_erasing, erasing_prob=erasing_prob)
    if keep_window:
        params = params._replace(affine=jnp.zeros_like(params.affine))
    return apply_params(images_BxSxSx3, params)
