"""Background replacement on the device: "render and paste" without rendering.

Per sample with probability p, the crop's object (its visible mask, cut like the crop by prep)
is composited over a photo patch of the shard folder's bank (`backgrounds.npy`), the patch
mirrored left-right and/or top-bottom at random: out = m x + (1 - m) patch, m in [0, 1] (soft
at the edges where prep scaled the mask). The object's pixels (m = 1) stay exactly as they were;
occluders in front of the object are outside the visible mask, so they are replaced too and
leave the object's occlusion holes filled with photograph. Inputs only, never targets; it runs
before the augmentation preset, so the window shift and the photometric changes apply to the
composite as they would to a photograph. Off (p = 0) by default: `train.background_prob`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class BackgroundParams(NamedTuple):
    """Per-sample parameters, leading batch axis B."""

    replace: jax.Array  # (B,) bool
    index: jax.Array  # (B,) int32 patch of the bank
    flip_lr: jax.Array  # (B,) bool
    flip_ud: jax.Array  # (B,) bool


def sample_params(key: jax.Array, batch: int, n_backgrounds: int, prob: float) -> BackgroundParams:
    k_on, k_idx, k_lr, k_ud = jax.random.split(key, 4)
    return BackgroundParams(
        replace=jax.random.uniform(k_on, (batch,)) < prob,
        index=jax.random.randint(k_idx, (batch,), 0, n_backgrounds),
        flip_lr=jax.random.bernoulli(k_lr, 0.5, (batch,)),
        flip_ud=jax.random.bernoulli(k_ud, 0.5, (batch,)),
    )


def _one(x, mask, patch, replace, flip_lr, flip_ud):
    patch = jnp.where(flip_lr, patch[:, ::-1], patch)
    patch = jnp.where(flip_ud, patch[::-1], patch)
    m = mask[:, :, None]
    return jnp.where(replace, m * x + (1.0 - m) * patch, x)


def _float(patches):
    return patches.astype(jnp.float32) / 255.0 if jnp.issubdtype(patches.dtype, jnp.integer) else patches


@jax.jit
def apply_params(images_BxSxSx3, masks_BxSxS, backgrounds_PxSxSx3, params: BackgroundParams):
    """Float images in [0, 1], float masks in [0, 1], uint8 (or float in [0, 1]) patches."""
    patches = _float(backgrounds_PxSxSx3[params.index])
    return jax.vmap(_one)(images_BxSxSx3, masks_BxSxS, patches, params.replace, params.flip_lr, params.flip_ud)


def replace_backgrounds(key: jax.Array, images_BxSxSx3, masks_uint8_BxSxS, backgrounds_PxSxSx3, prob: float):
    """Composited copies of float images in [0, 1] (jittable); masks uint8 0-255 as in the shards."""
    batch, side = images_BxSxSx3.shape[0], images_BxSxSx3.shape[1]
    if masks_uint8_BxSxS.shape != (batch, side, side):
        raise ValueError(
            f"background.replace_backgrounds: masks of shape {masks_uint8_BxSxS.shape}, expected {(batch, side, side)}"
        )
    if backgrounds_PxSxSx3.ndim != 4 or tuple(backgrounds_PxSxSx3.shape[1:]) != (side, side, 3):
        raise ValueError(
            f"background.replace_backgrounds: background patches of shape {backgrounds_PxSxSx3.shape}, "
            f"expected (P, {side}, {side}, 3) to match the crops"
        )
    params = sample_params(key, batch, backgrounds_PxSxSx3.shape[0], prob)
    masks = masks_uint8_BxSxS.astype(jnp.float32) / 255.0
    return apply_params(images_BxSxSx3.astype(jnp.float32), masks, backgrounds_PxSxSx3, params)
