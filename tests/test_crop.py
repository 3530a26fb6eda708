"""The square-crop rule against hand-computed windows, border padding and crop-aware intrinsics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cvmljax.core import crop


@pytest.mark.parametrize(
    "bbox, window",
    [
        ([10, 20, 30, 50], (0.0, 20.0, 50.0)),  # tall box: widened by 10 px on each side
        ([100, 50, 80, 40], (100.0, 30.0, 80.0)),  # wide box: heightened by 20 px each side
        ([0, 100, 20, 60], (-20.0, 100.0, 60.0)),  # at the left border: window reaches x < 0
        ([620, 470, 20, 10], (620.0, 465.0, 20.0)),  # bottom-right corner of a 640x480 image
        ([5, 5, 7, 4], (5.0, 3.5, 7.0)),  # odd difference: a half-pixel offset
    ],
)
def test_square_window_hand_computed(bbox, window):
    assert crop.square_window(bbox) == pytest.approx(window)


@pytest.mark.parametrize("bbox", [[10, 10, 0, 5], [10, 10, 5, 0], [-1, -1, -1, -1], [0, 0, np.nan, 3]])
def test_square_window_rejects_empty_boxes(bbox):
    with pytest.raises(crop.CropError, match="bbox"):
        crop.square_window(bbox)


def _smooth_image(height=120, width=160, seed=0):
    rng = np.random.default_rng(seed)
    noise = (rng.random((height, width, 3)) * 255).astype(np.uint8)
    # Blurred noise: smooth enough that OpenCV's resize and warp agree to a grey level or two.
    return cv2.GaussianBlur(noise, (0, 0), 3)


@pytest.mark.parametrize(
    "window",
    [(30, 20, 64), (30, 20, 40), (-15, 10, 50), (130, 90, 50), (-10, -10, 200)],
)
def test_crop_equals_zero_padding_then_cv2_resize(window):
    image = _smooth_image()
    x0, y0, side = window
    size = 32
    pad = 200
    padded = np.zeros((image.shape[0] + 2 * pad, image.shape[1] + 2 * pad, 3), np.uint8)
    padded[pad:-pad, pad:-pad] = image
    cut = padded[pad + y0 : pad + y0 + side, pad + x0 : pad + x0 + side]
    expected = cv2.resize(cut, (size, size), interpolation=cv2.INTER_CUBIC)
    got = crop.crop_and_resize(image, (x0, y0, side), size)
    assert got.shape == (size, size, 3) and got.dtype == np.uint8
    diff = np.abs(got.astype(int) - expected.astype(int))
    # cv2.resize sees only the cut (replicated edges); the warp sees the real neighbours, so
    # compare away from the outermost output pixels.
    assert diff[1:-1, 1:-1].max() <= 3


def test_crop_pads_outside_with_zeros():
    image = np.full((100, 100, 3), 200, np.uint8)
    out = crop.crop_and_resize(image, (-50, 0, 100), 64)  # left half of the window is outside
    assert out[:, :30].max() == 0
    assert out[:, 34:].min() == 200


def test_crop_fractional_window_maps_pixel_centres():
    # A ramp image with value = u: cubic interpolation is exact on linear data, so each output
    # pixel shows the image coordinate its centre maps to.
    width = 256
    ramp = np.tile(np.arange(width, dtype=np.uint8)[None, :, None], (64, 1, 3))
    x0, y0, side, size = 20.25, 3.0, 100.0, 128
    out = crop.crop_and_resize(ramp, (x0, y0, side), size)
    i = np.arange(size)
    expected_u = (i + 0.5) * side / size - 0.5 + x0
    assert np.abs(out[10, :, 0].astype(float) - expected_u).max() <= 0.51


def test_crop_rejects_windows_outside_the_image():
    image = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(crop.CropError, match="outside"):
        crop.crop_and_resize(image, (64.0, 0.0, 10.0), 32)
    with pytest.raises(crop.CropError, match="outside"):
        crop.crop_and_resize(image, (-30.0, 5.0, 30.0), 32)
    # One column of overlap is still a crop.
    assert crop.crop_and_resize(image, (-28.0, 5.0, 30.0), 32).shape == (32, 32, 3)


def test_window_intrinsics_hand_computed():
    K = np.array([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
    Kw = crop.window_intrinsics(K, 100.0, 40.0, 200.0, 128)
    k = 0.64
    assert Kw == pytest.approx(np.array([[500 * k, 0, k * 220.5 - 0.5], [0, 400 * k, k * 200.5 - 0.5], [0, 0, 1]]))


def test_window_intrinsics_agrees_with_the_crop_map():
    # Projecting with K' equals projecting with K and mapping image px to window px the way
    # crop_and_resize does (the pixel-centre rule of cv2.resize).
    rng = np.random.default_rng(1)
    K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
    pts = rng.normal(size=(20, 3)) * 50 + np.array([0, 0, 800.0])
    x0, y0, side, size = 210.3, 101.7, 87.0, 128
    Kw = crop.window_intrinsics(K, x0, y0, side, size)
    uv = (pts @ K.T)[:, :2] / pts[:, 2:]
    uv_w = (pts @ Kw.T)[:, :2] / pts[:, 2:]
    M = crop._window_affine((x0, y0, side), size)
    assert uv_w == pytest.approx(uv @ M[:, :2].T + M[:, 2], abs=1e-9)


def test_bbox_from_points_round_trips_through_the_window():
    uv = np.array([[10.0, 20.0], [50.0, 25.0], [30.0, 80.0]])
    box = crop.bbox_from_points(uv)
    assert box == pytest.approx([10.5, 20.5, 40.0, 60.0])
    x0, y0, side = crop.square_window(box)
    # The window's continuous span [x0 - 0.5, x0 + side - 0.5] is the points' tight span.
    assert (y0 - 0.5, y0 + side - 0.5) == pytest.approx((20.0, 80.0))
    assert x0 - 0.5 + side / 2 == pytest.approx(30.0)


def test_a_mask_is_cut_like_a_crop_of_the_same_window():
    mask = np.zeros((60, 80), np.uint8)
    mask[10:40, 20:50] = 255
    window = (12.5, 3.0, 47.0)
    cut = crop.cut_mask(mask, window, 32)
    assert cut.shape == (32, 32) and cut.dtype == np.uint8
    assert np.array_equal(cut, crop.crop_and_resize(np.repeat(mask[:, :, None], 3, axis=2), window, 32)[:, :, 1])
    with pytest.raises(crop.CropError, match="HxW mask"):
        crop.cut_mask(mask[:, :, None], window, 32)
