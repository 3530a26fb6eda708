"""cvmljax.core.images.read_rgb: the one image reader refuses what would give a pose from garbage."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cvmljax.core import atomic, images


def _photo(h=48, w=64):
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([xx * 4 % 256, yy * 5 % 256, (xx + yy) % 256], axis=-1).astype(np.uint8)


def test_read_image_refuses_unreadable_and_non_rgb(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(images.ImageError, match="not a readable image"):
        images.read_rgb(bad)
    gray = tmp_path / "gray.png"
    cv2.imwrite(str(gray), np.zeros((8, 8), np.uint8))
    with pytest.raises(images.ImageError, match="8-bit RGB"):
        images.read_rgb(gray)
    rgb = np.random.default_rng(0).integers(0, 256, (8, 9, 3), dtype=np.uint8)
    atomic.write_png(tmp_path / "rgb.png", rgb)
    np.testing.assert_array_equal(images.read_rgb(tmp_path / "rgb.png"), rgb)


def test_an_empty_file_is_a_one_line_error_not_an_opencv_assertion(tmp_path):
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(images.ImageError, match=r"empty\.png: empty file \(0 bytes\), not an image"):
        images.read_rgb(empty)


def test_jpeg_round_trip_is_rgb(tmp_path):
    path = tmp_path / "a.jpg"
    cv2.imwrite(str(path), _photo()[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
    image = images.read_rgb(path)
    assert image.dtype == np.uint8 and image.shape == (48, 64, 3)
    assert np.abs(image.astype(int) - _photo().astype(int)).mean() < 3  # RGB order, not BGR


def test_truncated_jpeg_and_png_are_refused(tmp_path):
    jpg = tmp_path / "a.jpg"
    cv2.imwrite(str(jpg), _photo(480, 640)[:, :, ::-1])
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(jpg.read_bytes()[:1000])
    with pytest.raises(images.ImageError, match=r"cut\.jpg: truncated or corrupt JPEG"):
        images.read_rgb(cut)
    png = tmp_path / "a.png"
    atomic.write_png(png, _photo())
    cut_png = tmp_path / "cut.png"
    cut_png.write_bytes(png.read_bytes()[:-20])
    with pytest.raises(images.ImageError, match=r"cut\.png: truncated or corrupt PNG"):
        images.read_rgb(cut_png)


def test_sixteen_bit_grey_rgba_and_missing(tmp_path):
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), np.zeros((8, 8, 3), np.uint16))
    with pytest.raises(images.ImageError, match=r"deep\.png: expected an 8-bit RGB image, got uint16"):
        images.read_rgb(deep)
    grey = tmp_path / "grey.png"
    cv2.imwrite(str(grey), np.full((8, 8), 7, np.uint8))
    assert images.read_rgb(grey, allow_gray=True).tolist() == np.full((8, 8, 3), 7).tolist()
    rgba = tmp_path / "rgba.png"
    pixels = np.zeros((4, 5, 4), np.uint8)
    pixels[..., 0], pixels[..., 2], pixels[..., 3] = 10, 200, 128  # BGRA on disk
    cv2.imwrite(str(rgba), pixels)
    image = images.read_rgb(rgba)
    assert image.shape == (4, 5, 3) and image[0, 0].tolist() == [200, 0, 10]  # alpha dropped, RGB
    with pytest.raises(images.ImageError, match="no such image file"):
        images.read_rgb(tmp_path / "absent.png")
    for message in ("8-bit", "no such"):  # one line naming the file
        with pytest.raises(images.ImageError) as err:
            images.read_rgb(deep if message == "8-bit" else tmp_path / "absent.png")
        assert "\n" not in str(err.value) and str(tmp_path) in str(err.value)


def test_read_mask_gives_the_masks_one_channel_and_refuses_what_is_not_one(tmp_path):
    mask = np.zeros((5, 7), np.uint8)
    mask[1:3, 2:6] = 255
    cv2.imwrite(str(tmp_path / "m.png"), mask)
    np.testing.assert_array_equal(images.read_mask(tmp_path / "m.png"), mask)
    cv2.imwrite(str(tmp_path / "m3.png"), np.repeat(mask[:, :, None], 3, axis=2))
    np.testing.assert_array_equal(images.read_mask(tmp_path / "m3.png"), mask)
    cv2.imwrite(str(tmp_path / "m16.png"), mask.astype(np.uint16) * 257)
    with pytest.raises(images.ImageError, match=r"m16\.png: expected an 8-bit mask, got uint16"):
        images.read_mask(tmp_path / "m16.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(images.ImageError, match="empty file"):
        images.read_mask(tmp_path / "empty.png")
