"""The synthetic generator: BOP layout, GT consistency, determinism, resumability, CLI."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cvmljax.bopkit import bop
from cvmljax.core import presets
from cvmljax.core.geometry import project_points
from data_prep import synth

SPLITS = ("train_pbr", "test", "test_lmo")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_loading(tiny_dataset):
    root = tiny_dataset
    assert sorted(bop.list_splits(root)) == sorted(SPLITS)
    for name in (
        "camera.json",
        "test_targets_bop19.json",
        "test_targets_lm.json",
        "synth_config.json",
        "models/models_info.json",
        "models_eval/models_info.json",
        "models/objects_genus.json",
    ):
        assert (root / name).is_file(), name
    lm = bop.load_dataset(root, "test")
    assert sorted(lm.scenes) == sorted(lm.models_info)  # one LineMod-like scene per object
    for scene_id, scene in lm.scenes.items():
        assert all(len(p) == 1 and p[0].obj_id == scene_id for p in scene.gt.values())
    lmo = bop.load_dataset(root, "test_lmo")
    (scene,) = lmo.scenes.values()
    assert all(len(p) == len(lm.models_info) for p in scene.gt.values())  # every object in every image
    train = bop.load_dataset(root, "train_pbr")
    counts = np.bincount(bop.gt_table(train)["obj_id"])
    assert (counts[sorted(train.models_info)] > 0).all()
    cam = train.scenes[0].camera[0]
    np.testing.assert_allclose(cam.K[[0, 1, 0, 1], [0, 1, 2, 2]], [572.4114, 573.57043, 325.2611, 242.04899])
    assert not np.allclose(lm.scenes[1].camera[0].K, cam.K)  # the test camera differs a little


@pytest.mark.parametrize("split", SPLITS)
def test_gt_consistent_with_images_and_masks(tiny_dataset, split):
    ds = bop.load_dataset(tiny_dataset, split)
    points = {o: bop.load_model_points(tiny_dataset / "models", o) for o in ds.models_info}  # the rendered mesh
    occluded = 0
    for scene_id, scene in ds.scenes.items():
        for im_id, poses in scene.gt.items():
            cam = scene.camera[im_id]
            rgb = cv2.imread(str(ds.image_path(scene_id, im_id, "rgb")))
            depth = cv2.imread(str(ds.image_path(scene_id, im_id, "depth")), cv2.IMREAD_UNCHANGED)
            assert rgb.shape == (480, 640, 3) and depth.dtype == np.uint16 and depth.shape == (480, 640)
            for inst, (pose, info) in enumerate(zip(poses, scene.gt_info[im_id])):
                uv = project_points(points[pose.obj_id], pose.cam_R_m2c, pose.cam_t_m2c, cam.K)
                x, y, w, h = info.bbox_obj
                lo, hi = uv.min(axis=0), uv.max(axis=0)
                # A pixel is drawn when its centre (integer coordinates) is covered: the box lies
                # inside the projected extent, and a thin tip of the model can reach past the
                # box's last pixel centre by a pixel and a bit, never 2. The tolerance: Mesa's
                # llvmpipe rasterises about 0.36 px low in y (measured with a square's edges; x
                # is within 0.1 px), still short of a half-pixel convention error.
                tol = 0.5
                assert lo[0] - tol <= x and x + w <= hi[0] + tol and lo[1] - tol <= y and y + h <= hi[1] + tol
                assert x - lo[0] < 2 and hi[0] - (x + w) < 2 and y - lo[1] < 2 and hi[1] - (y + h) < 2
                mask = cv2.imread(str(ds.mask_path(scene_id, im_id, inst, visib=False)), cv2.IMREAD_GRAYSCALE)
                visib = cv2.imread(str(ds.mask_path(scene_id, im_id, inst, visib=True)), cv2.IMREAD_GRAYSCALE)
                assert set(np.unique(mask)) <= {0, 255} and set(np.unique(visib)) <= {0, 255}
                assert int((visib > 0).sum()) == info.px_count_visib
                assert not (visib > mask).any()
                assert (mask > 0).sum() <= info.px_count_all
                assert 0.0 <= info.visib_fract <= 1.0
                assert info.visib_fract == pytest.approx(info.px_count_visib / info.px_count_all)
                if info.px_count_visib:
                    ys, xs = np.nonzero(visib)
                    assert list(info.bbox_visib) == [xs.min(), ys.min(), np.ptp(xs), np.ptp(ys)]
                    # Depth at visible pixels lies within the posed model's depth range (+ noise).
                    z = (points[pose.obj_id] @ pose.cam_R_m2c.T + pose.cam_t_m2c)[:, 2]
                    d = depth[visib > 0] * cam.depth_scale
                    assert z.min() - 10 <= np.median(d) <= z.max() + 10
                occluded += info.visib_fract < 0.95
    if split == "test_lmo":
        assert occluded > 0


def test_targets_files(tiny_dataset):
    targets = bop.load_test_targets(tiny_dataset / "test_targets_bop19.json")
    lmo = bop.load_dataset(tiny_dataset, "test_lmo")
    table = bop.gt_table(lmo)
    visible = table["visib_fract"] >= 0.1
    assert set(np.unique(targets["scene_id"])) == set(lmo.scenes)
    assert targets["inst_count"].sum() == visible.sum()
    lm = bop.load_test_targets(tiny_dataset / "test_targets_lm.json")
    np.testing.assert_array_equal(lm["scene_id"], lm["obj_id"])


def test_same_seed_same_bytes_and_resume(tiny_dataset, tmp_path):
    again = tmp_path / "again"
    synth.generate(again, preset="tiny", seed=0, scene_recipe="plane", progress=False)
    first, second = _files(tiny_dataset), _files(again)
    assert first.keys() == second.keys()
    assert [k for k in first if first[k] != second[k]] == []
    # Resume: a deleted scene and a stale half-written one are redone, identically.
    shutil.rmtree(again / "train_pbr" / "000001")
    (again / "train_pbr" / ".tmp_000001_999").mkdir()
    summary = synth.generate(again, preset="tiny", seed=0, scene_recipe="plane", progress=False)
    assert (
        summary["rendered"] == 1
        and summary["skipped"]
        == len(synth.plan_jobs(again, presets.PRESETS["tiny"].synth, 0, "upright", (1, 2, 3, 4, 5, 6))) - 1
    )
    assert _files(again) == first


def test_another_seed_gives_another_scene(tiny_dataset, tmp_path):
    job = synth.plan_jobs(tmp_path, presets.PRESETS["tiny"].synth, 1, "upright", (1, 2, 3, 4, 5, 6))[0]
    from data_prep import objects

    objects.write_models(tmp_path, objects.builtin_objects())
    (tmp_path / "train_pbr").mkdir()
    synth.render_scene_job(job)
    ours = (tmp_path / "train_pbr" / "000000" / "scene_gt.json").read_bytes()
    assert ours != (tiny_dataset / "train_pbr" / "000000" / "scene_gt.json").read_bytes()


def _largest_up_spread_deg(gt) -> float:
    """Largest angle between the model z axes (in the camera) of two objects of one image."""
    worst = 0.0
    for poses in gt.values():
        z = np.array([p.cam_R_m2c[:, 2] for p in poses])
        if len(z) > 1:
            worst = max(worst, float(np.degrees(np.arccos(np.clip(z @ z.T, -1, 1))).max()))
    return worst


def test_pose_distributions(tiny_dataset, tmp_path):
    # upright: every object stands on the one support, so their z axes are parallel.
    upright = bop.load_scene_gt(tiny_dataset / "train_pbr" / "000000" / "scene_gt.json")
    assert _largest_up_spread_deg(upright) < 1e-3
    from data_prep import objects

    objects.write_models(tmp_path, objects.builtin_objects(["mug", "plate"]))
    (tmp_path / "train_pbr").mkdir()
    job = synth.SceneJob(str(tmp_path), "train_pbr", 0, 3, 0, "uniform", (2, 2), (2, 3))
    counts = synth.render_scene_job(job)
    assert counts["images"] == 3 and sum(counts["instances"].values()) >= 4
    uniform = bop.load_scene_gt(tmp_path / "train_pbr" / "000000" / "scene_gt.json")
    assert _largest_up_spread_deg(uniform) > 10.0


def test_several_instances_of_an_object_per_image(tmp_path):
    """instances_per_object (the bench preset's 3): each chosen object appears that many times, as
    separate GT instances with their own masks, and prep cuts one crop per visible instance."""
    from data_prep import objects, plan, prep

    objects.write_models(tmp_path, objects.builtin_objects(["mug", "plate"]))
    (tmp_path / "train_pbr").mkdir()
    job = synth.SceneJob(str(tmp_path), "train_pbr", 0, 2, 0, "upright", (2, 2), (2, 3), instances_per_object=3)
    counts = synth.render_scene_job(job)
    gt = bop.load_scene_gt(tmp_path / "train_pbr" / "000000" / "scene_gt.json")
    # Six objects per image placed; those that land out of view are dropped, as for one copy.
    per_image = [np.bincount([p.obj_id for p in poses], minlength=4)[2:] for poses in gt.values()]
    assert all((c <= 3).all() for c in per_image) and max(c.max() for c in per_image) >= 2
    for poses in gt.values():
        assert len({tuple(np.round(p.cam_t_m2c)) for p in poses}) == len(poses)  # own places, not copies
    placed = sum(len(p) for p in gt.values())
    assert placed >= 8
    mask_files = sorted((tmp_path / "train_pbr" / "000000" / "mask_visib").glob("*.png"))
    assert len(mask_files) == placed
    report = prep.prep_dataset(
        tmp_path, "train_pbr", [2], tmp_path / "shards", plan.PrepOptions(image_size=32), workers=1, progress=False
    )
    visible = counts["visible"].get(2, counts["visible"].get("2"))
    assert report.complete and report.objects[0]["samples"] == visible


def test_settings_mismatch_and_bad_inputs(tiny_dataset, tmp_path):
    with pytest.raises(synth.SynthError, match="other settings"):
        synth.generate(tiny_dataset, preset="tiny", seed=1, scene_recipe="plane", progress=False)
    with pytest.raises(synth.SynthError, match="--preset"):
        synth.generate(tmp_path, preset="huge")
    with pytest.raises(synth.SynthError, match="--pose-distribution"):
        synth.generate(tmp_path, pose_distribution="sideways")
    with pytest.raises(synth.SynthError, match="no models_info.json"):
        synth.generate(tmp_path, models_dir=tmp_path)


def test_models_folder_option(tmp_path, lmo_root):
    summary = synth.generate(
        tmp_path / "lmo", preset="tiny", models_dir=lmo_root / "models", objects=["9"], progress=False
    )
    assert summary["splits"]["test"]["instances"] == {9: 2}
    assert sorted(p.name for p in (tmp_path / "lmo" / "models").glob("*.ply")) == ["obj_000009.ply"]
    assert (tmp_path / "lmo" / "models_eval" / "obj_000009.ply").read_bytes() == (
        lmo_root / "models_eval" / "obj_000009.ply"
    ).read_bytes()


def test_cli_help_and_error(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "cvmljax.cli", "synth", "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and "--pose-distribution" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "cvmljax.cli", "synth", str(tmp_path / "x"), "--objects", "teapot"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "teapot" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_cvmljax_command_does_not_import_pyrender():
    code = "import sys, cvmljax.commands.synth, cvmljax.bopkit.bop; sys.exit('pyrender' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_training_objects_depth_in_range():
    """Every training object's t_z lies in 400-1500 mm, also at the cluster's edge (layouts only)."""
    from data_prep import layouts, objects, scene_job

    geo = {i + 1: layouts.ObjectGeometry(np.asarray(o.mesh.vertices)) for i, o in enumerate(objects.builtin_objects())}
    job = synth.plan_jobs(Path("unused"), presets.PRESETS["demo"].synth, 0, "upright", tuple(geo))[0]
    rng = np.random.default_rng(0)
    depths = np.array(
        [t[2] for _ in range(150) for _, _, t in scene_job._image_layout(rng, job, geo, synth.K_LINEMOD).objects]
    )
    assert len(depths) > 400
    assert depths.min() >= 400.0 and depths.max() <= 1500.0
    assert depths.min() < 450.0 and depths.max() > 1400.0  # the range is used, not just its middle


def _digests(root: Path) -> dict:
    import hashlib

    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "synth_config.json"
    }


def test_room_recipe_is_deterministic_across_workers_and_refuses_another_version(tmp_path):
    """The room recipe (the default): same seed, same bytes with 1 or 2 workers; a dataset of
    generator version 2 is not completed as version 1 (the plane recipe), and the error says how."""
    a, b = tmp_path / "a", tmp_path / "b"
    synth.generate(a, preset="tiny", seed=3, workers=1, objects=["figure", "mug"], progress=False)
    synth.generate(b, preset="tiny", seed=3, workers=2, objects=["figure", "mug"], progress=False)
    assert _digests(a) == _digests(b)
    config = json.loads((a / "synth_config.json").read_text())
    assert config["generator_version"] == synth.GENERATOR_VERSION and config["scene_recipe"] == "room"
    with pytest.raises(synth.SynthError, match="generator version 2.*--scene-recipe room"):
        synth.generate(a, preset="tiny", seed=3, objects=["figure", "mug"], scene_recipe="plane", progress=False)


def test_unknown_recipe_and_bad_photo_bank_are_one_line_errors(tmp_path):
    from data_prep.photos import PhotoBankError

    with pytest.raises(synth.SynthError, match="--scene-recipe 'marble'"):
        synth.generate(tmp_path / "x", preset="tiny", scene_recipe="marble", progress=False)
    with pytest.raises(PhotoBankError, match="no .jpg"):
        synth.generate(tmp_path / "y", preset="tiny", backgrounds=tmp_path, progress=False)
