"""studies/surroundings_gap.py's mixing of real and twin crops by the twin's mask, and its
statistics of the surroundings (the whole benchmark needs the real LM-O images and a run)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

_PATH = Path(__file__).resolve().parents[1] / "studies" / "surroundings_gap.py"
_spec = importlib.util.spec_from_file_location("surroundings_gap", _PATH)
gap = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gap)


def test_variants_take_the_object_from_one_image_and_the_rest_from_the_other():
    real = np.full((40, 40, 3), 200, np.uint8)
    twin = np.full((40, 40, 3), 50, np.uint8)
    mask = np.zeros((40, 40), np.uint8)
    mask[:, :20] = 255  # the object is the left half
    cut, cut_mask = gap.variants(real, twin, mask, (0.0, 0.0, 40.0), 20)  # the whole image, halved
    assert set(cut) == set(gap.VARIANTS)
    # Away from the mask's edge and the window's border (bicubic rings where the image ends).
    left, right = (slice(2, 18), slice(2, 9)), (slice(2, 18), slice(11, 18))
    assert np.all(cut["real"][2:18, 2:18] == 200) and np.all(cut["twin"][2:18, 2:18] == 50)
    assert np.all(cut["real_obj_twin_bg"][left] == 200) and np.all(cut["real_obj_twin_bg"][right] == 50)
    assert np.all(cut["twin_obj_real_bg"][left] == 50) and np.all(cut["twin_obj_real_bg"][right] == 200)
    assert np.all(cut["real_obj_black"][left] == 200) and np.all(cut["real_obj_black"][right] == 0)
    assert cut_mask.shape == (20, 20) and np.all(cut_mask[left] == 255) and np.all(cut_mask[right] == 0)


def test_surroundings_are_measured_outside_the_mask_only():
    crops = np.zeros((2, 4, 4, 3), np.uint8)
    crops[:, :, :2] = 255  # the object: bright
    crops[0, :, 2:] = [[10, 20, 30]]  # surroundings of grey level 20
    crops[1, :, 2] = 40  # surroundings 40 and 0: level 20, spread 20
    masks = np.zeros((2, 4, 4), np.uint8)
    masks[:, :, :2] = 255
    level, spread = gap.surroundings(crops, masks)
    assert level == 20.0 and spread == 10.0  # spreads 0 and 20, levels 20 and 20
