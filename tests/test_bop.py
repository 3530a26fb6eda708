"""cvmljax.bopkit.bop: the real LM-O files, writer -> reader round trips, one clear error per bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cvmljax.bopkit import bop, bop_results
from cvmljax.core import atomic

K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# Real LM-O


def test_lmo_dataset_loads(lmo_root):
    ds = bop.load_dataset(lmo_root, "test")
    assert sorted(ds.scenes) == [2]
    scene = ds.scenes[2]
    assert len(scene.gt) == 200 and len(scene.gt_info) == 200 and len(scene.camera) == 200
    assert sorted(ds.models_info) == [1, 5, 6, 8, 9, 10, 11, 12]
    raw_info = json.loads((lmo_root / "models" / "models_info.json").read_text())
    for obj_id, info in ds.models_info.items():
        assert info.diameter == raw_info[str(obj_id)]["diameter"]
        assert info.min_xyz[2] == raw_info[str(obj_id)]["min_z"]
    assert ds.models_info[10].symmetries_discrete.shape == (1, 4, 4)
    assert ds.models_info[1].symmetries_discrete.shape == (0, 4, 4)
    first = scene.gt[3][0]
    assert first.obj_id == 1
    np.testing.assert_array_equal(first.cam_t_m2c, [161.68945982, -113.74032768, 1112.83112737])
    np.testing.assert_array_equal(scene.camera[3].K, K_LM)
    assert scene.camera[3].depth_scale == 1.0


def test_lmo_gt_table_matches_the_json(lmo_root):
    ds = bop.load_dataset(lmo_root, "test")
    table = bop.gt_table(ds)
    raw_gt = json.loads((lmo_root / "test/000002/scene_gt.json").read_text())
    raw_info = json.loads((lmo_root / "test/000002/scene_gt_info.json").read_text())
    n = sum(len(v) for v in raw_gt.values())
    assert all(len(v) == n for v in table.values())
    key = np.stack([table["scene_id"], table["im_id"], table["inst_idx"]], axis=1)
    assert (np.lexsort(key.T[::-1]) == np.arange(n)).all()
    for row in (0, 17, n - 1):
        im, inst = str(table["im_id"][row]), table["inst_idx"][row]
        gt, info = raw_gt[im][inst], raw_info[im][inst]
        assert table["obj_id"][row] == gt["obj_id"]
        np.testing.assert_array_equal(table["cam_R_m2c"][row].ravel(), gt["cam_R_m2c"])
        np.testing.assert_array_equal(table["bbox_visib"][row], info["bbox_visib"])
        assert table["visib_fract"][row] == info["visib_fract"]
    np.testing.assert_array_equal(table["K"], np.broadcast_to(K_LM, (n, 3, 3)))
    # LM-O marks three fully occluded instances with [-1, -1, -1, -1] boxes: kept, flagged.
    invisible = table["px_count_visib"] == 0
    assert invisible.sum() == 3
    assert (table["bbox_visib"][invisible] == -1).all() and (table["visib_fract"][invisible] == 0).all()
    only = bop.gt_table(ds, obj_ids=[10, 11])
    assert set(only["obj_id"].tolist()) == {10, 11}
    assert len(only["obj_id"]) == np.isin(table["obj_id"], [10, 11]).sum()


def test_lmo_images_resolved_only_when_asked(lmo_root):
    ds = bop.load_dataset(lmo_root, "test")
    assert ds.image_path(2, 3) == lmo_root / "test/000002/rgb/000003.png"
    on_disk = [im for im in ds.scenes[2].gt if (lmo_root / f"test/000002/rgb/{im:06d}.png").is_file()]
    assert len(on_disk) == 40
    missing = next(im for im in sorted(ds.scenes[2].gt) if im not in on_disk)
    with pytest.raises(bop.BopFormatError, match=rf"rgb/{missing:06d}.*im_id {missing} not found.*40 of 200"):
        ds.image_path(2, missing)
    with pytest.raises(bop.BopFormatError, match="depth image of scene 2"):
        ds.image_path(2, 3, kind="depth")
    with pytest.raises(bop.BopFormatError, match="scene 7 not loaded"):
        ds.image_path(7, 3)
    with pytest.raises(bop.BopFormatError, match="mask of scene 2, im_id 3, instance 0 not found"):
        ds.mask_path(2, 3, 0)


def test_lmo_targets(lmo_root):
    targets = bop.load_test_targets(lmo_root / "test_targets_bop19.json")
    assert len(targets["im_id"]) == 1445 and targets["inst_count"].sum() == 1445
    assert set(targets["obj_id"].tolist()) == {1, 5, 6, 8, 9, 10, 11, 12}
    assert len(np.unique(targets["im_id"])) == 200 and (targets["scene_id"] == 2).all()


def test_lmo_results_csv(lmo_root):
    res = bop_results.load_results_csv(lmo_root / "results/megapose-cnosfast_lmo-test.csv")
    lines = (lmo_root / "results/megapose-cnosfast_lmo-test.csv").read_text().splitlines()
    assert len(res["score"]) == len(lines) - 1
    assert res["R"].shape == (len(lines) - 1, 3, 3)
    first = lines[1].split(",")
    assert (res["scene_id"][0], res["im_id"][0], res["obj_id"][0]) == (2, 96, 6)
    np.testing.assert_array_equal(res["t"][0], [float(v) for v in first[5].split()])
    assert res["time"][0] == float(first[6])
    gt = bop_results.load_results_csv(lmo_root / "results/gtposes_lmo-test.csv")
    assert len(gt["score"]) == 1445


def test_lmo_ply_models(lmo_root):
    mesh = bop.load_ply(lmo_root / "models/obj_000001.ply")
    header = (lmo_root / "models/obj_000001.ply").read_text().splitlines()
    n_vertices = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    first = [float(v) for v in header[header.index("end_header") + 1].split()]
    assert mesh.vertices.shape == (n_vertices, 3) and mesh.faces.shape[1] == 3
    np.testing.assert_allclose(mesh.vertices[0], first[:3], rtol=1e-6)
    np.testing.assert_allclose(mesh.normals[0], first[3:6], rtol=1e-5)
    np.testing.assert_array_equal(mesh.colors[0], first[6:9])
    assert mesh.colors.dtype == np.uint8 and mesh.vertices.dtype == np.float64
    # models_eval: binary, points and faces only.
    points = bop.load_model_points(lmo_root / "models_eval", 1)
    evaluated = bop.load_ply(lmo_root / "models_eval/obj_000001.ply")
    assert evaluated.colors is None and evaluated.normals is None
    assert points.shape == evaluated.vertices.shape and points.shape[1] == 3
    info = bop.load_models_info(lmo_root / "models_eval/models_info.json")[1]
    np.testing.assert_allclose(points.min(axis=0), info.min_xyz, atol=0.05)


# --------------------------------------------------------------------------------------------
# A tiny BOP dataset written by the writers


def _pose(seed: int, obj_id: int) -> bop.GtPose:
    R = Rotation.random(random_state=seed).as_matrix()
    return bop.GtPose(obj_id=obj_id, cam_R_m2c=R, cam_t_m2c=np.array([10.0 * seed, -5.0, 800.0]))


def _info(box, px_visib=100, fract=0.5) -> bop.GtInfo:
    return bop.GtInfo(
        bbox_obj=np.array(box),
        bbox_visib=np.array(box),
        px_count_all=200,
        px_count_visib=px_visib,
        px_count_valid=190,
        visib_fract=fract,
    )


def _write_tiny(root: Path) -> dict:
    infos = {
        1: bop.ModelInfo(1, 100.0, np.array([-10.0, -20.0, -30.0]), np.array([20.0, 40.0, 60.0])),
        2: bop.ModelInfo(
            2,
            50.5,
            np.array([-1.0, -2.0, -3.0]),
            np.array([2.0, 4.0, 6.0]),
            symmetries_discrete=np.array([np.diag([-1.0, -1.0, 1.0, 1.0])]),
            symmetries_continuous=((np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.5])),),
        ),
    }
    gt = {0: [_pose(1, 1), _pose(2, 2)], 5: [_pose(3, 2)]}
    gt_info = {0: [_info([10, 20, 30, 40]), _info([-5, 0, 12, 7])], 5: [_info([-1, -1, -1, -1], px_visib=0, fract=0.0)]}
    cams = {0: bop.SceneCamera(K_LM.copy(), 1.0), 5: bop.SceneCamera(K_LM * [[2], [2], [1]], 0.1)}
    bop.write_models_info(root / "models" / "models_info.json", infos)
    scene = root / "test" / "000000"
    bop.write_scene_camera(scene / "scene_camera.json", cams)
    bop.write_scene_gt(scene / "scene_gt.json", gt)
    bop.write_scene_gt_info(scene / "scene_gt_info.json", gt_info)
    return {"models_info": infos, "gt": gt, "gt_info": gt_info, "camera": cams}


def test_writers_round_trip_through_readers(tmp_path):
    written = _write_tiny(tmp_path)
    ds = bop.load_dataset(tmp_path, "test")
    scene = ds.scenes[0]
    assert sorted(scene.gt) == [0, 5]
    for im, poses in written["gt"].items():
        for a, b in zip(poses, scene.gt[im], strict=True):
            assert a.obj_id == b.obj_id
            np.testing.assert_array_equal(a.cam_R_m2c, b.cam_R_m2c)
            np.testing.assert_array_equal(a.cam_t_m2c, b.cam_t_m2c)
        for a, b in zip(written["gt_info"][im], scene.gt_info[im], strict=True):
            np.testing.assert_array_equal(a.bbox_visib, b.bbox_visib)
            assert (a.px_count_all, a.px_count_visib, a.px_count_valid, a.visib_fract) == (
                b.px_count_all,
                b.px_count_visib,
                b.px_count_valid,
                b.visib_fract,
            )
        np.testing.assert_array_equal(written["camera"][im].K, scene.camera[im].K)
        assert written["camera"][im].depth_scale == scene.camera[im].depth_scale
    for obj_id, a in written["models_info"].items():
        b = ds.models_info[obj_id]
        assert a.diameter == b.diameter
        np.testing.assert_array_equal(a.min_xyz, b.min_xyz)
        np.testing.assert_array_equal(a.size_xyz, b.size_xyz)
        np.testing.assert_array_equal(a.symmetries_discrete.reshape(-1, 4, 4), b.symmetries_discrete)
        assert len(a.symmetries_continuous) == len(b.symmetries_continuous)
        for (ax, off), (bx, boff) in zip(a.symmetries_continuous, b.symmetries_continuous):
            np.testing.assert_array_equal(ax, bx)
            np.testing.assert_array_equal(off, boff)
    table = bop.gt_table(ds)
    assert table["im_id"].tolist() == [0, 0, 5] and table["inst_idx"].tolist() == [0, 1, 0]
    np.testing.assert_array_equal(table["K"][2], written["camera"][5].K)
    assert table["depth_scale"].tolist() == [1.0, 1.0, 0.1]
    assert not list(tmp_path.rglob(".*tmp*"))


def test_image_and_mask_paths_resolve_on_disk(tmp_path):
    _write_tiny(tmp_path)
    scene = tmp_path / "test" / "000000"
    (scene / "rgb").mkdir()
    (scene / "rgb" / "000005.jpg").write_bytes(b"")
    (scene / "mask_visib").mkdir()
    (scene / "mask_visib" / "000000_000001.png").write_bytes(b"")
    ds = bop.load_dataset(tmp_path, "test")
    assert ds.image_path(0, 5) == scene / "rgb" / "000005.jpg"
    assert ds.mask_path(0, 0, 1) == scene / "mask_visib" / "000000_000001.png"
    with pytest.raises(bop.BopFormatError, match=r"rgb/000000.*im_id 0 not found \(1 of 2 images"):
        ds.image_path(0, 0)
    with pytest.raises(bop.BopFormatError, match="im_id 0 has 2 instances, no instance 2"):
        ds.mask_path(0, 0, 2)
    with pytest.raises(bop.BopFormatError, match="image kind 'mask'"):
        ds.image_path(0, 5, kind="mask")


def test_single_file_readers_and_json_layout(tmp_path):
    written = _write_tiny(tmp_path)
    scene = tmp_path / "test" / "000000"
    gt = bop.load_scene_gt(scene / "scene_gt.json")
    assert [p.obj_id for p in gt[0]] == [1, 2]
    assert bop.load_scene_gt_info(scene / "scene_gt_info.json")[5][0].px_count_visib == 0
    assert bop.load_scene_camera(scene / "scene_camera.json")[5].depth_scale == 0.1
    # bop_toolkit's layout: one image per line, keys in numeric order.
    lines = (scene / "scene_gt.json").read_text().splitlines()
    assert lines[0] == "{" and lines[1].startswith('  "0": [') and lines[2].startswith('  "5": [')
    atomic.write_json(tmp_path / "x.json", {np.int64(10): np.arange(2), 2: np.float32(0.5)}, layout="bop")
    assert json.loads((tmp_path / "x.json").read_text()) == {"2": 0.5, "10": [0, 1]}
    assert list(json.loads((tmp_path / "x.json").read_text())) == ["2", "10"]
    assert written["gt"][5][0].obj_id == 2


def test_test_targets_round_trip(tmp_path):
    targets = {
        "scene_id": np.array([2, 1, 1]),
        "im_id": np.array([0, 7, 3]),
        "obj_id": np.array([5, 5, 5]),
        "inst_count": np.array([1, 2, 1]),
    }
    bop.write_test_targets(tmp_path / "t.json", targets)
    back = bop.load_test_targets(tmp_path / "t.json")
    assert back["scene_id"].tolist() == [1, 1, 2] and back["im_id"].tolist() == [3, 7, 0]
    assert back["inst_count"].tolist() == [1, 2, 1]
    with pytest.raises(bop.BopFormatError, match="scene 1, im_id 3, obj_id 5 is listed twice"):
        bop.write_test_targets(tmp_path / "u.json", {k: np.r_[v, v[2]] for k, v in targets.items()})
    assert not (tmp_path / "u.json").exists()


def test_writer_refuses_bad_pose_and_writes_nothing(tmp_path):
    bad = bop.GtPose(obj_id=1, cam_R_m2c=2.0 * np.eye(3), cam_t_m2c=np.zeros(3))
    with pytest.raises(bop.BopFormatError, match=r"scene_gt.json: im_id 4, instance 0: cam_R_m2c is not a rotation"):
        bop.write_scene_gt(tmp_path / "scene_gt.json", {4: [bad]})
    assert not list(tmp_path.iterdir())
    short = bop.SceneCamera(K=np.eye(3)[:2], depth_scale=1.0)
    with pytest.raises(bop.BopFormatError, match="im_id 0: cam_K must be a list of 9 numbers"):
        bop.write_scene_camera(tmp_path / "scene_camera.json", {0: short})


# --------------------------------------------------------------------------------------------
# Broken datasets: each gives one line naming the file and the item


def _edit(path: Path, change) -> None:
    raw = json.loads(path.read_text())
    change(raw)
    path.write_text(json.dumps(raw))


def _set(path_in_raw, value):
    def change(raw):
        node = raw
        for key in path_in_raw[:-1]:
            node = node[key]
        node[path_in_raw[-1]] = value

    return change


BROKEN = {
    "missing file": (lambda s: (s / "scene_gt_info.json").unlink(), r"scene_gt_info.json: file not found"),
    "malformed json": (
        lambda s: (s / "scene_gt.json").write_text('{"0": [{"obj_id": 1,]}'),
        r"scene_gt.json: malformed JSON at line 1 column",
    ),
    "cam_K 8 numbers": (
        lambda s: _edit(s / "scene_camera.json", _set(["5", "cam_K"], [1.0] * 8)),
        r"scene_camera.json: im_id 5: cam_K must be a list of 9 numbers",
    ),
    "cam_K text": (
        lambda s: _edit(s / "scene_camera.json", _set(["0", "cam_K", 0], "572.4")),
        r"scene_camera.json: im_id 0: cam_K must be a list of 9 numbers",
    ),
    "depth_scale missing": (
        lambda s: _edit(s / "scene_camera.json", lambda r: r["5"].pop("depth_scale")),
        r"scene_camera.json: im_id 5: missing key\(s\) \['depth_scale'\]",
    ),
    "R not orthonormal": (
        lambda s: _edit(s / "scene_gt.json", _set(["0", 1, "cam_R_m2c"], [1, 0.1, 0, 0, 1, 0, 0, 0, 1])),
        r"scene_gt.json: im_id 0, instance 1: cam_R_m2c is not a rotation",
    ),
    "R reflection": (
        lambda s: _edit(s / "scene_gt.json", _set(["5", 0, "cam_R_m2c"], [1, 0, 0, 0, 1, 0, 0, 0, -1])),
        r"scene_gt.json: im_id 5, instance 0: cam_R_m2c is not a rotation .*det = -1",
    ),
    "t two numbers": (
        lambda s: _edit(s / "scene_gt.json", _set(["5", 0, "cam_t_m2c"], [1.0, 2.0])),
        r"scene_gt.json: im_id 5, instance 0: cam_t_m2c must be a list of 3 numbers",
    ),
    "unknown obj_id": (
        lambda s: _edit(s / "scene_gt.json", _set(["5", 0, "obj_id"], 7)),
        r"scene_gt.json: im_id 5, instance 0: obj_id 7 is not in models_info.json",
    ),
    "obj_id as text": (
        lambda s: _edit(s / "scene_gt.json", _set(["0", 0, "obj_id"], "1")),
        r"scene_gt.json: im_id 0, instance 0: obj_id must be an integer",
    ),
    "missing key": (
        lambda s: _edit(s / "scene_gt.json", lambda r: r["0"][1].pop("cam_t_m2c")),
        r"scene_gt.json: im_id 0, instance 1: missing key\(s\) \['cam_t_m2c'\]",
    ),
    "image not a list": (
        lambda s: _edit(s / "scene_gt.json", _set(["5"], {"obj_id": 1})),
        r"scene_gt.json: im_id 5: expected a list of",
    ),
    "key not an id": (
        lambda s: _edit(s / "scene_gt.json", lambda r: r.update({"x1": r.pop("5")})),
        r"scene_gt.json: key 'x1': expected im_id as a string of digits",
    ),
    "negative width": (
        lambda s: _edit(s / "scene_gt_info.json", _set(["0", 0, "bbox_visib"], [10, 20, -3, 40])),
        r"scene_gt_info.json: im_id 0, instance 0: bbox_visib \[10, 20, -3, 40\]: expected",
    ),
    "negative height obj": (
        lambda s: _edit(s / "scene_gt_info.json", _set(["0", 1, "bbox_obj"], [1, 2, 3, -1])),
        r"scene_gt_info.json: im_id 0, instance 1: bbox_obj \[1, 2, 3, -1\]: expected",
    ),
    "marker but visible": (
        lambda s: _edit(s / "scene_gt_info.json", _set(["5", 0, "px_count_visib"], 12)),
        r"scene_gt_info.json: im_id 5, instance 0: bbox_obj \[-1, -1, -1, -1\] marks an "
        r"invisible instance but px_count_visib is 12",
    ),
    "bbox floats": (
        lambda s: _edit(s / "scene_gt_info.json", _set(["0", 0, "bbox_visib"], [1.5, 2, 3, 4])),
        r"scene_gt_info.json: im_id 0, instance 0: bbox_visib must be a list of 4 integers",
    ),
    "visib_fract above 1": (
        lambda s: _edit(s / "scene_gt_info.json", _set(["0", 0, "visib_fract"], 1.5)),
        r"scene_gt_info.json: im_id 0, instance 0: visib_fract 1.5 must lie in \[0, 1\]",
    ),
    "info shorter than gt": (
        lambda s: _edit(s / "scene_gt_info.json", lambda r: r["0"].pop()),
        r"scene_gt_info.json: im_id 0: 1 instances but scene_gt.json has 2",
    ),
    "info lacks an image": (
        lambda s: _edit(s / "scene_gt_info.json", lambda r: r.pop("5")),
        r"scene_gt_info.json: im_id 5: no instances but scene_gt.json has 1",
    ),
    "camera lacks an image": (
        lambda s: _edit(s / "scene_camera.json", lambda r: r.pop("5")),
        r"scene_camera.json: no entry for im_id 5 of scene_gt.json",
    ),
    "models_info diameter": (
        lambda s: _edit(s.parents[1] / "models/models_info.json", _set(["2", "diameter"], -1)),
        r"models_info.json: obj_id 2: diameter -1 must be > 0",
    ),
    "models_info symmetry": (
        lambda s: _edit(s.parents[1] / "models/models_info.json", _set(["2", "symmetries_discrete", 0], [1.0] * 16)),
        r"models_info.json: obj_id 2, symmetry 0: symmetries_discrete: last row",
    ),
    "models_info min missing": (
        lambda s: _edit(s.parents[1] / "models/models_info.json", lambda r: r["1"].pop("min_y")),
        r"models_info.json: obj_id 1: missing key\(s\) \['min_y'\]",
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_dataset_gives_one_clear_error(tmp_path, case):
    _write_tiny(tmp_path)
    breaker, pattern = BROKEN[case]
    breaker(tmp_path / "test" / "000000")
    with pytest.raises(bop.BopFormatError, match=pattern) as err:
        bop.load_dataset(tmp_path, "test")
    assert "\n" not in str(err.value)
    assert str(tmp_path) in str(err.value)


def test_zero_width_box_is_bop_toolkit_convention(tmp_path):
    # bop_toolkit's calc_2d_bbox gives w = x_max - x_min: a one-column sliver has w = 0.
    _write_tiny(tmp_path)
    _edit(tmp_path / "test/000000/scene_gt_info.json", _set(["0", 0, "bbox_visib"], [10, 20, 0, 4]))
    assert bop.gt_table(bop.load_dataset(tmp_path, "test"))["bbox_visib"][0].tolist() == [10, 20, 0, 4]


def test_dataset_level_errors(tmp_path):
    with pytest.raises(bop.BopFormatError, match="dataset root not found"):
        bop.load_dataset(tmp_path / "nowhere", "test")
    _write_tiny(tmp_path)
    with pytest.raises(bop.BopFormatError, match=r"train_pbr: split folder not found \(splits here: \['test'\]\)"):
        bop.load_dataset(tmp_path, "train_pbr")
    with pytest.raises(bop.BopFormatError, match="000003: scene 3 folder not found"):
        bop.load_dataset(tmp_path, "test", scene_ids=[3])
    assert bop.list_splits(tmp_path) == ["test"]


# --------------------------------------------------------------------------------------------
# Results CSV and detections


def _results(n: int = 5, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    im_id = np.array([3, 3, 8, 8, 8][:n])
    return {
        "scene_id": np.full(n, 2),
        "im_id": im_id,
        "obj_id": np.arange(n) + 1,
        "score": rng.random(n),
        "R": Rotation.random(n, random_state=seed).as_matrix(),
        "t": rng.normal(0, 300, (n, 3)) + [0, 0, 1000],
        "time": np.where(im_id == 3, 0.25, -1.0),
    }


def test_results_csv_round_trip_is_exact(tmp_path):
    res = _results()
    path = tmp_path / bop_results.results_filename("cvmlpose", "lmo")
    assert path.name == "cvmlpose_lmo-test.csv"
    bop_results.write_results_csv(path, res)
    assert path.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    back = bop_results.load_results_csv(path)
    for key, value in res.items():
        np.testing.assert_array_equal(back[key], value)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_results_csv_missing_or_not_a_file(tmp_path):
    with pytest.raises(bop.BopFormatError, match=r"x\.csv: file not found"):
        bop_results.load_results_csv(tmp_path / "x.csv")
    with pytest.raises(bop.BopFormatError, match=f"{tmp_path}: not a regular file"):
        bop_results.load_results_csv(tmp_path)


def test_results_filename_rejects_underscore():
    with pytest.raises(bop.BopFormatError, match="method name 'cvml_pose'"):
        bop_results.results_filename("cvml_pose", "lmo")
    with pytest.raises(bop.BopFormatError, match="dataset name"):
        bop_results.results_filename("cvml", "lm-o")


def test_results_writer_refuses_bad_input(tmp_path):
    res = _results()
    res["time"] = np.array([0.25, 0.5, -1, -1, -1])
    with pytest.raises(bop.BopFormatError, match="row 1: time 0.5 differs .* scene 2, im_id 3"):
        bop_results.write_results_csv(tmp_path / "a-test.csv", res)
    res = _results()
    res["R"] = res["R"][:, :2]
    with pytest.raises(bop.BopFormatError, match=r"results R has shape \(5, 2, 3\), expected \(5, 3, 3\)"):
        bop_results.write_results_csv(tmp_path / "a-test.csv", res)
    assert not list(tmp_path.iterdir())


GOOD_ROW = "2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 1000,0.1"
BAD_CSV = {
    "header": ("scene_id,im_id,obj_id,score,R,t\n" + GOOD_ROW, r"line 1: expected header"),
    "columns": (
        f"{bop_results.RESULTS_HEADER}\n{GOOD_ROW}\n2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 1000",
        r"line 3: expected 7 comma-separated columns",
    ),
    "R count": (
        f"{bop_results.RESULTS_HEADER}\n2,3,1,0.5,1 0 0 0 1 0 0 0,0 0 1000,0.1",
        r"line 2: column R: expected 9 space-separated numbers, got 8",
    ),
    "t count": (
        f"{bop_results.RESULTS_HEADER}\n{GOOD_ROW}\n{GOOD_ROW}\n2,4,1,0.5,1 0 0 0 1 0 0 0 1,0 0,0.1",
        r"line 4: column t: expected 3 space-separated numbers, got 2",
    ),
    "score text": (
        f"{bop_results.RESULTS_HEADER}\n2,3,1,high,1 0 0 0 1 0 0 0 1,0 0 1000,0.1",
        r"line 2: column score: expected numbers, got 'high'",
    ),
    "id float": (
        f"{bop_results.RESULTS_HEADER}\n2,3.5,1,0.5,1 0 0 0 1 0 0 0 1,0 0 1000,0.1",
        r"line 2: column im_id: expected an integer, got '3.5'",
    ),
    "R not rotation": (
        f"{bop_results.RESULTS_HEADER}\n{GOOD_ROW}\n2,3,2,0.5,1 0 0 0 1 0 0 0 3,0 0 1000,0.1",
        r"line 3: R is not a rotation",
    ),
    "time differs": (
        f"{bop_results.RESULTS_HEADER}\n{GOOD_ROW}\n2,3,2,0.5,1 0 0 0 1 0 0 0 1,0 0 1000,0.2",
        r"line 3: time 0.2 differs",
    ),
    "empty": ("", r"line 1: expected header .* got 'an empty file'"),
}


@pytest.mark.parametrize("case", sorted(BAD_CSV))
def test_bad_results_csv(tmp_path, case):
    text, pattern = BAD_CSV[case]
    path = tmp_path / "m_lmo-test.csv"
    path.write_text(text)
    with pytest.raises(bop.BopFormatError, match=pattern) as err:
        bop_results.load_results_csv(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_results_csv_without_rows(tmp_path):
    (tmp_path / "m_lmo-test.csv").write_text(bop_results.RESULTS_HEADER + "\n")
    res = bop_results.load_results_csv(tmp_path / "m_lmo-test.csv")
    assert res["R"].shape == (0, 3, 3) and res["t"].shape == (0, 3)


def test_detections_and_best_detections(tmp_path):
    dets = [
        {"scene_id": 2, "image_id": 3, "category_id": 1, "bbox": [1, 2, 30, 40], "score": 0.4, "time": 0.1},
        {"scene_id": 2, "image_id": 3, "category_id": 1, "bbox": [5, 6, 30, 40], "score": 0.9, "time": 0.1},
        {"scene_id": 2, "image_id": 3, "category_id": 5, "bbox": [7, 8, 9.5, 10], "score": 0.2, "time": 0.1},
        {"scene_id": 1, "image_id": 9, "category_id": 1, "bbox": [0, 0, 1, 1], "score": 0.3, "time": 0.7},
    ]
    (tmp_path / "d.json").write_text(json.dumps(dets))
    loaded = bop_results.load_detections(tmp_path / "d.json")
    assert loaded["bbox"].shape == (4, 4) and loaded["obj_id"].tolist() == [1, 1, 5, 1]
    best = bop_results.best_detections(loaded)
    assert best["scene_id"].tolist() == [1, 2, 2] and best["obj_id"].tolist() == [1, 1, 5]
    assert best["score"].tolist() == [0.3, 0.9, 0.2]
    np.testing.assert_array_equal(best["bbox"][1], [5, 6, 30, 40])
    dets[2]["bbox"] = [7, 8, 0, 10]
    (tmp_path / "d.json").write_text(json.dumps(dets))
    with pytest.raises(bop.BopFormatError, match=r"d.json: detection 2: bbox \[7.0, 8.0, 0.0, 10.0\]"):
        bop_results.load_detections(tmp_path / "d.json")
    del dets[1]["score"]
    (tmp_path / "d.json").write_text(json.dumps(dets))
    with pytest.raises(bop.BopFormatError, match=r"detection 1: missing key\(s\) \['score'\]"):
        bop_results.load_detections(tmp_path / "d.json")
