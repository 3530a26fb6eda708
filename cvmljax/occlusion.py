"""Occluders that cut one side off the object, so that its visible box shrinks, and the crop re-cut.

Why: on LM-O a fifth to a half of each object's instances are less than 70 % visible, against
about a tenth in our rendered training scenes. An occluder in front of the object does not only
hide pixels: it shrinks the visible box (bbox_visib) that the crop is cut around and that the
depth KNN and the centre MLP read. The `real` augmentation's pasted patches, boxes and dropout
hide pixels inside a box that stays the same, so the read-outs never see a box that an occluder
shrank; on the synthetic validation crops given such an occluder the preset's depth KNN is off by
~17 % of t_z (README, Real LM-O images). Here each crop gets an occluder over one side of its
visible object (left, right, top or bottom, 15-60 % of the object's extent that way, over a band
as long as the object plus a margin), the visible mask loses those pixels, the new visible box is
taken from what is left, and the crop is re-cut around that box by the crop rule (square, side
max(w, h), centred), so copy and box agree as a test crop and its bbox_visib would.

Edges of the new box that the occluder did not move keep the exact original box's values; the
moved ones come from the mask at the crop's resolution (1 px of the crop is side / S px of the
image). A cut that would leave less than MIN_VISIBLE of the visible pixels is not made: that copy
keeps its crop and box. The occluder's pixels are another crop's of the batch, at the same place;
where the window leaves the crop, the edge pixels repeat (the photo-patch background, where the
heads' copies use one, covers both). Jittable, per sample, inputs only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

FRACTION = (0.15, 0.60)  # of the visible object's extent across the cut
BAND_MARGIN = 0.3  # the occluder's band reaches this fraction of the object's longer extent beyond it
MIN_VISIBLE = 0.2  # a cut leaving less of the visible mask is not made


def _extent(visible_SxS):
    """(row min, row max, col min, col max) float32 of a boolean mask; the whole crop when empty."""
    side = visible_SxS.shape[0]
    idx = jnp.arange(side, dtype=jnp.float32)
    rows, cols = visible_SxS.any(axis=1), visible_SxS.any(axis=0)
    empty = ~rows.any()
    lo = lambda on: jnp.where(empty, 0.0, jnp.min(jnp.where(on, idx, side)))  # noqa: E731
    hi = lambda on: jnp.where(empty, side - 1.0, jnp.max(jnp.where(on, idx, -1.0)))  # noqa: E731
    return lo(rows), hi(rows), lo(cols), hi(cols)


def _resample(x_SxSxC, a_xy, b_xy):
    """Bilinear x' (S, S, C): output pixel j reads the input at a * j + b along each axis (the edge
    pixels repeat outside)."""
    side = x_SxSxC.shape[0]
    out = jnp.arange(side, dtype=jnp.float32)

    def weights(a, b):
        src = jnp.clip(a * out + b, 0.0, side - 1.0)
        return jnp.maximum(0.0, 1.0 - jnp.abs(src[:, None] - out[None, :]))

    hp = jax.lax.Precision.HIGHEST
    y = jnp.einsum("hi,iwc->hwc", weights(a_xy[1], b_xy[1]), x_SxSxC, precision=hp)
    return jnp.einsum("wj,hjc->hwc", weights(a_xy[0], b_xy[0]), y, precision=hp)


def _occlude_one(key, x, other, mask, box, window):
    side = x.shape[0]
    visible = mask > 127.5
    rmin, rmax, cmin, cmax = _extent(visible)
    k_side, k_frac = jax.random.split(key)
    which = jax.random.randint(k_side, (), 0, 4)
    f = jax.random.uniform(k_frac, (), jnp.float32, *FRACTION)
    r = jnp.arange(side, dtype=jnp.float32)[:, None]
    c = jnp.arange(side, dtype=jnp.float32)[None, :]
    pad = BAND_MARGIN * jnp.maximum(rmax - rmin, cmax - cmin) + 2.0
    rows_band = (r >= rmin - pad) & (r <= rmax + pad)
    cols_band = (c >= cmin - pad) & (c <= cmax + pad)
    cuts = jnp.stack(
        [
            (c < cmin + f * (cmax - cmin)) & rows_band,  # from the left
            (c > cmax - f * (cmax - cmin)) & rows_band,  # from the right
            (r < rmin + f * (rmax - rmin)) & cols_band,  # from the top
            (r > rmax - f * (rmax - rmin)) & cols_band,  # from the bottom
        ]
    )
    occluder = cuts[which]
    left = visible & ~occluder
    made = left.sum() >= MIN_VISIBLE * jnp.maximum(visible.sum(), 1)
    occluder = occluder & made
    left = jnp.where(made, left, visible)
    x = jnp.where(occluder[:, :, None], other, x)
    mask = jnp.where(occluder, 0.0, mask)

    # The new visible box in image px: unmoved edges exact, moved ones from the crop's pixels.
    rmin2, rmax2, cmin2, cmax2 = _extent(left)
    x0, y0, win = window[0], window[1], window[2]
    px = win / side  # image px per crop px
    to_x = lambda u: x0 - 0.5 + (u + 0.5) * px  # noqa: E731  (cvmljax.crop's pixel-centre rule)
    to_y = lambda v: y0 - 0.5 + (v + 0.5) * px  # noqa: E731
    x_lo = jnp.where(cmin2 > cmin, to_x(cmin2), box[0])
    x_hi = jnp.where(cmax2 < cmax, to_x(cmax2), box[0] + box[2])
    y_lo = jnp.where(rmin2 > rmin, to_y(rmin2), box[1])
    y_hi = jnp.where(rmax2 < rmax, to_y(rmax2), box[1] + box[3])
    new_box = jnp.stack([x_lo, y_lo, x_hi - x_lo, y_hi - y_lo])

    # Re-cut by the crop rule (cvmljax.crop.square_window): output pixel j of the new window is
    # the image point (j + 0.5) s' / S + x0' - 0.5, which is old-crop pixel a j + b.
    s_new = jnp.maximum(new_box[2], new_box[3])
    x0_new = new_box[0] + 0.5 * (new_box[2] - s_new)
    y0_new = new_box[1] + 0.5 * (new_box[3] - s_new)
    a = s_new / win
    b = jnp.stack([0.5 * a + (x0_new - x0) / px - 0.5, 0.5 * a + (y0_new - y0) / px - 0.5])
    a2 = jnp.stack([a, a])
    x = _resample(x, a2, b)
    mask = _resample(mask[:, :, None], a2, b)[:, :, 0]
    return x, mask, new_box, made


@jax.jit
def occlude_side(key, crops_BxSxSx3, masks_BxSxS, boxes_Bx4, windows_Bx3):
    """(crops (B, S, S, 3) float32, masks (B, S, S) float32 0-255, boxes (B, 4) px, made (B,) bool).

    crops: float images in [0, 1]; masks: the visible masks, uint8 0-255 as in the shards (or
    float on that scale); boxes: each crop's box [x, y, w, h] in image px (crop_box); windows: its
    window (x0, y0, side) in image px (crop_window). Each sample gets an occluder over one side of
    its visible object, its crop re-cut around the new visible box, and that box (the module doc).
    made is False where the cut was not made (that crop, mask and box come back as they were, the
    crop resampled at the identity).
    """
    crops = jnp.asarray(crops_BxSxSx3, jnp.float32)
    masks = jnp.asarray(masks_BxSxS, jnp.float32)
    boxes = jnp.asarray(boxes_Bx4, jnp.float32)
    windows = jnp.asarray(windows_Bx3, jnp.float32)
    keys = jax.random.split(key, crops.shape[0])
    others = jnp.roll(crops, 1, axis=0)
    return jax.vmap(_occlude_one)(keys, crops, others, masks, boxes, windows)
