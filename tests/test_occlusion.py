"""Occluders that shrink the visible box, and the crop re-cut around it (cvmljax.occlusion)."""

from __future__ import annotations

import jax
import numpy as np

from cvmljax import crop, occlusion

S = 64
COLOURS = np.array([[220, 30, 30], [30, 200, 40], [40, 60, 230], [230, 210, 40]], np.uint8)


def _rectangle_crops(n: int):
    """n crops of one 240 x 240 image each: a flat rectangle of its own colour (the object, x
    60..139, y 80..129) on a dark background, with BOP's box and its window, the mask cut alike."""
    box = np.array([60.0, 80.0, 79.0, 49.0])  # BOP: w = x_max - x_min
    window = crop.square_window(box)
    mask_full = np.zeros((240, 240), np.uint8)
    mask_full[80:130, 60:140] = 255
    crops, masks = [], []
    for j in range(n):
        image = np.full((240, 240, 3), 20, np.uint8)
        image[mask_full > 0] = COLOURS[j % len(COLOURS)]
        crops.append(crop.crop_and_resize(image, window, S))
        masks.append(crop.cut_mask(mask_full, window, S))
    return np.stack(crops), np.stack(masks), np.tile(box, (n, 1)), np.tile(np.array(window), (n, 1))


def _occlude(seed: int, n: int = 32):
    crops, masks, boxes, windows = _rectangle_crops(n)
    out = occlusion.occlude_side(jax.random.key(seed), crops / 255.0, masks, boxes, windows)
    return (crops, masks, boxes, windows), tuple(np.asarray(a) for a in out)


def test_one_side_cut_shrinks_the_box_and_leaves_the_other_edges_exact():
    (_, _, boxes, _), (_, _, new, made) = _occlude(0)
    assert made.all()  # a rectangle keeps >= 40 % of itself under any cut
    edges = lambda b: np.stack([b[:, 0], b[:, 1], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]], 1)  # noqa: E731
    old, cut = edges(boxes), edges(new.astype(np.float64))
    moved = np.abs(cut - old) > 1e-3
    assert (moved.sum(axis=1) == 1).all()  # exactly one edge moved, the other three exact
    np.testing.assert_allclose(cut[~moved], old[~moved], atol=1e-4)
    # Inside the old box, by 15-60 % of its extent across the cut (one crop pixel of slack).
    extent = np.stack([boxes[:, 2], boxes[:, 3], boxes[:, 2], boxes[:, 3]], 1)
    shift = np.abs(cut - old)[moved] / extent[moved]
    px = (boxes[0, 2] / S) / boxes[0, 3]  # one crop pixel of the shorter side, relative
    assert shift.min() >= occlusion.FRACTION[0] - px and shift.max() <= occlusion.FRACTION[1] + 2 * px
    # Different samples draw different sides: all four occur over 32 draws.
    assert set(np.argmax(moved, axis=1).tolist()) == {0, 1, 2, 3}


def test_recut_crop_is_the_crop_rule_around_the_new_box():
    (_, _, boxes, _), (crops, masks, new, _) = _occlude(1)
    for j in range(len(new)):
        # The crop rule: the box fills its square window along its longer side, centred.
        visible = masks[j] > 127.5
        rows, cols = np.flatnonzero(visible.any(axis=1)), np.flatnonzero(visible.any(axis=0))
        span = max(rows[-1] - rows[0], cols[-1] - cols[0]) + 1
        assert span >= S - 3, (j, span)
        along = (cols[0] + cols[-1]) / 2 if new[j, 2] >= new[j, 3] else (rows[0] + rows[-1]) / 2
        assert abs(along - (S - 1) / 2) <= 1.5, (j, along)
        # What the mask keeps is the object's own colour; the cut part is another sample's.
        inner = masks[j] > 250
        colour = COLOURS[j % len(COLOURS)] / 255.0
        np.testing.assert_allclose(crops[j][inner].mean(axis=0), colour, atol=0.03)


def test_no_visible_pixels_no_cut():
    crops, masks, boxes, windows = _rectangle_crops(4)
    masks[:] = 0
    out_crops, out_masks, out_boxes, made = occlusion.occlude_side(
        jax.random.key(0), crops / 255.0, masks, boxes, windows
    )
    assert not np.asarray(made).any()
    np.testing.assert_allclose(np.asarray(out_crops), crops / 255.0, atol=1e-6)  # resampled at the identity
    np.testing.assert_allclose(np.asarray(out_boxes), boxes, atol=1e-4)
    assert np.asarray(out_masks).max() == 0


def test_same_key_same_cut_other_key_other_cut():
    a, b, c = (_occlude(seed, n=8)[1][2] for seed in (5, 5, 6))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
