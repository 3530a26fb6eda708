"""The LineMod report's error medians (cvmljax.run.evaluate.linemod_report) on poses with known errors."""

import numpy as np

from cvmljax.bopkit import bop
from cvmljax.pose.readout import READOUTS, SplitPoses
from cvmljax.run import evaluate


def _poses(t_est, t_gt, obj_id=1):
    n = len(t_gt)
    eye = np.repeat(np.eye(3)[None], n, axis=0)
    meta = {"cam_R_m2c": eye, "cam_t_m2c": np.asarray(t_gt, np.float64)}
    return SplitPoses(obj_id, "test", {r: eye for r in READOUTS}, np.asarray(t_est, np.float64), meta, {})


def _model(obj_id=1, diameter=100.0):
    info = bop.ModelInfo(obj_id, diameter, np.full(3, -50.0), np.full(3, 100.0))
    points = np.random.default_rng(0).uniform(-50, 50, (200, 3))
    return {obj_id: info}, {obj_id: points}


def test_depth_error_is_reported_in_mm_and_relative_to_t_z():
    t_gt = [[0.0, 0.0, 1000.0], [0.0, 0.0, 500.0], [0.0, 0.0, 1000.0], [0.0, 0.0, 2000.0]]
    # depth off by 1, 2, 5 and 10 % of t_z; x off by 3 mm everywhere
    t_est = [[3.0, 0.0, 1010.0], [3.0, 0.0, 490.0], [3.0, 0.0, 1050.0], [3.0, 0.0, 2200.0]]
    info, points = _model(diameter=200.0)
    rep = evaluate.linemod_report([_poses(t_est, t_gt)], info, points)
    obj, mean = rep["objects"]["1"], rep["mean"]
    assert np.isclose(obj["depth_error_mm_median"], np.median([10, 10, 50, 200]))
    assert np.isclose(obj["depth_error_relative_median"], np.median([0.01, 0.02, 0.05, 0.10]))
    assert np.isclose(mean["depth_error_relative_median"], 0.035)
    assert np.isclose(mean["depth_error_mm_median"], 30.0)
    # the whole translation error includes x: sqrt(3^2 + dz^2)
    assert np.isclose(obj["translation_error_mm_median"], np.median(np.hypot(3.0, [10, 10, 50, 200])))
    # the rotations are exact, so ADD is the translation error: 10.4 mm twice is within 10 % of
    # the 200 mm diameter, 50.1 and 200.0 are not
    assert np.isclose(obj["accuracy"]["cvml"], 0.5)


def test_the_markdown_shows_the_relative_depth_error():
    info, points = _model()
    t_gt = [[0.0, 0.0, 1000.0], [0.0, 0.0, 1000.0]]
    rep = evaluate.linemod_report([_poses([[0, 0, 1020.0], [0, 0, 1040.0]], t_gt)], info, points)
    text = evaluate.markdown({"run_dir": "run", "split": "test", "linemod": rep})
    assert "t_z err. median (% of t_z)" in text
    assert "| 3.00 |" in text  # the object's row and the mean row: median of 2 % and 4 %
    assert "depth alone 30.0 mm, 3.00 % of t_z" in text


def test_an_older_report_without_the_relative_depth_error_still_renders():
    info, points = _model()
    rep = evaluate.linemod_report([_poses([[0, 0, 1020.0]], [[0, 0, 1000.0]])], info, points)
    for entry in [*rep["objects"].values(), rep["mean"]]:
        entry.pop("depth_error_relative_median")
    rep["mean"].pop("depth_error_mm_median")
    text = evaluate.markdown({"run_dir": "run", "split": "test", "linemod": rep})
    assert "depth alone n/a mm, n/a % of t_z" in text
