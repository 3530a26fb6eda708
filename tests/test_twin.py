"""The synthetic twin of the real LM-O test split: same ids, poses and K; masks where the models project."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cvmljax.bopkit import bop

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"
IMAGES = (3, 38)

pytestmark = pytest.mark.skipif(not (LMO / "test" / "000002").is_dir(), reason="../shared/data/lmo is not here")


@pytest.fixture(scope="module")
def twin_root(tmp_path_factory):
    from data_prep import twin

    out = tmp_path_factory.mktemp("twin")
    twin.generate_twin(out, LMO, split="test", seed=0, image_ids=IMAGES, progress=False)
    return out


def _silhouette(vertices, faces, R, t, K, shape, supersample=8):
    """The model's silhouette at [R | t], its triangles filled by OpenCV (no renderer involved) on
    a grid `supersample` times finer, read at the pixel centres (OpenCV also fills the pixels a
    triangle's edge touches: at 1x that adds a ring, at 8x an eighth of one)."""
    p = vertices @ R.T + t
    uv = (p[:, :2] / p[:, 2:]) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    fine = np.zeros((shape[0] * supersample, shape[1] * supersample), np.uint8)
    for tri in np.round(uv[faces] * supersample * 16).astype(np.int32):  # one by one: fillPoly XORs overlaps
        cv2.fillConvexPoly(fine, tri, 1, shift=4)
    return fine[::supersample, ::supersample].astype(bool)


def test_twin_keeps_ids_poses_and_cameras(twin_root):
    src_gt = json.loads((LMO / "test" / "000002" / "scene_gt.json").read_text())
    twin_gt = json.loads((twin_root / "test" / "000002" / "scene_gt.json").read_text())
    assert sorted(twin_gt) == [str(i) for i in IMAGES]
    for im in twin_gt:
        assert twin_gt[im] == src_gt[im]
    src_cam = bop.load_scene_camera(LMO / "test" / "000002" / "scene_camera.json")
    twin_cam = bop.load_scene_camera(twin_root / "test" / "000002" / "scene_camera.json")
    for im in IMAGES:
        np.testing.assert_array_equal(twin_cam[im].K, src_cam[im].K)
    assert (twin_root / "test_targets_bop19.json").read_bytes() == (LMO / "test_targets_bop19.json").read_bytes()
    rgb = cv2.imread(str(twin_root / "test" / "000002" / "rgb" / f"{IMAGES[0]:06d}.jpg"))
    assert rgb.shape == (480, 640, 3)


def test_twin_masks_agree_with_the_projected_models(twin_root):
    gt = bop.load_scene_gt(twin_root / "test" / "000002" / "scene_gt.json")
    cams = bop.load_scene_camera(twin_root / "test" / "000002" / "scene_camera.json")
    checked = 0
    for im in IMAGES:
        for inst, pose in enumerate(gt[im]):
            mesh = bop.load_ply(twin_root / "models" / f"obj_{pose.obj_id:06d}.ply")
            want = _silhouette(
                np.asarray(mesh.vertices),
                np.asarray(mesh.faces),
                np.asarray(pose.cam_R_m2c),
                np.asarray(pose.cam_t_m2c),
                np.asarray(cams[im].K),
                (480, 640),
            )
            got = cv2.imread(str(twin_root / "test" / "000002" / "mask" / f"{im:06d}_{inst:06d}.png"), 0) > 0
            iou = (want & got).sum() / (want | got).sum()
            assert iou >= 0.95, (im, pose.obj_id, iou)
            checked += 1
    assert checked >= 10
