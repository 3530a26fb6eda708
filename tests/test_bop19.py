"""BOP19 scoring: the protocol's rules on tiny constructed datasets, bop_toolkit's published
scores of a real LM-O submission, and `cvml evaluate`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cvmljax import cli
from cvmljax.bopkit import bop, bop19
from cvmljax.core import atomic

FX = 572.4114
K = np.array([[FX, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
DIAMETER = 100.0


def _planar_points(n=64, seed=0):
    # z = 0 in the model frame: at R = I every point has the same depth, so a shift dx of
    # the pose moves every projection by exactly fx dx / z px.
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-35, 35, size=(n, 2)), np.zeros((n, 1))], 1)


def _write_dataset(root, gts, width=640):
    """One scene (1) with images {im_id: [(obj_id, t (3,), visib_fract), ...]}, R = I."""
    scene = root / "test" / "000001"
    scene.mkdir(parents=True)
    (root / "models").mkdir()
    info = {
        o: bop.ModelInfo(obj_id=o, diameter=DIAMETER, min_xyz=np.full(3, -35.0), size_xyz=np.array([70.0, 70.0, 0.0]))
        for o in (1, 2)
    }
    bop.write_models_info(root / "models" / "models_info.json", info)
    atomic.write_json(
        root / "camera.json",
        layout="bop",
        obj={
            "cx": K[0, 2],
            "cy": K[1, 2],
            "depth_scale": 1.0,
            "fx": K[0, 0],
            "fy": K[1, 1],
            "height": 480,
            "width": width,
        },
    )
    bop.write_scene_camera(scene / "scene_camera.json", {im: bop.SceneCamera(K=K, depth_scale=1.0) for im in gts})
    bop.write_scene_gt(
        scene / "scene_gt.json",
        {
            im: [bop.GtPose(obj_id=o, cam_R_m2c=np.eye(3), cam_t_m2c=np.asarray(t, float)) for o, t, _ in g]
            for im, g in gts.items()
        },
    )
    box = np.array([100, 100, 50, 50])
    bop.write_scene_gt_info(
        scene / "scene_gt_info.json",
        {
            im: [
                bop.GtInfo(
                    bbox_obj=box,
                    bbox_visib=box,
                    px_count_all=1000,
                    px_count_visib=int(round(1000 * v)),
                    px_count_valid=1000,
                    visib_fract=v,
                )
                for _, _, v in g
            ]
            for im, g in gts.items()
        },
    )
    return info


def _results(rows):
    """rows of (im_id, obj_id, score, t) with R = I in scene 1."""
    n = len(rows)
    return {
        "scene_id": np.ones(n, np.int64),
        "im_id": np.array([r[0] for r in rows], np.int64),
        "obj_id": np.array([r[1] for r in rows], np.int64),
        "score": np.array([r[2] for r in rows], float),
        "R": np.tile(np.eye(3), (n, 1, 1)),
        "t": np.array([r[3] for r in rows], float).reshape(n, 3),
        "time": np.full(n, -1.0),
    }


def _targets(rows):
    return {
        k: np.array(v, np.int64)
        for k, v in zip(("scene_id", "im_id", "obj_id", "inst_count"), zip(*[(1, *r) for r in rows]))
    }


def _score(tmp_path, gts, results, targets, width=640, **kwargs):
    info = _write_dataset(tmp_path, gts, width)
    dataset = bop.load_dataset(tmp_path, "test")
    points = {1: _planar_points(), 2: _planar_points(seed=1)}
    return bop19.evaluate_bop19(
        dataset, results, targets, points, info, bop19.image_width_of(tmp_path, dataset), **kwargs
    )


T0 = np.array([0.0, 0.0, 1000.0])


def test_targets_are_the_most_visible_instances_and_only_the_top_estimates_count(tmp_path):
    gts = {5: [(1, T0, 0.9), (1, T0 + [200, 0, 0], 0.8), (1, T0 + [-200, 0, 0], 0.05), (2, T0 + [0, 150, 0], 0.5)]}
    results = _results(
        [
            (5, 1, 0.95, T0 + [-200, 0, 0]),  # exact on the least visible instance: not a target
            (5, 1, 0.90, T0),  # exact on the most visible one: a true positive
            (5, 1, 0.80, T0 + [200, 0, 0]),  # exact, but only inst_count = 2 estimates count
            (5, 2, 0.10, T0 + [0, 150, 0]),  # the object-2 target
            (7, 1, 0.99, T0),  # an image that is not a target: ignored
        ]
    )
    scores = _score(tmp_path, gts, results, _targets([(5, 1, 2), (5, 2, 1)]))
    assert scores.targets_count == 3 and scores.gt_count == 4
    assert scores.estimates_count == 3 and scores.results_count == 5
    np.testing.assert_allclose(scores.recall_mssd, 2 / 3)
    np.testing.assert_allclose(scores.recall_mspd, 2 / 3)
    assert scores.ar_mssd == pytest.approx(2 / 3) and scores.ar_mspd == pytest.approx(2 / 3)
    assert scores.object_targets == {1: 2, 2: 1}
    assert scores.object_ar["mssd"] == {1: 0.5, 2: 1.0}
    assert scores.ar_vsd is None and scores.ar is None


def test_greedy_matching_by_decreasing_score_per_threshold(tmp_path):
    # Pure translations: MSSD = the offset. e1 (higher score) is 4 mm from g0 and 9 mm from
    # g1; e2 is 3 mm from g0 and 16 mm from g1. Greedy: e1 takes g0 (its lowest error), so e2
    # only matches g1 once the threshold exceeds 0.16 x diameter.
    gts = {1: [(1, T0, 0.9), (1, T0 + [13, 0, 0], 0.9)]}
    results = _results([(1, 1, 0.5, T0 + [-3, 0, 0]), (1, 1, 0.9, T0 + [4, 0, 0])])
    scores = _score(tmp_path, gts, results, _targets([(1, 1, 2)]))
    np.testing.assert_allclose(scores.recall_mssd, [0.5, 0.5, 0.5] + [1.0] * 7)
    assert scores.ar_mssd == pytest.approx(0.85)


def test_mspd_is_scaled_to_an_image_width_of_640(tmp_path):
    # 5 mm at 1000 mm: 2.86 px, within 5 px at width 640; at width 320 it counts as 5.72 px.
    gts = {1: [(1, T0, 1.0)]}
    results = _results([(1, 1, 1.0, T0 + [5, 0, 0])])
    wide = _score(tmp_path / "a", gts, results, _targets([(1, 1, 1)]), width=640)
    narrow = _score(tmp_path / "b", gts, results, _targets([(1, 1, 1)]), width=320)
    assert wide.recall_mspd[0] == 1.0 and narrow.recall_mspd[0] == 0.0 and narrow.recall_mspd[1] == 1.0
    assert wide.image_width == 640 and narrow.image_width == 320
    np.testing.assert_allclose(wide.recall_mssd, [0.0] + [1.0] * 9)  # 5 mm = 0.05 d is not < 0.05


def test_vsd_hook_averages_every_tau_and_threshold(tmp_path):
    gts = {1: [(1, T0, 1.0)], 2: [(1, T0, 1.0)]}
    results = _results([(1, 1, 1.0, T0 + [1, 0, 0]), (2, 1, 1.0, T0 + [900, 0, 0])])
    calls = []

    def fake_vsd(pairs, diameter, taus):
        calls.append((len(pairs.im_id), diameter))
        return np.full((len(pairs.im_id), len(taus)), 0.22)

    scores = _score(tmp_path, gts, results, _targets([(1, 1, 1), (2, 1, 1)]), vsd_error_fn=fake_vsd)
    # Only image 1's pair overlaps (image 2's estimate is 900 mm off: VSD 1 without rendering).
    assert calls == [(1, DIAMETER)]
    assert scores.recall_vsd.shape == (10, 10)
    np.testing.assert_allclose(scores.recall_vsd, np.tile([0.0] * 4 + [0.5] * 6, (10, 1)))
    assert scores.ar_vsd == pytest.approx(0.3)
    assert scores.ar == pytest.approx(np.mean([0.3, scores.ar_mssd, scores.ar_mspd]))


def test_a_target_image_without_gt_is_an_error(tmp_path):
    with pytest.raises(bop19.Bop19Error, match="no GT for target im_id 9"):
        _score(tmp_path, {1: [(1, T0, 1.0)]}, _results([(1, 1, 1.0, T0)]), _targets([(9, 1, 1)]))


def test_lmo_published_scores_and_the_cli(lmo_root, tmp_path):
    """MegaPose (CNOS fast) on LM-O: bop_toolkit's official AR_MSSD 0.494118, AR_MSPD 0.606713."""
    out = tmp_path / "scores.json"
    rc = cli.main(
        [
            "evaluate",
            "--bop-root",
            str(lmo_root),
            "--results",
            str(lmo_root / "results" / "megapose-cnosfast_lmo-test.csv"),
            "--json",
            str(out),
        ]
    )
    assert rc == 0
    scores = json.loads(out.read_text())
    assert scores["bop19_average_recall_mssd"] == pytest.approx(0.494118, abs=1e-3)
    assert scores["bop19_average_recall_mspd"] == pytest.approx(0.606713, abs=1e-3)
    assert scores["targets_count"] == 1445 and scores["bop19_average_recall_vsd"] is None


def test_lmo_ground_truth_as_estimates_scores_one(lmo_root):
    scores = bop19.evaluate_results_file(lmo_root, lmo_root / "results" / "gtposes_lmo-test.csv")
    assert scores.ar_mssd == 1.0 and scores.ar_mspd == 1.0 and scores.targets_count == 1445
