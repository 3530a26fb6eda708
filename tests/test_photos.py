"""The photo bank: folders of photographs, the default bank, patches, and one-line errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cvmljax.core.images import ImageError, read_rgb
from data_prep.photos import DEFAULT_PHOTOS, PhotoBank, PhotoBankError, default_photo_paths


def _write(path, image):
    assert cv2.imwrite(str(path), image)
    return path


def test_a_folder_of_photos_makes_a_bank_and_patches_vary(tmp_path):
    rng = np.random.default_rng(0)
    _write(tmp_path / "a.jpg", rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    (tmp_path / "sub").mkdir()
    _write(tmp_path / "sub" / "b.PNG", rng.integers(0, 255, (90, 70, 3), dtype=np.uint8))
    (tmp_path / "notes.txt").write_text("not a photo")
    bank = PhotoBank.from_dir(tmp_path)
    assert bank.names == ("a.jpg", "b.PNG")
    patches = [bank.patch(rng, 40, 50) for _ in range(20)]
    assert all(p.shape == (40, 50, 3) and p.dtype == np.uint8 for p in patches)
    assert len({p.tobytes() for p in patches}) == 20


def test_bank_errors_name_the_folder_or_file(tmp_path):
    with pytest.raises(PhotoBankError, match="not a folder"):
        PhotoBank.from_dir(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PhotoBankError, match="no .jpg"):
        PhotoBank.from_dir(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    good = _write(bad / "good.jpg", np.zeros((20, 20, 3), np.uint8))
    (bad / "broken.jpg").write_bytes(good.read_bytes()[:100])
    with pytest.raises(ImageError, match="broken.jpg"):
        PhotoBank.from_dir(bad)


def test_default_bank_is_what_the_packages_ship():
    paths = default_photo_paths()
    if not paths:
        pytest.skip("scikit-image is not installed")
    bank = PhotoBank.default()
    assert len(bank.photos) == len(paths) >= 10
    assert all(p.ndim == 3 and p.shape[2] == 3 and max(p.shape[:2]) <= 1024 for p in bank.photos)
    assert all(licence for _, _, licence in DEFAULT_PHOTOS)


def test_read_rgb_refuses_grey_unless_allowed(tmp_path):
    grey = _write(tmp_path / "g.png", np.full((8, 8), 77, np.uint8))
    with pytest.raises(ImageError, match="8-bit RGB"):
        read_rgb(grey)
    assert read_rgb(grey, allow_gray=True).shape == (8, 8, 3)
