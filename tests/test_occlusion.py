"""Occluders that shrink the visible box, cut at full resolution (cvmljax.data.occlusion)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cvmljax.bopkit import bop
from cvmljax.core import atomic
from cvmljax.data import occlusion

H, W = 240, 320
X0, X1, Y0, Y1 = 60, 139, 80, 129  # the object's visible pixels, inclusive


def _scene(colour=(220, 30, 30)):
    image = np.full((H, W, 3), 20, np.uint8)
    image[Y0 : Y1 + 1, X0 : X1 + 1] = colour
    mask = np.zeros((H, W), np.uint8)
    mask[Y0 : Y1 + 1, X0 : X1 + 1] = 255
    occluder = np.full((H, W, 3), (10, 200, 240), np.uint8)
    return image, mask, occluder


def test_one_side_cut_shrinks_the_box_by_the_mask_that_is_left():
    image, mask, occluder = _scene()
    rng = np.random.default_rng(0)
    sides, full = set(), np.array([X0, Y0, X1 - X0, Y1 - Y0], np.float64)
    for _ in range(40):
        out, box, made = occlusion.occlude_side(image, mask, occluder, rng)
        assert made  # a rectangle keeps >= 40 % of itself under any cut
        # The box is BOP's of the object pixels still showing (w = x_max - x_min).
        left = np.all(out == image[Y0, X0], axis=2) & (mask > 0)
        ys, xs = np.nonzero(left)
        np.testing.assert_array_equal(box, [xs.min(), ys.min(), xs.max() - xs.min(), ys.max() - ys.min()])
        # One edge moved, by 15-60 % of the extent across the cut (one pixel of rounding).
        edges = lambda b: np.array([b[0], b[1], b[0] + b[2], b[1] + b[3]])  # noqa: E731
        moved = np.flatnonzero(edges(box) != edges(full))
        assert len(moved) == 1
        sides.add(int(moved[0]))
        extent = full[2] if moved[0] in (0, 2) else full[3]
        shift = abs(edges(box) - edges(full))[moved[0]]
        assert occlusion.FRACTION[0] * extent - 1 <= shift <= occlusion.FRACTION[1] * extent + 1
        # The occluder shows its own pixels, and only near the object.
        covered = np.any(out != image, axis=2)
        assert covered.any() and np.all(out[covered] == occluder[0, 0])
        rows, cols = np.nonzero(covered)
        pad = int(occlusion.BAND_MARGIN * max(X1 - X0, Y1 - Y0)) + 2
        assert rows.min() >= Y0 - pad or cols.min() >= X0 - pad
    assert sides == {0, 1, 2, 3}  # every side drawn


def test_no_cut_where_too_little_would_be_left():
    image, mask, occluder = _scene()
    thin = np.zeros_like(mask)
    thin[Y0:Y1, X0] = 255  # one column: any cut across it leaves nothing
    thin[Y0, X0 : X1 + 1] = 255  # and one row
    rng = np.random.default_rng(1)
    results = [occlusion.occlude_side(image, thin, occluder, rng) for _ in range(20)]
    for out, box, made in results:
        if not made:
            np.testing.assert_array_equal(out, image)
            np.testing.assert_array_equal(box, [X0, Y0, X1 - X0, Y1 - 1 - Y0])
    empty = occlusion.occlude_side(image, np.zeros_like(mask), occluder, rng)
    assert empty[2] is False and empty[0] is image
    with pytest.raises(occlusion.OcclusionError, match="must be the same size"):
        occlusion.occlude_side(image, mask[:-1], occluder, rng)


def _write_dataset(root):
    """A one-scene BOP split of two images with one instance each (the occluders' sources)."""
    scene = root / "train_pbr" / "000000"
    for kind in ("rgb", "mask_visib"):
        (scene / kind).mkdir(parents=True)
    gt, info, cam = {}, {}, {}
    for im_id, colour in enumerate([(220, 30, 30), (30, 220, 30)]):
        image, mask, _ = _scene(colour)
        atomic.write_png(scene / "rgb" / f"{im_id:06d}.png", image)
        atomic.write_png(scene / "mask_visib" / f"{im_id:06d}_000000.png", mask)
        gt[str(im_id)] = [{"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 500], "obj_id": 1}]
        box = [X0, Y0, X1 - X0, Y1 - Y0]
        info[str(im_id)] = [
            {
                "bbox_obj": box,
                "bbox_visib": box,
                "px_count_all": 4000,
                "px_count_valid": 4000,
                "px_count_visib": 4000,
                "visib_fract": 1.0,
            }
        ]
        cam[str(im_id)] = {"cam_K": [500, 0, 160, 0, 500, 120, 0, 0, 1], "depth_scale": 1.0}
    for name, obj in (("scene_gt.json", gt), ("scene_gt_info.json", info), ("scene_camera.json", cam)):
        (scene / name).write_text(json.dumps(obj))
    (root / "models").mkdir()
    (root / "models" / "models_info.json").write_text(
        json.dumps(
            {
                "1": {
                    "diameter": 100.0,
                    "min_x": -50,
                    "min_y": -50,
                    "min_z": -50,
                    "size_x": 100,
                    "size_y": 100,
                    "size_z": 100,
                }
            }
        )
    )
    return bop.load_dataset(root, "train_pbr")


def test_occluded_crops_are_cut_around_their_boxes(tmp_path):
    dataset = _write_dataset(tmp_path / "ds")
    box = np.array([X0, Y0, X1 - X0, Y1 - Y0], np.float64)
    meta = {
        "scene_id": np.array([0, 0]), "im_id": np.array([0, 1]), "inst_idx": np.array([0, 0]),
        "crop_box": np.stack([box, box]),
    }  # fmt: skip
    crops, boxes, made = occlusion.occluded_crops(dataset, meta, copies=3, seed=0, size=32)
    assert crops.shape == (3, 2, 32, 32, 3) and crops.dtype == np.uint8 and boxes.shape == (3, 2, 4)
    assert made.all()
    for c in range(3):
        for i in range(2):
            b = boxes[c, i]
            assert (b[:2] >= box[:2]).all() and (b[:2] + b[2:] <= box[:2] + box[2:]).all()
            assert (b[2:] < box[2:]).any()
            # Cut around the new box: its middle shows the object itself.
            centre = crops[c, i][16, 16].astype(int)  # the box's middle shows the object itself
            assert np.abs(centre - (220, 30, 30) if i == 0 else centre - (30, 220, 30)).max() < 40
    again = occlusion.occluded_crops(dataset, meta, copies=3, seed=0, size=32)
    for a, b in zip(again, (crops, boxes, made)):
        np.testing.assert_array_equal(a, b)
    other = occlusion.occluded_crops(dataset, meta, copies=3, seed=1, size=32)[1]
    assert np.abs(other - boxes).max() > 0
    with pytest.raises(occlusion.OcclusionError, match="inst_idx -1"):
        occlusion.occluded_crops(dataset, {**meta, "inst_idx": np.array([0, -1])}, copies=1, seed=0, size=32)
    (dataset.root / "train_pbr" / "000000" / "mask_visib" / "000001_000000.png").unlink()
    with pytest.raises(bop.BopFormatError, match="000001_000000.png"):
        occlusion.occluded_crops(dataset, meta, copies=1, seed=0, size=32)
