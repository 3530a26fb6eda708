"""The "real" augmentation preset: what synthetic-only pose methods do so that renders transfer
to photographs (GDRNPP's and CosyPose's lists), per sample, jittable, inputs only.

In order, each step drawn per sample:
1. the crop window (p 0.5): shift up to +-10 % of the side and scale 0.85-1.15, as a detector's
   box would be off; borders repeat the edge pixels instead of going black;
2. occlusion: a patch of another crop of the batch pasted over this one (p 0.5, 10-35 % of the
   area: objects and clutter in front), up to three random-colour boxes (p 0.4 each, 2-12 %), and
   coarse dropout of 8 x 8 cells (p 0.3, up to 20 % of the cells);
3. photometric, the whole group with p 0.8 and then each part with its own p: brightness
   x0.3-2.0 (0.5), contrast 0.2-3.0 (0.3), saturation 0-3 (0.3), per-channel gain 0.6-1.4 (0.5),
   per-channel offset +-25/255 (0.5), sharpness 0-4 (0.3, PIL's blend with a 3x3 smoothing),
   Gaussian blur sigma 0-1.5 px at 64 px, scaled with the side (0.4), grey blend 0-1 (0.3),
   Gaussian noise sigma 0-12/255 (0.3; each sample reads its own window of one noise field).
The ranges follow GDRNPP's imgaug list, narrowed where it reaches far outside what a camera
gives (its contrast to 50, brightness to 6). `paper` stays as the reference's in augment.py.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cvmljax.data.augment import GRAY_WEIGHTS

P_WINDOW, SHIFT_FRACTION, WINDOW_SCALE = 0.5, 0.10, (0.85, 1.15)
P_PASTE, PASTE_AREA = 0.5, (0.10, 0.35)
P_BOX, BOX_AREA, N_BOXES = 0.4, (0.02, 0.12), 3
P_DROPOUT, DROPOUT_CELLS, DROPOUT_RATE = 0.3, 8, 0.2
P_PHOTOMETRIC = 0.8
BRIGHTNESS, P_BRIGHTNESS = (0.3, 2.0), 0.5
CONTRAST, P_CONTRAST = (0.2, 3.0), 0.3
SATURATION, P_SATURATION = (0.0, 3.0), 0.3
GAIN, P_GAIN = (0.6, 1.4), 0.5
OFFSET, P_OFFSET = 25.0 / 255.0, 0.5
SHARPNESS, P_SHARPNESS = (0.0, 4.0), 0.3
BLUR_SIGMA_64, P_BLUR = 1.5, 0.4
GREY, P_GREY = (0.0, 1.0), 0.3
NOISE_SIGMA, P_NOISE = 12.0 / 255.0, 0.3
BLUR_TAPS = 7


class RealParams(NamedTuple):
    """Per-sample parameters, each with a leading batch axis B (flags are bool, boxes in px)."""

    window: jax.Array
    shift_xy: jax.Array  # (B, 2) px
    scale: jax.Array
    paste: jax.Array
    paste_box: jax.Array  # (B, 4) top, left, height, width
    boxes: jax.Array  # (B, N_BOXES) bool
    box_rects: jax.Array  # (B, N_BOXES, 4)
    box_colours: jax.Array  # (B, N_BOXES, 3)
    dropout: jax.Array
    dropout_cells: jax.Array  # (B, CELLS, CELLS) bool: cells set to 0
    brightness: jax.Array  # (B,) factor, 1 where off
    contrast: jax.Array
    saturation: jax.Array
    gain: jax.Array  # (B, 3)
    offset: jax.Array  # (B, 3)
    sharpness: jax.Array
    sigma: jax.Array  # (B,) px, 0 where off
    grey: jax.Array  # (B,) blend weight of the grey image, 0 where off
    noise_sigma: jax.Array  # (B,) 0 where off
    noise_offset: jax.Array  # (B, 2) int: where the sample's S x S window starts in the batch's noise field


def _boxes(key, shape, side: int, area):
    """Random boxes (top, left, h, w) of area fraction U(area) and aspect in [0.5, 2], inside the crop."""
    k_a, k_r, k_t, k_l = jax.random.split(key, 4)
    frac = jax.random.uniform(k_a, shape, minval=area[0], maxval=area[1])
    aspect = jnp.exp(jax.random.uniform(k_r, shape, minval=jnp.log(0.5), maxval=jnp.log(2.0)))
    h = jnp.clip(jnp.round(side * jnp.sqrt(frac * aspect)), 1, side).astype(jnp.int32)
    w = jnp.clip(jnp.round(side * jnp.sqrt(frac / aspect)), 1, side).astype(jnp.int32)
    top = jnp.floor(jax.random.uniform(k_t, shape) * (side - h + 1)).astype(jnp.int32)
    left = jnp.floor(jax.random.uniform(k_l, shape) * (side - w + 1)).astype(jnp.int32)
    return jnp.stack([top, left, h, w], axis=-1)


def sample_params(key: jax.Array, batch: int, side: int, *, prob_scale: float = 1.0) -> RealParams:
    """Every sample's parameters; prob_scale multiplies every probability (0: the identity)."""
    ks = iter(jax.random.split(key, 40))

    def flag(p, shape=(batch,)):
        return jax.random.uniform(next(ks), shape) < p * prob_scale

    def unif(lo, hi, shape=(batch,)):
        return jax.random.uniform(next(ks), shape, minval=lo, maxval=hi)

    photometric = flag(P_PHOTOMETRIC)

    def on(p, shape=(batch,)):
        return flag(p, shape) & photometric.reshape(photometric.shape + (1,) * (len(shape) - 1))

    def factor(p, bounds):
        return jnp.where(on(p), unif(*bounds), 1.0)

    gain = jnp.where(on(P_GAIN)[:, None], unif(*GAIN, (batch, 3)), 1.0)
    offset = jnp.where(on(P_OFFSET)[:, None], unif(-OFFSET, OFFSET, (batch, 3)), 0.0)
    max_shift = SHIFT_FRACTION * side
    return RealParams(
        window=flag(P_WINDOW),
        shift_xy=unif(-max_shift, max_shift, (batch, 2)),
        scale=unif(*WINDOW_SCALE),
        paste=flag(P_PASTE),
        paste_box=_boxes(next(ks), (batch,), side, PASTE_AREA),
        boxes=flag(P_BOX, (batch, N_BOXES)),
        box_rects=_boxes(next(ks), (batch, N_BOXES), side, BOX_AREA),
        box_colours=unif(0.0, 1.0, (batch, N_BOXES, 3)),
        dropout=flag(P_DROPOUT),
        dropout_cells=jax.random.uniform(next(ks), (batch, DROPOUT_CELLS, DROPOUT_CELLS))
        < unif(0.0, DROPOUT_RATE)[:, None, None],
        brightness=factor(P_BRIGHTNESS, BRIGHTNESS),
        contrast=factor(P_CONTRAST, CONTRAST),
        saturation=factor(P_SATURATION, SATURATION),
        gain=gain,
        offset=offset,
        sharpness=factor(P_SHARPNESS, SHARPNESS),
        sigma=jnp.where(on(P_BLUR), unif(0.0, BLUR_SIGMA_64 * side / 64.0), 0.0),
        grey=jnp.where(on(P_GREY), unif(*GREY), 0.0),
        noise_sigma=jnp.where(on(P_NOISE), unif(0.0, NOISE_SIGMA), 0.0),
        noise_offset=jax.random.randint(next(ks), (batch, 2), 0, side + 1),
    )


def _gray(x):
    return jnp.sum(x * jnp.asarray(GRAY_WEIGHTS, x.dtype)[None, None, :], axis=-1, keepdims=True)


def _in_box(side: int, box):
    r, c = jnp.arange(side)[:, None], jnp.arange(side)[None, :]
    return (r >= box[0]) & (r < box[0] + box[2]) & (c >= box[1]) & (c < box[1] + box[3])


def _window(x, shift_xy, scale):
    """Bilinear resampling of a shifted, scaled window; outside the crop the edge pixels repeat."""
    side = x.shape[0]
    centre = (side - 1) / 2.0
    out = jnp.arange(side, dtype=jnp.float32)

    def weights(shift):
        src = jnp.clip(centre + (out - centre - shift) / scale, 0.0, side - 1.0)
        return jnp.maximum(0.0, 1.0 - jnp.abs(src[:, None] - out[None, :]))

    hp = jax.lax.Precision.HIGHEST
    y = jnp.einsum("hi,iwc->hwc", weights(shift_xy[1]), x, precision=hp)
    return jnp.einsum("wj,hjc->hwc", weights(shift_xy[0]), y, precision=hp)


def _separable(x, taps):
    half = taps.shape[0] // 2
    h, w, _ = x.shape
    padded = jnp.pad(x, ((half, half), (half, half), (0, 0)), mode="edge")
    rows = sum(taps[k] * padded[k : k + h] for k in range(taps.shape[0]))  # taps[k] is a scalar
    return sum(taps[k] * rows[:, k : k + w] for k in range(taps.shape[0]))


def _blur(x, sigma):
    t = jnp.arange(BLUR_TAPS, dtype=jnp.float32) - BLUR_TAPS // 2
    taps = jnp.exp(-0.5 * (t / jnp.maximum(sigma, 1e-3)) ** 2)
    return jnp.where(sigma > 0, _separable(x, taps / jnp.sum(taps)), x)


def _sharpness(x, factor):
    """PIL's ImageEnhance.Sharpness: blend with its 3x3 smoothing (centre 5, others 1) by factor."""
    smooth = _separable(x, jnp.array([1.0, 1.0, 1.0]) / 3.0)  # close to PIL's kernel, separable
    smooth = (9.0 * smooth + 4.0 * x) / 13.0  # PIL: centre weight 5 of 13
    return jnp.clip(smooth + factor * (x - smooth), 0.0, 1.0)


def _apply_one(x, other, noise_field, p: RealParams):
    side = x.shape[0]
    x = jnp.where(p.window, _window(x, p.shift_xy, p.scale), x)
    x = jnp.where(p.paste & _in_box(side, p.paste_box)[:, :, None], other, x)
    for k in range(N_BOXES):
        x = jnp.where(p.boxes[k] & _in_box(side, p.box_rects[k])[:, :, None], p.box_colours[k][None, None, :], x)
    cells = jnp.repeat(jnp.repeat(p.dropout_cells, -(-side // DROPOUT_CELLS), 0), -(-side // DROPOUT_CELLS), 1)
    x = jnp.where(p.dropout & cells[:side, :side, None], 0.0, x)
    x = jnp.clip(x * p.brightness, 0.0, 1.0)
    x = jnp.clip(p.contrast * x + (1.0 - p.contrast) * jnp.mean(_gray(x)), 0.0, 1.0)
    x = jnp.clip(p.saturation * x + (1.0 - p.saturation) * _gray(x), 0.0, 1.0)
    x = jnp.clip(x * p.gain[None, None, :] + p.offset[None, None, :], 0.0, 1.0)
    x = jnp.where(p.sharpness != 1.0, _sharpness(x, p.sharpness), x)
    x = _blur(x, p.sigma)
    x = (1.0 - p.grey) * x + p.grey * _gray(x)
    noise = jax.lax.dynamic_slice(noise_field, (p.noise_offset[0], p.noise_offset[1], 0), x.shape)
    x = x + p.noise_sigma * noise
    return jnp.clip(x, 0.0, 1.0)


@jax.jit
def apply_params(images_BxSxSx3: jax.Array, params: RealParams, noise_field_2Sx2Sx3: jax.Array | None = None):
    """Applies per-sample parameters; a sample's pasted patch comes from the next sample of the
    batch, its noise from its own window of one 2S x 2S standard normal field per batch (drawing
    B x S x S x 3 normals cost more than the rest of the augmentation together)."""
    x = images_BxSxSx3.astype(jnp.float32)
    side = x.shape[1]
    if noise_field_2Sx2Sx3 is None:
        noise_field_2Sx2Sx3 = jnp.zeros((2 * side, 2 * side, 3), jnp.float32)
    return jax.vmap(_apply_one, in_axes=(0, 0, None, 0))(x, jnp.roll(x, 1, axis=0), noise_field_2Sx2Sx3, params)


def augment_batch(
    key: jax.Array, images_BxSxSx3: jax.Array, *, prob_scale: float = 1.0, keep_window: bool = False
) -> jax.Array:
    """Augmented copies of float images in [0, 1] (jittable). keep_window: leave out step 1 (the
    window's shift and scale), so each copy still shows its crop's box; the other draws are unchanged."""
    batch, side = images_BxSxSx3.shape[0], images_BxSxSx3.shape[1]
    if images_BxSxSx3.shape[2] != side:
        raise ValueError(f"augment_real.augment_batch: expected square images BxSxSx3, got {images_BxSxSx3.shape}")
    k_params, k_noise = jax.random.split(key)
    noise = jax.random.normal(k_noise, (2 * side, 2 * side, 3), jnp.float32)
    params = sample_params(k_params, batch, side, prob_scale=prob_scale)
    if keep_window:
        params = params._replace(window=jnp.zeros_like(params.window))
    return apply_params(images_BxSxSx3, params, noise)
