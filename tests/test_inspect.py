"""`cvml inspect` and cvmljax.viz.dataset_preview on the real LM-O data and on a tiny written dataset."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cvmljax import cli
from cvmljax.bopkit import bop
from cvmljax.core.geometry import box_corners, project_points
from cvmljax.viz import dataset_preview


def test_inspect_prints_the_table(lmo_root, capsys):
    assert cli.main(["inspect", str(lmo_root)]) == 0
    out = capsys.readouterr().out
    assert "distance = t_z" in out
    assert "200 images with ground truth (40 rgb on disk)" in out
    table = bop.gt_table(bop.load_dataset(lmo_root, "test"))
    rows = [line.split() for line in out.splitlines() if line.startswith("test ")]
    assert [int(r[1]) for r in rows] == [1, 5, 6, 8, 9, 10, 11, 12]
    for r in rows:
        sel = table["obj_id"] == int(r[1])
        assert int(r[2]) == sel.sum()
        assert int(r[3]) == (table["visib_fract"][sel] >= 0.1).sum()
        assert float(r[4]) == pytest.approx(table["cam_t_m2c"][sel, 2].min(), abs=0.05)
        assert float(r[5]) == pytest.approx(table["cam_t_m2c"][sel, 2].max(), abs=0.05)
        assert float(r[7]) == pytest.approx(table["visib_fract"][sel].max(), abs=5e-4)
    header = next(line for line in out.splitlines() if line.startswith("split"))
    # Aligned: every row's obj_id column starts where the header's does.
    assert all(
        line.index(line.split()[1]) == header.index("obj_id") for line in out.splitlines() if line.startswith("test ")
    )


def test_inspect_json(lmo_root, capsys):
    assert cli.main(["inspect", str(lmo_root), "--split", "test", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    test = summary["splits"]["test"]
    assert test["images"] == 200 and test["rgb_on_disk"] == 40
    assert sum(o["instances"] for o in test["objects"].values()) == test["instances"]
    assert test["objects"]["8"]["instances"] == 200
    assert test["objects"]["10"]["visib_fract"][0] == 0.0  # the fully occluded eggbox instances


def test_inspect_unknown_split_is_a_clear_error(lmo_root, capsys):
    assert cli.main(["inspect", str(lmo_root), "--split", "train_pbr"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cvml inspect: error: ") and "train_pbr: split folder not found" in err


def test_preview_png(lmo_root, tmp_path, capsys):
    out = tmp_path / "preview.png"
    assert cli.main(["inspect", str(lmo_root), "--preview", str(out), "--preview-count", "4"]) == 0
    assert f"-> {out}" in capsys.readouterr().out
    grid = cv2.imread(str(out))
    assert grid.shape == (960, 1280, 3)
    # The first tile is image 3 with its boxes drawn over the original pixels.
    original = cv2.imread(str(lmo_root / "test/000002/rgb/000003.png"))
    tile = grid[:480, :640]
    changed = np.any(tile != original, axis=2)
    ds = bop.load_dataset(lmo_root, "test")
    x, y, w, h = ds.scenes[2].gt_info[3][1].bbox_visib
    assert changed[y, x : x + w].mean() > 0.9  # the top edge of a visible box
    assert changed[300:480, :100].mean() < 0.01  # far from every object nothing is drawn


def test_projected_model_boxes_sit_on_the_objects(lmo_root):
    # The projected model box encloses the silhouette box of every visible LM-O instance.
    ds = bop.load_dataset(lmo_root, "test")
    table = bop.gt_table(ds)
    visible = np.flatnonzero(table["px_count_visib"] > 0)
    for row in visible[::7]:
        info = ds.models_info[int(table["obj_id"][row])]
        uv = project_points(
            box_corners(info.min_xyz, info.size_xyz), table["cam_R_m2c"][row], table["cam_t_m2c"][row], table["K"][row]
        )
        x, y, w, h = table["bbox_obj"][row]
        assert uv[:, 0].min() <= x + 3 and uv[:, 0].max() >= x + w - 3
        assert uv[:, 1].min() <= y + 3 and uv[:, 1].max() >= y + h - 3


def _tiny_dataset(root, with_image=True):
    K = np.array([[500.0, 0, 80], [0, 500.0, 60], [0, 0, 1]])
    bop.write_models_info(
        root / "models/models_info.json",
        {
            3: bop.ModelInfo(3, 40.0, np.array([-10.0, -10, -10]), np.array([20.0, 20, 20])),
            4: bop.ModelInfo(4, 40.0, np.array([-10.0, -10, -10]), np.array([20.0, 20, 20])),
        },
    )
    scene = root / "train_pbr/000001"
    bop.write_scene_camera(scene / "scene_camera.json", {7: bop.SceneCamera(K, 1.0)})
    bop.write_scene_gt(scene / "scene_gt.json", {7: [bop.GtPose(3, np.eye(3), np.array([0.0, 0, 500]))]})
    bop.write_scene_gt_info(
        scene / "scene_gt_info.json",
        {7: [bop.GtInfo(np.array([10, 90, 20, 20]), np.array([10, 90, 20, 20]), 1600, 800, 1600, 0.5)]},
    )
    if with_image:
        (scene / "rgb").mkdir()
        cv2.imwrite(str(scene / "rgb/000007.jpg"), np.zeros((120, 160, 3), np.uint8))


def test_tiny_dataset_summary_and_preview(tmp_path):
    _tiny_dataset(tmp_path)
    summary = dataset_preview.summarize_dataset(tmp_path)
    objects = summary["splits"]["train_pbr"]["objects"]
    assert objects[3] == {"instances": 1, "usable": 1, "t_z_mm": (500.0, 500.0), "visib_fract": (0.5, 0.5)}
    assert objects[4]["instances"] == 0  # in models_info, never in the scenes
    text = dataset_preview.format_summary(summary)
    assert text.splitlines()[-1].split() == ["train_pbr", "4", "0", "0", "-", "-", "-", "-"]
    drawn = dataset_preview.write_preview(bop.load_dataset(tmp_path, "train_pbr"), tmp_path / "p.png")
    assert drawn == [(1, 7)]
    image = cv2.imread(str(tmp_path / "p.png"))
    assert image.shape == (120, 160, 3)
    # The 20 mm cube at 500 mm: vertical edges at 80 +- 10 * 500 / (500 -+ 10) px, i.e. near
    # x = 70 and x = 90 on row 60; nothing inside or beyond; the 2D box at (10..30, 90..110).
    row = image[60].any(axis=1)
    assert row[69:72].any() and row[89:92].any()
    assert not row[73:88].any() and not row[93:].any() and not row[:68].any()
    assert image[90:111, 10].any(axis=1).all()
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]


def test_preview_without_images_is_a_clear_error(tmp_path, capsys):
    _tiny_dataset(tmp_path, with_image=False)
    assert cli.main(["inspect", str(tmp_path), "--preview", str(tmp_path / "p.png")]) == 2
    assert "no rgb or gray image" in capsys.readouterr().err
    assert not (tmp_path / "p.png").exists()
