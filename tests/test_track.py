"""cvml track (cvmljax.tracking) on a short rendered sequence
(data_prep.sequence) through a tiny real predictor: folder == MP4, rows == cvml predict, --follow
on a moving object, the lost-track rule, Ctrl-C and broken frames, every bad input, smoothing.

The predictor is built the way a pose run is, at test size: a tiny autoencoder's encoder
(random weights, real jitted network), then its rotation and centre MLPs (cvmljax.pose.heads) and
depth KNN (cvmljax.pose.knn) fitted on crops of this sequence's frames around jittered ground-truth
boxes, so that its centre follows the object inside a box that is off by up to a quarter of its
size; exported and loaded back as users do (cvmljax.serve.export). It is fitted on the frames it is
then run on: it tests the tracking, not the method's accuracy.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from cvmljax import cli, tracking
from cvmljax.bopkit import bop, bop_results
from cvmljax.core import config as ae_config
from cvmljax.core import crop, geometry, images
from cvmljax.pose import heads, knn, readout
from cvmljax.serve import export, network
from cvmljax.serve import predictor as pred
from cvmljax.tracking import boxes as track_boxes
from cvmljax.tracking import loop as track_loop
from cvmljax.tracking import mesh_overlay as mo
from cvmljax.tracking import refind, video
from cvmljax.tracking import sequence as track_seq
from cvmljax.tracking import smooth as track_smooth

FRAMES = 10
OBJ, OTHER = 1, 2  # figure, mug
REPO = Path(__file__).resolve().parents[1]
MU_GAIN = 50.0
JITTER = 0.3  # the fitting crops' boxes: centre off by up to this much of the box's size
MOVES = 4  # copies of each fitting crop's centre features moved elsewhere in the image


def fit_predictor(seq_root: Path, obj_ids, copies: int = 12, seed: int = 0) -> pred.Predictor:
    """The module docstring's predictor: one tiny encoder, heads fitted per object on jittered crops."""
    from flax import nnx

    from cvmljax.nn import models

    seq = track_seq.load_sequence(seq_root)
    K, rng = seq["K"], np.random.default_rng(seed)
    cfg = ae_config.with_overrides(ae_config.tiny(), "model.latent_dim=64", "model.width=0.125")
    model = models.build_autoencoder(cfg.model, nnx.Rngs(seed))
    # A fresh encoder's latents spread ~0.01, a trained one's ~1: scaled up, the centre MLP can
    # read the object's place from them next to the box's pixel coordinates.
    model.fc_mu.kernel[...] = model.fc_mu.kernel[...] * MU_GAIN
    L, S = cfg.model.latent_dim, cfg.model.image_size
    infos = bop.load_models_info(seq_root / "models" / "models_info.json")
    frames = {i: images.read_rgb(seq["rgb"] / f"{i:06d}.jpg") for i in sorted(seq["gt"])}
    # tiny()'s patience stops the centre MLP before it fits (it learns absolute pixels from raw inputs).
    head_cfg = dataclasses.replace(
        heads.tiny(), lr_floor=1e-5, plateau_patience=200, early_stop_patience=300, max_epochs=5000
    )
    objects = {}
    for obj_id in obj_ids:
        k_rot, k_cen = jax.random.split(jax.random.key(seed + obj_id))
        start = network.weights_from_model(
            model, cfg.model, heads.init_rotation_head(k_rot, L), heads.init_centre_head(k_cen, L)
        )
        placeholder = knn.KnnDepthModel(np.zeros((1, L + 3)), np.ones(1), 1)
        box = network.ModelBox.from_info(infos[obj_id])
        obj = network.ObjectPredictor(
            obj_id, cfg.model, start, network.jitted_network(cfg.model), placeholder, None, K, {}, box
        )
        crops, boxes, R, t = [], [], [], []
        for im_id, image in frames.items():
            for pose, info in zip(seq["gt"][im_id], seq["info"][im_id]):
                if pose.obj_id == obj_id and info.visib_fract >= 0.5:
                    for sample in fitting_crops(image, np.asarray(info.bbox_visib, np.float64), copies, S, rng):
                        crops.append(sample[0])
                        boxes.append(sample[1])
                        R.append(pose.cam_R_m2c)
                        # The frame moved by shift px: the object moved by shift * t_z / f at its depth.
                        t.append(pose.cam_t_m2c + np.append(sample[2] * pose.cam_t_m2c[2] / np.diag(K)[:2], 0.0))
        crops, boxes, R, t = np.stack(crops), np.array(boxes), np.array(R), np.array(t)
        mu = pred.run_network(obj, crops, boxes)[0]
        order = rng.permutation(len(mu))
        va, tr = order[: len(mu) // 8], order[len(mu) // 8 :]
        rot, _ = heads.train_rotation_head(mu[tr], R[tr], mu[va], R[va], head_cfg, k_rot)
        # Each crop again at other places in the image (its box and centre moved alike, mu is the
        # same): the centre MLP learns the offset inside the box, not where the object happened to be.
        moves = np.concatenate([np.zeros((1, len(mu), 2)), rng.uniform(-1, 1, (MOVES, len(mu), 2)) * [250.0, 150.0]])
        feats = np.concatenate([readout.centre_features(mu, boxes + np.pad(m, ((0, 0), (0, 2))), S) for m in moves])
        centres = np.concatenate([geometry.centre_from_translation(t, K) + m for m in moves])
        tr_m, va_m = (np.concatenate([rows + k * len(mu) for k in range(len(moves))]) for rows in (tr, va))
        cen, _ = heads.train_centre_head(feats[tr_m], centres[tr_m], feats[va_m], centres[va_m], head_cfg, k_cen)
        depth = knn.KnnDepthModel(readout.knn_features(mu, boxes, crop.crop_scale(boxes, S)), t[:, 2], 5)
        objects[obj_id] = dataclasses.replace(
            obj, weights=network.weights_from_model(model, cfg.model, rot, cen), depth=depth
        )
    return pred.Predictor(objects=objects, backend="model", source="test")


def fitting_crops(image, box, copies: int, size: int, rng):
    """[(crop, box, shift (2,) px)] of one object: its visible box, then jittered boxes (centre off
    by up to JITTER of the size, scale 0.8-1.25), half of them in the frame moved (by shift) so
    that up to 60 % of the object lies past a border, the box clipped there, as --follow's are."""
    height, width = image.shape[:2]
    out = [(pred.cut_crops(image, box[None], size)[0], box, np.zeros(2))]
    for c in range(1, copies):
        shift, frame = np.zeros(2), image
        if c % 2:
            side, past = int(rng.integers(4)), rng.uniform(0.0, 0.6)
            far = (width - box[0] - (1 - past) * box[2], height - box[1] - (1 - past) * box[3])
            edge = (box[0] + past * box[2], box[1] + past * box[3], *far)[side]
            shift[side % 2] = -edge if side < 2 else edge
            frame = cv2.warpAffine(image, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (width, height))
        moved = box + [*shift, 0.0, 0.0]
        scale = rng.uniform(0.8, 1.25)
        centre = moved[:2] + moved[2:] / 2 + rng.uniform(-JITTER, JITTER, 2) * box[2:]
        jittered = track_boxes.clip_box(np.concatenate([centre - scale * box[2:] / 2, scale * box[2:]]), width, height)
        if jittered is not None and min(jittered[2:]) >= 4:
            out.append((pred.cut_crops(frame, jittered[None], size)[0], jittered, shift))
    return out


@pytest.fixture(scope="module")
def seq_root(tmp_path_factory) -> Path:
    """A FRAMES-frame sequence of the figure and the mug (cvml synth --sequence), 640 x 480."""
    root = tmp_path_factory.mktemp("track") / "seq"
    argv = ["synth", str(root), "--sequence", str(FRAMES), "--objects", "figure", "mug", "--no-progress"]
    assert cli.main(argv) == 0
    return root


@pytest.fixture(scope="module")
def seq(seq_root) -> dict:
    return track_seq.load_sequence(seq_root)


@pytest.fixture(scope="module")
def predictor_dir(seq_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("track") / "predictor"
    export.write_predictor(fit_predictor(seq_root, [OBJ, OTHER]), out)
    return out


@pytest.fixture(scope="module")
def predictor(predictor_dir) -> pred.Predictor:
    return pred.load_predictor(predictor_dir)


def gt_box(seq, im_id: int, obj_id: int) -> np.ndarray:
    for pose, info in zip(seq["gt"][im_id], seq["info"][im_id]):
        if pose.obj_id == obj_id:
            return np.asarray(info.bbox_visib, np.float64)
    raise KeyError(obj_id)


def box_arg(box) -> str:
    return ",".join(str(float(v)) for v in box)


def iou(a, b) -> float:
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def read_boxes(out: Path) -> dict:
    """boxes.csv -> {(frame, track_id): (x, y, w, h)}."""
    lines = (out / track_loop.BOXES_CSV).read_text().splitlines()
    assert lines[0] == track_loop.BOXES_HEADER
    rows = [line.split(",") for line in lines[1:]]
    return {(int(r[0]), int(r[1])): np.array([float(v) for v in r[3:7]]) for r in rows}


def run_cli(*args) -> int:
    return cli.main(["track", *map(str, args), "--no-progress"])


def write_mp4(path: Path, frames, fps: float = 30.0) -> None:
    with video.Mp4Writer(path, fps, (frames[0].shape[1], frames[0].shape[0])) as writer:
        for frame in frames:
            writer.write(frame)


def sequence_frames(seq) -> list[np.ndarray]:
    return [images.read_rgb(seq["rgb"] / f"{i:06d}.jpg") for i in range(FRAMES)]


def test_sequence_is_visible_and_moves(seq):
    """The premise of the tests below: both objects stay >= 50 % visible and move in the image."""
    for obj_id in (OBJ, OTHER):
        visib = [
            next(i.visib_fract for p, i in zip(seq["gt"][k], seq["info"][k]) if p.obj_id == obj_id)
            for k in range(FRAMES)
        ]
        assert min(visib) >= 0.5
        first, last = gt_box(seq, 0, obj_id), gt_box(seq, FRAMES - 1, obj_id)
        assert np.linalg.norm((first[:2] + first[2:] / 2) - (last[:2] + last[2:] / 2)) > 20.0


def test_folder_and_mp4_give_the_same_poses(seq, predictor_dir, tmp_path):
    """An MP4 and a folder holding the frames it decodes to: the same rows, bit for bit."""
    write_mp4(tmp_path / "clip.mp4", sequence_frames(seq))
    folder = tmp_path / "frames"
    with video.open_source(tmp_path / "clip.mp4") as source:
        assert source.kind == "video" and source.count == FRAMES and source.fps == 30.0
        for frame in source.frames():
            atomic_png(folder / f"{frame.index:04d}.png", frame.image)
    box = box_arg(gt_box(seq, 0, OBJ))
    camera = seq["scene_dir"] / "scene_camera.json"
    for src, out in ((tmp_path / "clip.mp4", tmp_path / "out_mp4"), (folder, tmp_path / "out_dir")):
        assert run_cli(predictor_dir, src, "--box", box, "--obj-id", OBJ, "--camera", camera, "--out", out) == 0
    a = bop_results.load_results_csv(tmp_path / "out_mp4" / track_loop.POSES_CSV)
    b = bop_results.load_results_csv(tmp_path / "out_dir" / track_loop.POSES_CSV)
    assert len(a["im_id"]) == FRAMES and a["im_id"].tolist() == list(range(FRAMES))
    for key in ("scene_id", "im_id", "obj_id", "score", "R", "t"):
        np.testing.assert_array_equal(a[key], b[key])
    summary = track_loop.read_summary(tmp_path / "out_mp4")
    assert summary["source"]["kind"] == "video" and summary["frames"] == FRAMES and summary["complete"]


def atomic_png(path: Path, image) -> None:
    from cvmljax.core import atomic

    atomic.write_png(path, image)


def test_each_row_equals_cvml_predict(seq, seq_root, predictor_dir, tmp_path, capsys):
    """Two objects in every frame of a folder (fixed boxes): each row is what `cvml predict`
    gives for that frame and box, and the BOP19 results file scores with cvml evaluate."""
    boxes = {o: gt_box(seq, 0, o) for o in (OBJ, OTHER)}
    out = tmp_path / "out"
    args = [predictor_dir, seq["rgb"], "--out", out]
    for o, b in boxes.items():
        args += ["--box", box_arg(b), "--obj-id", o]
    assert run_cli(*args) == 0  # the camera: the scene's scene_camera.json, found by itself
    res = bop_results.load_results_csv(out / track_loop.POSES_CSV)
    assert len(res["im_id"]) == 2 * FRAMES and set(res["scene_id"].tolist()) == {seq["scene_id"]}
    for im_id in (0, FRAMES - 1):
        pose_json = tmp_path / f"predict_{im_id}.json"
        argv = ["predict", str(predictor_dir), str(seq["rgb"] / f"{im_id:06d}.jpg"), "--out", str(pose_json)]
        for o, b in boxes.items():
            argv += ["--box", box_arg(b), "--obj-id", str(o)]
        argv += ["--camera", str(seq["scene_dir"] / "scene_camera.json"), "--im-id", str(im_id)]
        assert cli.main(argv) == 0
        for p in json.loads(pose_json.read_text())["poses"]:
            row = np.flatnonzero((res["im_id"] == im_id) & (res["obj_id"] == p["obj_id"]))
            assert row.size == 1
            np.testing.assert_array_equal(res["R"][row[0]].reshape(9), p["R"])
            np.testing.assert_array_equal(res["t"][row[0]], p["t"])
    capsys.readouterr()
    assert cli.main(["evaluate", "--bop-root", str(seq_root), "--results", str(out / track_loop.POSES_CSV)]) == 0
    assert f"targets {2 * FRAMES}, estimates used {2 * FRAMES}" in capsys.readouterr().out


def test_refined_rows_equal_cvml_predict_refine(seq, seq_root, predictor_dir, tmp_path):
    """--refine --models with detections (the ground truth's visible boxes): each row is what
    `cvml predict --refine` gives for that frame and box, and the time goes to its own stage; with
    --previous-pose the first frame's row is still, and later frames also start from the track's
    previous pose; with fixed or followed boxes the refiner runs without the visible-box rule."""
    dets = tmp_path / "dets.json"
    dets.write_text(json.dumps(bop_results.gt_detections(seq["scene_id"], seq["gt"], seq["info"], [OBJ])))
    models, frames = seq_root / "models", 3
    runs = {}
    for name, extra in (("alone", []), ("prior", ["--previous-pose"])):
        out = tmp_path / name
        argv = [predictor_dir, seq["rgb"], "--detections", dets, "--refine", "--models", models, *extra]
        assert run_cli(*argv, "--max-frames", frames, "--out", out) == 0
        runs[name] = bop_results.load_results_csv(out / track_loop.POSES_CSV)
        assert len(runs[name]["im_id"]) == frames
        summary = track_loop.read_summary(out)
        assert summary["stages"]["refine"]["seconds"] > 0 and summary["refine"]["box_weight"] > 0
        assert summary["refine_from_previous_pose"] == (name == "prior")
    for im_id in (0, frames - 1):
        pose_json = tmp_path / f"predict_{im_id}.json"
        argv = ["predict", str(predictor_dir), str(seq["rgb"] / f"{im_id:06d}.jpg"), "--out", str(pose_json)]
        argv += ["--box", box_arg(gt_box(seq, im_id, OBJ)), "--obj-id", str(OBJ), "--refine", "--models", str(models)]
        argv += ["--camera", str(seq["scene_dir"] / "scene_camera.json"), "--im-id", str(im_id)]
        assert cli.main(argv) == 0
        (pose,) = json.loads(pose_json.read_text())["poses"]
        for name in ("alone", "prior") if im_id == 0 else ("alone",):
            row = np.flatnonzero(runs[name]["im_id"] == im_id)
            np.testing.assert_array_equal(runs[name]["R"][row[0]].reshape(9), pose["R"])
            np.testing.assert_array_equal(runs[name]["t"][row[0]], pose["t"])
        assert pose["t"] != pose["model_free"]["t"]  # the refinement did move the pose
    refiner = pred.load_refiner(pred.load_predictor(predictor_dir), models)
    followed = track_loop.refiner_for(refiner, track_boxes.FixedBoxes([gt_box(seq, 0, OBJ)], [OBJ]))
    assert (followed.config.box_weight, followed.config.box_margin_px) == (0.0, -1.0)
    assert track_loop.refiner_for(refiner, track_boxes.DetectionBoxes(dets, [OBJ, OTHER])) is refiner


def test_follow_stays_on_a_moving_object(seq, predictor_dir, tmp_path):
    """--follow from frame 0's box: every frame's box covers the object (IoU with its visible
    box > 0.5), while the first box alone soon does not; both objects at once."""
    out = tmp_path / "follow"
    first = {o: gt_box(seq, 0, o) for o in (OBJ, OTHER)}
    args = [predictor_dir, seq["rgb"], "--follow", "--out", out]
    for o, b in first.items():
        args += ["--box", box_arg(b), "--obj-id", o]
    assert run_cli(*args) == 0
    summary = track_loop.read_summary(out)
    assert summary["lost"] == [] and summary["lost_frames"] == 0 and summary["poses"] == 2 * FRAMES
    boxes = read_boxes(out)
    for track_id, obj_id in enumerate((OBJ, OTHER)):
        overlaps = [iou(boxes[(k, track_id)], gt_box(seq, k, obj_id)) for k in range(FRAMES)]
        fixed = [iou(first[obj_id], gt_box(seq, k, obj_id)) for k in range(FRAMES)]
        assert min(overlaps) > 0.5, overlaps
        assert min(fixed) < 0.5 < min(overlaps)  # the object did move away from its first box
    assert summary["boxes"]["kind"] == "follow" and all(0.5 <= s <= 2.0 for s in summary["boxes"]["scale"])


def test_followed_boxes_come_from_the_poses_before_smoothing(seq, predictor_dir, tmp_path):
    """follow.box_from_raw_pose (the default): the next box is the reprojection of the pose as
    estimated, so --smooth changes the poses written but not one box; with it off the boxes follow
    the filtered (lagging) poses."""
    base = [predictor_dir, seq["rgb"], "--follow", "--box", box_arg(gt_box(seq, 0, OBJ)), "--obj-id", OBJ]
    runs = {
        "raw": [],
        "smooth": ["--smooth"],
        "smoothed boxes": ["--smooth", "--follow-set", "follow.box_from_raw_pose=false"],
    }
    boxes = {}
    for name, extra in runs.items():
        assert run_cli(*base, *extra, "--out", tmp_path / name) == 0
        boxes[name] = (tmp_path / name / "boxes.csv").read_text()
    assert boxes["smooth"] == boxes["raw"]
    assert boxes["smoothed boxes"] != boxes["raw"]
    assert track_loop.read_summary(tmp_path / "smooth")["boxes"]["rule"]["box_from_raw_pose"] is True


def shifted_frames(image, step_px: int, count: int) -> list[np.ndarray]:
    """The image moved left by step_px more in each frame (black comes in from the right)."""
    height, width = image.shape[:2]
    return [
        cv2.warpAffine(image, np.float32([[1, 0, -step_px * k], [0, 1, 0]]), (width, height), borderValue=(0, 0, 0))
        for k in range(count)
    ]


_FOLLOW_K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
_CUBE = geometry.box_corners(np.full(3, -40.0), np.full(3, 80.0))  # 80 mm, centred on its origin


def _followed_cube(rule, t=(0.0, 0.0, 500.0)):
    """FollowBoxes on the cube seen head-on (R = I) at t mm through _FOLLOW_K, started in a 640 x
    480 image from the box of its own reprojection."""
    start = crop.bbox_from_points(geometry.project_points(_CUBE, np.eye(3), np.asarray(t), _FOLLOW_K))
    policy = track_boxes.FollowBoxes([start], [1], {1: _CUBE}, rule)
    policy.start((480, 640))
    return policy


def test_follow_holds_the_last_box_through_a_few_implausible_jumps():
    """A pose that jumps (the box would double) keeps the last box and marks the track held, for
    at most hold_frames frames in a row; a plausible pose resets the count; one jump more than
    that loses the track with the reason."""
    K, R, near, far = _FOLLOW_K, np.eye(3), np.array([0.0, 0.0, 500.0]), np.array([0.0, 0.0, 250.0])
    # The size clamp off: it would take a size jump in (as a box 1.3x the last ones), the held box is the rule here.
    policy = _followed_cube(track_boxes.FollowConfig(hold_frames=2, max_size_drift=0.0), near)

    def step(index, t):
        frame = policy.boxes(index, (480, 640))
        return frame, policy.update(index, frame, R[None], t[None], K, (480, 640))

    step(0, near)
    kept = policy.current[0].copy()
    for index in (1, 2):  # two jumps: held, the box unchanged
        _, events = step(index, far)
        assert events == [] and policy.held == {0} and np.array_equal(policy.current[0], kept)
    _, events = step(3, near)  # back: taken, the count reset
    assert events == [] and policy.held == frozenset()
    for index in (4, 5):
        assert step(index, far)[1] == []
    _, events = step(6, far)  # the third jump in a row: lost
    assert len(events) == 1 and "implausible: the box changed size" in events[0].reason
    assert policy.record()["held_frames"] == [[1, 2, 4, 5]] and policy.tracks_lost() == 1


def test_follow_keeps_the_box_size_near_its_recent_median():
    """follow.max_size_drift (on by default): a depth that creeps away frame by frame (each step
    within the growth limit) shrinks the followed box without bound when off; with it, the side
    stays within the factor of the last boxes' median, the frames it resized are recorded, and an
    unchanged size is left alone. Bad overrides are one-line errors."""
    K, R = _FOLLOW_K, np.eye(3)

    def follow(rule, depths):
        policy = _followed_cube(rule)
        sides = []
        for index, z in enumerate(depths):
            frame = policy.boxes(index, (480, 640))
            assert policy.update(index, frame, R[None], np.array([[0.0, 0.0, z]]), K, (480, 640)) == []
            sides.append(float(np.sqrt(policy.current[0][2] * policy.current[0][3])))
        return policy, np.array(sides)

    creep = 500.0 * 1.15 ** np.arange(8)  # x0.87 per frame: never a jump
    _, free = follow(track_boxes.FollowConfig(max_size_drift=0.0), creep)
    assert free[-1] < 0.4 * free[0]
    rule = track_boxes.FollowConfig()  # max_size_drift 1.3, size_window 10
    policy, kept = follow(rule, creep)
    history = np.concatenate([[free[0]], kept])  # the given box's side, then each frame's
    medians = np.array([np.median(history[max(0, i - 9) : i + 1]) for i in range(len(kept))])
    np.testing.assert_allclose(kept[2:], medians[2:] / 1.3)  # held at the factor below the median
    assert kept[-1] > 1.4 * free[-1] and policy.record()["size_clamped_frames"] == [[2, 3, 4, 5, 6, 7]]
    _, steady = follow(rule, np.full(4, 500.0))
    np.testing.assert_allclose(steady, free[0])  # an unchanged size is left alone
    off = track_boxes.follow_with_overrides(track_boxes.FollowConfig(), "follow.max_size_drift=0")
    assert off.max_size_drift == 0.0 and off.size_window == rule.size_window
    with pytest.raises(tracking.TrackError, match="unknown field follow.drift"):
        track_boxes.follow_with_overrides(track_boxes.FollowConfig(), "follow.drift=2")
    with pytest.raises(tracking.TrackError, match="max_size_drift: expected 0 .off. or a factor > 1, got 0.8"):
        track_boxes.follow_with_overrides(track_boxes.FollowConfig(), "follow.max_size_drift=0.8")


def test_follow_loses_a_track_the_image_no_longer_supports():
    """follow.min_fit_score / poor_fit_frames: a refined track whose fit score stays under the
    floor for that many frames in a row is lost, with the reason; a good score in between starts
    the count again, rows without a score (not refined, NaN) leave it, and 0 turns the rule off."""
    K, R, t = _FOLLOW_K, np.eye(3), np.array([0.0, 0.0, 500.0])

    def follow(rule, scores):
        policy = _followed_cube(rule)
        for index, score in enumerate(scores):
            frame = policy.boxes(index, (480, 640))
            events = policy.update(index, frame, R[None], t[None], K, (480, 640), fit_scores=np.array([score]))
            if events:
                return index, events[0].reason
        return None, ""

    rule = track_boxes.FollowConfig(poor_fit_frames=3)  # min_fit_score 0.2
    index, reason = follow(rule, [0.8, 0.1, -np.inf, 0.5, 0.1, 0.0, 0.15, 0.9])
    assert index == 6 and "fit score under 0.2 for 3 frames" in reason
    assert follow(rule, [0.8, 0.1, np.nan, 0.1, 0.5, 0.1, 0.1, 0.9]) == (None, "")  # NaN: no score, no count
    assert follow(rule, [0.8, 0.1, 0.1, np.nan, 0.1]) == (4, reason)
    assert follow(track_boxes.FollowConfig(min_fit_score=0.0), [0.0] * 8) == (None, "")
    with pytest.raises(tracking.TrackError, match="poor_fit_frames: expected >= 1 frames, got 0"):
        track_boxes.follow_with_overrides(track_boxes.FollowConfig(), "follow.poor_fit_frames=0")


def test_follow_keeps_the_box_shape_near_its_recent_median():
    """follow.drift_per_side (on by default): a pose that flips to another view reprojects a box
    of the same area but another shape; the width and height are each kept within
    max_size_drift of their own recent medians, where the side rule alone takes the new shape."""
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    bar = geometry.box_corners(np.array([-80.0, -20.0, -20.0]), np.array([160.0, 40.0, 40.0]))
    t = np.array([0.0, 0.0, 600.0])
    flat, upright = np.eye(3), cv2.Rodrigues(np.array([0.0, 0.0, np.pi / 2]))[0]
    start = crop.bbox_from_points(geometry.project_points(bar, flat, t, K))

    def follow(rule):
        policy = track_boxes.FollowBoxes([start], [1], {1: bar}, rule)
        policy.start((480, 640))
        for index, R in enumerate([flat] * 4 + [upright]):
            frame = policy.boxes(index, (480, 640))
            assert policy.update(index, frame, R[None], t[None], K, (480, 640)) == []
        return policy

    sides_only = follow(track_boxes.FollowConfig(drift_per_side=False))
    w, h = sides_only.current[0][2:]
    assert h > 3 * w and sides_only.record()["size_clamped_frames"] == [[]]  # the new shape, area unchanged
    per_side = follow(track_boxes.FollowConfig())
    w, h = per_side.current[0][2:]
    np.testing.assert_allclose([w, h], [start[2] / 1.3, start[3] * 1.3])
    assert per_side.record()["size_clamped_frames"] == [[4]]


def _painted_cube(t, scale: float = 1.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(a 640 x 480 RGB image of a smooth random backdrop with the cube's outline at (R = I, t mm)
    painted in stripes of orange and blue, the outline's mask); the cube scaled about its centre."""
    rng = np.random.default_rng(seed)
    backdrop = cv2.resize(
        rng.integers(40, 140, (12, 16, 3)).astype(np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC
    )
    backdrop[..., 2] = backdrop[..., 1]  # greys and greens: nothing orange or blue behind the cube
    mask = refind.outline_mask(_CUBE * scale, np.eye(3), np.asarray(t, np.float64), _FOLLOW_K, (480, 640))
    stripes = np.where((np.arange(640) // 6 % 2)[None, :, None] > 0, [240, 140, 20], [30, 60, 220]).astype(np.uint8)
    image = np.where(mask[..., None] > 0, np.broadcast_to(stripes, (480, 640, 3)), backdrop)
    return image, mask


def test_colour_proposals_find_the_object_where_it_moved_and_at_another_size():
    """refind.learn on one frame's outline, refind.proposals on a frame where the object moved 200
    px and shrank to 0.6 of its size: the best window overlaps it (IoU > 0.5); the second one, on
    the backdrop, is not near it, and a backdrop alone gives no window at all."""
    image, mask = _painted_cube((0.0, 0.0, 500.0))
    box = crop.bbox_from_points(np.argwhere(mask)[:, ::-1].astype(np.float64))
    model = refind.learn(None, image, mask, box)
    moved, moved_mask = _painted_cube((160.0, 60.0, 500.0), scale=0.6, seed=1)
    truth = crop.bbox_from_points(np.argwhere(moved_mask)[:, ::-1].astype(np.float64))
    found = refind.proposals(model, moved, count=3)
    assert len(found) >= 1 and iou(found[0], truth) > 0.5, (found, truth)
    assert all(iou(b, truth) < 0.2 for b in found[1:])
    backdrop = np.where(moved_mask[..., None] > 0, 90, moved).astype(np.uint8)
    assert len(refind.proposals(model, backdrop, count=3)) == 0


def test_follow_finds_a_lost_track_again_by_its_colours():
    """follow.refind: a track lost by the fit rule gets candidate boxes (from colours learned in
    frames that fit well) once it is given frames; accepted() keeps the candidate whose pose fits
    best if it reaches refind_score, none otherwise (NaN never); the kept row resumes the track
    (a FoundTrack), then it is followed again. refind off, or no frames given: lost for good. A
    followed track whose last fit was doubtful gets the candidates beside its own box."""
    K, R = _FOLLOW_K, np.eye(3)
    t0, t1 = np.array([0.0, 0.0, 500.0]), np.array([160.0, 60.0, 500.0])
    image0, _ = _painted_cube(t0)
    image1, _ = _painted_cube(t1, seed=1)

    def lose(rule, image):
        policy = _followed_cube(rule)
        for index, score in enumerate([0.9, 0.9, 0.1, 0.1]):
            frame = policy.boxes(index, (480, 640), image)
            scores = np.full(len(frame.boxes), score)  # the candidates (after a poor fit) fit as poorly
            kept = policy.accepted(frame, scores)
            assert frame.track_ids[kept].tolist() == [0] and not np.any(frame.rows(kept).candidate)
            events = policy.update(index, frame.rows(kept), R[None], t0[None], K, (480, 640), scores[kept], image)
        assert [type(e) for e in events] == [track_boxes.LostTrack] and policy.tracks_lost() == 1
        return policy

    rule = track_boxes.FollowConfig(poor_fit_frames=2)
    policy = lose(rule, image0)
    frame = policy.boxes(4, (480, 640), image1)
    assert frame.candidate is not None and frame.candidate.all() and set(frame.track_ids.tolist()) == {0}
    truth = crop.bbox_from_points(geometry.project_points(_CUBE, R, t1, K))
    assert iou(frame.boxes[0], truth) > 0.5
    scores = np.linspace(0.8, 0.3, len(frame.boxes))
    assert policy.accepted(frame, np.full(len(frame.boxes), 0.5)).tolist() == []  # under refind_score 0.6
    assert policy.accepted(frame, np.full(len(frame.boxes), np.nan)).tolist() == []
    assert policy.accepted(frame, scores[::-1]).tolist() == [len(frame.boxes) - 1]
    kept = policy.accepted(frame, scores)
    assert kept.tolist() == [0]
    events = policy.update(4, frame.rows(kept), R[None], t1[None], K, (480, 640), scores[kept], image1)
    assert [type(e) for e in events] == [track_boxes.FoundTrack] and events[0].frame == 4
    assert "found again in frame 4 (fit score 0.80)" in events[0].message()
    assert policy.tracks_lost() == 0 and policy.boxes(5, (480, 640), image1).candidate is None
    assert iou(policy.current[0], truth) > 0.8  # followed on from the pose found
    record = policy.record()
    # Frame 3's second look (after the first poor fit) found only the track's own box, not tried again;
    # frame 4 (lost) searched.
    assert record["searched_frames"] == [1] and [e.frame for e in policy.found] == [4]
    for other, image in ((track_boxes.FollowConfig(poor_fit_frames=2, refind=False), image0), (rule, None)):
        policy = lose(other, image)
        assert policy.boxes(4, (480, 640), image1).candidate is None and policy.tracks_lost() == 1
    # A second look before the loss: after one poor fit the candidates come beside the track's own
    # box; the better-fitting one (over refind_score) takes over, the track never lost.
    policy = _followed_cube(rule)
    for index, score in enumerate([0.9, 0.9, 0.1]):
        policy.update(index, policy.boxes(index, (480, 640), image0), R[None], t0[None], K, (480, 640), [score], image0)
    frame = policy.boxes(3, (480, 640), image1)
    assert frame.candidate.tolist() == [False] + [True] * (len(frame.boxes) - 1)
    scores = np.array([0.3, 0.7] + [0.2] * (len(frame.boxes) - 2))
    assert policy.accepted(frame, np.array([0.8, 0.7] + [0.2] * (len(frame.boxes) - 2))).tolist() == [0]
    # Over refind_score but under learn_score: not enough to take over from the track's own box.
    assert policy.accepted(frame, np.array([0.3, 0.65] + [0.2] * (len(frame.boxes) - 2))).tolist() == [0]
    kept = policy.accepted(frame, scores)
    assert kept.tolist() == [1]
    (event,) = policy.update(3, frame.rows(kept), R[None], t1[None], K, (480, 640), scores[kept], image1)
    assert isinstance(event, track_boxes.FoundTrack) and not event.was_lost and "better box" in event.message()
    assert policy.tracks_lost() == 0 and policy.lost == [] and iou(policy.current[0], truth) > 0.8
    # The second look comes from a fit under look_below (0.6), above the lost rule's floor; 0: never.
    for look, expect in ((0.6, True), (0.0, False)):
        policy = _followed_cube(dataclasses.replace(rule, look_below=look))
        for index, score in enumerate([0.9, 0.9, 0.5]):
            frame = policy.boxes(index, (480, 640), image0)
            policy.update(index, frame, R[None], t0[None], K, (480, 640), [score], image0)
        assert (policy.boxes(3, (480, 640), image1).candidate is not None) == expect
    with pytest.raises(tracking.TrackError, match="refind_score, learn_score in"):
        track_boxes.follow_with_overrides(track_boxes.FollowConfig(), "follow.refind_score=0")
    with pytest.raises(tracking.TrackError, match="look_below: expected a fit score in"):
        track_boxes.follow_with_overrides(track_boxes.FollowConfig(), "follow.look_below=2")


def test_lost_track_rule_fires_when_the_object_leaves(seq, predictor_dir, tmp_path):
    """The frame slides left until the object is out: the track follows it to the border and is
    lost, with the reason, when less than half of its box is inside; no rows after that."""
    step, count = 10, 40
    write_mp4(tmp_path / "exit.mp4", shifted_frames(sequence_frames(seq)[0], step, count))
    box = gt_box(seq, 0, OBJ)
    out = tmp_path / "out"
    camera = seq["scene_dir"] / "scene_camera.json"
    assert (
        run_cli(
            predictor_dir,
            tmp_path / "exit.mp4",
            "--box",
            box_arg(box),
            "--obj-id",
            OBJ,
            "--follow",
            "--camera",
            camera,
            "--out",
            out,
        )
        == 0
    )
    summary = track_loop.read_summary(out)
    assert len(summary["lost"]) == 1
    lost = summary["lost"][0]
    assert "left the image" in lost["reason"]
    # The true box's share inside the image, frame by frame: the rule (half of the box inside)
    # fires a few frames from where the truth crosses a half (the box lags a little; once
    # clipped, the object's cut-off part is estimated short).
    inside = [max(0.0, min(box[2], box[0] + box[2] - step * k)) / box[2] for k in range(count)]
    crossing = next(k for k, f in enumerate(inside) if f < 0.5)
    assert crossing - 2 <= lost["frame"] <= crossing + 5 < count
    res = bop_results.load_results_csv(out / track_loop.POSES_CSV)
    assert res["im_id"].tolist() == list(range(lost["frame"]))
    assert summary["lost_frames"] == count - lost["frame"] and summary["frames"] == count
    with video.open_source(out / track_loop.VIDEO_MP4) as played:
        assert played.count == count  # every frame is in the video, lost or not
    boxes = read_boxes(out)
    for k in range(lost["frame"] - 2):
        truth = box - np.array([step * k, 0, 0, 0])
        assert iou(boxes[(k, 0)], track_boxes.clip_box(truth, 640, 480)) > 0.4


def test_a_track_whose_object_jumped_away_is_found_again(seq, seq_root, predictor_dir, tmp_path):
    """--follow --refine: after a few frames of the sequence the picture jumps 200 px left (as an
    object that moved while hidden): the followed box is left on the backdrop, its fit drops, and
    the track goes on from a candidate box where the object is (found by its colours, checked by
    the fit), either at once (a second look after the first poor fit) or after the fit rule lost
    it (those frames have no rows and count as lost); then it is followed to the end."""
    jump, before, after = 200, 5, 10
    frames = sequence_frames(seq)[:before]
    frames += shifted_frames(frames[-1], jump, 2)[1:] * after
    write_mp4(tmp_path / "jump.mp4", frames)
    out = tmp_path / "out"
    camera = seq["scene_dir"] / "scene_camera.json"
    args = [predictor_dir, tmp_path / "jump.mp4", "--box", box_arg(gt_box(seq, 0, OBJ)), "--obj-id", OBJ, "--follow"]
    args += ["--refine", "--models", seq_root / "models", "--camera", camera, "--out", out]
    # This tiny predictor fits its frames at 0.70-0.74 and the backdrop at 0.27-0.45.
    rule = ["--follow-set", "follow.min_fit_score=0.5", "--follow-set", "follow.poor_fit_frames=2"]
    assert run_cli(*args, *rule) == 0
    summary = track_loop.read_summary(out)
    (found,) = summary["found_again"]
    assert before < found["frame"] < len(frames)
    assert found["fit_score"] >= summary["boxes"]["rule"]["refind_score"]
    res = bop_results.load_results_csv(out / track_loop.POSES_CSV)
    missing = sorted(set(range(len(frames))) - set(res["im_id"].tolist()))
    if summary["lost"]:
        (lost,) = summary["lost"]
        assert "no longer supports the pose" in lost["reason"] and found["was_lost"]
        assert missing == list(range(lost["frame"], found["frame"]))
    else:
        assert missing == [] and not found["was_lost"]
    assert summary["lost_frames"] == len(missing) and summary["boxes"]["searched_frames"][0] >= 1
    truth = track_boxes.clip_box(gt_box(seq, before - 1, OBJ) - np.array([jump, 0, 0, 0]), 640, 480)
    boxes = read_boxes(out)
    for k in range(found["frame"], len(frames)):
        assert iou(boxes[(k, 0)], truth) > 0.4, (k, boxes[(k, 0)], truth)


def test_ctrl_c_leaves_complete_readable_outputs(seq, predictor_dir, tmp_path):
    """SIGINT to a running `cvml track`: exit 130, and poses.csv, summary.json and a playable
    track.mp4 hold the same frames, 0..n-1, n > 0."""
    long_clip = tmp_path / "long.mp4"
    write_mp4(long_clip, sequence_frames(seq) * 60)  # 600 frames: far more than run before the signal
    out = tmp_path / "out"
    camera = seq["scene_dir"] / "scene_camera.json"
    argv = [
        sys.executable,
        "-m",
        "cvmljax.cli",
        "track",
        str(predictor_dir),
        str(long_clip),
        "--out",
        str(out),
        "--box",
        box_arg(gt_box(seq, 0, OBJ)),
        "--obj-id",
        str(OBJ),
        "--camera",
        str(camera),
        "--no-progress",
    ]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Until the first rewrite (FLUSH_EVERY frames done); a loaded machine takes minutes to get there.
        deadline = time.time() + 900
        while not (out / track_loop.SUMMARY_JSON).is_file() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()
        assert (out / track_loop.SUMMARY_JSON).is_file(), "no frame done in 15 minutes"
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    summary = track_loop.read_summary(out)
    n = summary["frames"]
    assert 0 < n < 600 and summary["stopped"] == "interrupted (Ctrl-C)" and not summary["complete"]
    res = bop_results.load_results_csv(out / track_loop.POSES_CSV)
    assert res["im_id"].tolist() == list(range(n))
    with video.open_source(out / track_loop.VIDEO_MP4) as played:
        assert played.count == n and sum(1 for _ in played.frames()) == n
    assert summary["outputs"]["video_frames"] == n
    assert not list(out.glob(".*tmp*"))  # no temporary left behind


def test_broken_frame_stops_with_the_frames_before_it(seq, predictor_dir, tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(6):
        data = (seq["rgb"] / f"{i:06d}.jpg").read_bytes()
        (folder / f"{i:06d}.jpg").write_bytes(data[: len(data) // 2] if i == 4 else data)
    out = tmp_path / "out"
    camera = seq["scene_dir"] / "scene_camera.json"
    code = run_cli(
        predictor_dir, folder, "--box", box_arg(gt_box(seq, 0, OBJ)), "--obj-id", OBJ, "--camera", camera, "--out", out
    )
    assert code == 1
    assert "000004.jpg" in capsys.readouterr().out
    summary = track_loop.read_summary(out)
    assert summary["frames"] == 4 and "000004.jpg" in summary["stopped"] and not summary["complete"]
    assert bop_results.load_results_csv(out / track_loop.POSES_CSV)["im_id"].tolist() == [0, 1, 2, 3]
    with video.open_source(out / track_loop.VIDEO_MP4) as played:
        assert played.count == 4


def _bad_sources(tmp_path: Path, seq) -> dict:
    (tmp_path / "text.mp4").write_text("not a video\n")
    (tmp_path / "empty").mkdir()
    sizes = tmp_path / "sizes"
    sizes.mkdir()
    frame = images.read_rgb(seq["rgb"] / "000000.jpg")
    atomic_png(sizes / "0.png", frame)
    atomic_png(sizes / "1.png", frame)
    atomic_png(sizes / "2.png", frame[:240, :320])
    plain = tmp_path / "plain"  # no BOP scene around it: no scene_camera.json to fall back on
    plain.mkdir()
    atomic_png(plain / "0.png", frame)
    dets = tmp_path / "dets.json"
    dets.write_text(json.dumps([{"scene_id": 1, "image_id": 0, "category_id": 9, "bbox": [1, 2, 30, 40], "score": 1}]))
    return {"text": tmp_path / "text.mp4", "empty": tmp_path / "empty", "sizes": sizes, "dets": dets, "plain": plain}


@pytest.mark.parametrize(
    "case, message",
    [
        ("unreadable video", "text.mp4: not a video OpenCV can read"),
        ("missing video", "nothing.mp4: no such video file, image folder or camera index"),
        ("empty folder", "empty: no images in the folder"),
        ("camera", "camera 37: cannot be opened"),
        ("box outside", "--box 1 [600.0, 10.0, 80.0, 50.0]: outside the 640x480 first frame"),
        ("size change", "2.png: 320x240 px, the first frame is 640x480; every frame must have one size"),
        ("unknown obj-id", "--obj-id 7: not in this predictor (it holds [1, 2])"),
        ("unknown detection", "dets.json: obj_id 9: not in this predictor"),
        ("no camera", "the camera is needed"),
        ("no boxes", "no boxes: give --box"),
        ("follow detections", "--follow starts from --box boxes"),
        ("bad box", "--box '1,2,3': expected four numbers"),
        ("smooth set", "override 'smooth.speed=1': unknown field smooth.speed (known: rot_min_cutoff_hz,"),
        ("refine without models", "--refine needs the objects' meshes: --models DIR"),
        ("refine set alone", "--refine-set only applies with --refine"),
        ("previous pose alone", "--previous-pose only applies with --refine"),
        ("follow set alone", "--follow-set only applies with --follow"),
        ("follow set field", "override 'follow.speed=1': unknown field follow.speed (known: min_inside,"),
        ("refine set field", "override 'speed=1': expected SECTION.FIELD=VALUE, e.g. refine."),
    ],
)
def test_bad_inputs_are_one_line_errors(case, message, seq, predictor_dir, tmp_path, capsys):
    src = _bad_sources(tmp_path, seq)
    box = ["--box", box_arg(gt_box(seq, 0, OBJ)), "--obj-id", str(OBJ)]
    camera = ["--camera", str(seq["scene_dir"] / "scene_camera.json")]
    source = {
        "unreadable video": src["text"],
        "missing video": tmp_path / "nothing.mp4",
        "empty folder": src["empty"],
        "camera": "37",
        "size change": src["sizes"],
        "no camera": src["plain"],
    }.get(case, seq["rgb"])
    extra = {
        "box outside": ["--box", "600,10,80,50", "--obj-id", str(OBJ)],
        "unknown obj-id": ["--box", "10,10,50,50", "--obj-id", "7"],
        "unknown detection": ["--detections", str(src["dets"])],
        "no camera": box,
        "no boxes": [],
        "follow detections": ["--detections", str(src["dets"]), "--follow"],
        "bad box": ["--box", "1,2,3", "--obj-id", "1"],
        "smooth set": [*box, "--smooth", "--smooth-set", "smooth.speed=1"],
        "refine without models": [*box, "--refine"],
        "refine set alone": [*box, "--refine-set", "refine.truncate_px=3"],
        "previous pose alone": [*box, "--previous-pose"],
        "follow set alone": [*box, "--follow-set", "follow.max_size_drift=1.2"],
        "follow set field": [*box, "--follow", "--follow-set", "follow.speed=1"],
        "refine set field": [
            *box,
            "--refine",
            "--models",
            str(seq["scene_dir"].parents[1] / "models"),
            "--refine-set",
            "speed=1",
        ],
    }.get(case, box)
    if case != "no camera":
        extra = extra + camera
    code = cli.main(["track", str(predictor_dir), str(source), "--out", str(tmp_path / "out"), *extra, "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("cvml track: error: ") and "\n" not in err and message in err, err
    if case == "size change":  # the frames before the change are kept, complete
        assert track_loop.read_summary(tmp_path / "out")["frames"] == 2


def test_smoothing_halves_the_jitter_of_a_still_object(seq, predictor_dir, tmp_path):
    """A still camera on the figure, sensor noise in every frame: --smooth's poses jitter less
    than half as much as the raw ones (rotation and translation), and stay valid rotations."""
    rng = np.random.default_rng(7)
    frame = sequence_frames(seq)[0].astype(np.float32)
    folder = tmp_path / "still"
    for k in range(40):
        noisy = np.clip(frame + rng.normal(0.0, 6.0, frame.shape), 0, 255).astype(np.uint8)
        atomic_png(folder / f"{k:03d}.png", noisy)
    camera = seq["scene_dir"] / "scene_camera.json"
    box = box_arg(gt_box(seq, 0, OBJ))
    pose = next(p for p in seq["gt"][0] if p.obj_id == OBJ)
    jitter = {}
    for name, extra in (("raw", []), ("smooth", ["--smooth"])):
        out = tmp_path / name
        assert (
            run_cli(predictor_dir, folder, "--box", box, "--obj-id", OBJ, "--camera", camera, "--out", out, *extra) == 0
        )
        res = bop_results.load_results_csv(out / track_loop.POSES_CSV)  # validates every rotation
        still_R, still_t = np.repeat(pose.cam_R_m2c[None], 40, 0), np.repeat(pose.cam_t_m2c[None], 40, 0)
        jitter[name] = track_seq.pose_jitter(res["R"], res["t"], still_R, still_t)
    assert jitter["raw"]["rotation_deg"] > 0 and jitter["raw"]["translation_mm"] > 0
    assert jitter["smooth"]["rotation_deg"] < 0.5 * jitter["raw"]["rotation_deg"]
    assert jitter["smooth"]["translation_mm"] < 0.5 * jitter["raw"]["translation_mm"]
    assert track_loop.read_summary(tmp_path / "smooth")["smooth"] == dataclasses.asdict(track_smooth.SmoothConfig())


def test_track_sequence_reports_for_the_demo(seq_root, predictor, tmp_path):
    """track_sequence, the demo's last stage: --follow from the first GT boxes, scored against the
    ground truth, with the video, its strip and the mesh drawn from the sequence's models."""
    report = track_seq.track_sequence(predictor, seq_root, tmp_path / "demo", smooth=track_smooth.SmoothConfig())
    assert report["frames"] == FRAMES and report["fps"] > 0 and report["lost_frames"] == 0
    assert set(report["per_object"]) == {OBJ, OTHER}
    for obj in report["per_object"].values():
        assert obj["poses"] == FRAMES and obj["missing_frames_visible"] == 0
        assert obj["translation_error_mm_median"] < 100.0  # the follow boxes stayed on the objects
    assert 0 <= report["rotation_error_deg_median"] <= 180 and report["summary"]["mesh_overlay"]
    assert images.read_rgb(report["strip"]).shape == (240, 4 * 320, 3)
    with video.open_source(report["video"]) as played:
        assert played.count == FRAMES
    gt_run = track_seq.track_sequence(predictor, seq_root, tmp_path / "gt", follow=False, strip=0)
    assert gt_run["strip"] is None and gt_run["summary"]["boxes"]["kind"] == "detections"


def test_one_euro_filter_on_so3():
    """Constant input passes unchanged; noise about a still pose is damped by more than half;
    a steady turn is trailed by the low-pass's lag, less with the speed gain; outputs are rotations."""
    rng = np.random.default_rng(0)
    R0, t0 = track_smooth.so3_exp([0.3, -0.2, 0.5]), np.array([10.0, -20.0, 700.0])
    f = track_smooth.OneEuroPose(track_smooth.SmoothConfig(), fps=30)
    for _ in range(5):
        R, t = f(R0, t0)
    np.testing.assert_allclose(R, R0, atol=1e-12)
    np.testing.assert_allclose(t, t0, atol=1e-12)
    f = track_smooth.OneEuroPose(track_smooth.SmoothConfig(), fps=30)
    noisy = [(R0 @ track_smooth.so3_exp(rng.normal(0, 0.03, 3)), t0 + rng.normal(0, 5.0, 3)) for _ in range(90)]
    out = [f(R, t) for R, t in noisy]
    err_in = np.median([np.degrees(np.linalg.norm(track_smooth.so3_log(R0.T @ R))) for R, _ in noisy])
    err_out = np.median([np.degrees(np.linalg.norm(track_smooth.so3_log(R0.T @ R))) for R, _ in out[30:]])
    assert err_out < 0.5 * err_in
    assert np.median([np.linalg.norm(t - t0) for _, t in out[30:]]) < 0.5 * np.median(
        [np.linalg.norm(t - t0) for _, t in noisy]
    )
    for R, _ in out:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    turn = [track_smooth.so3_exp([0.0, 0.0, np.deg2rad(2.0) * k]) for k in range(60)]  # 60 deg/s
    lag = {}
    for beta in (0.0, 2.0):  # the cutoff rises with the speed: less lag
        f = track_smooth.OneEuroPose(track_smooth.SmoothConfig(rot_beta=beta), fps=30)
        lag[beta] = [np.degrees(np.linalg.norm(track_smooth.so3_log(R.T @ f(R, t0)[0]))) for R in turn][-1]
    assert 0 < lag[2.0] < 0.5 * lag[0.0]
    # A first-order low-pass trails a steady turn by speed * (1 - alpha) / alpha per frame.
    alpha = 1.0 / (1.0 + 30.0 / (2 * np.pi * track_smooth.SmoothConfig().rot_min_cutoff_hz))
    assert lag[0.0] == pytest.approx(2.0 * (1 - alpha) / alpha, rel=0.02)


def test_smoother_restarts_a_track_that_went_on_from_a_candidate_box():
    """The Smoother filters a track frame after frame, and starts afresh (the pose as given) where the
    track went on from a candidate box: a track found elsewhere does not inherit the filter of the
    pose it left."""
    smoother = track_smooth.Smoother(track_smooth.SmoothConfig(), fps=30)
    R0, R1 = np.eye(3), track_smooth.so3_exp([0.0, 0.0, 1.0])
    t0, t1 = np.array([0.0, 0.0, 700.0]), np.array([200.0, 0.0, 700.0])

    def frame(index, R, t, candidate):
        boxes = track_boxes.FrameBoxes(np.zeros(1, np.int64), np.ones(1, np.int64), np.zeros((1, 4)), np.ones(1))
        boxes = dataclasses.replace(boxes, candidate=np.array([candidate]))
        R, t = R[None].copy(), t[None].copy()
        smoother(index, boxes, R, t)
        return R[0], t[0]

    for index in range(3):
        frame(index, R0, t0, False)
    R, t = frame(3, R1, t1, False)
    assert np.linalg.norm(t - t1) > 50.0  # filtered: it trails the jump
    R, t = frame(4, R1, t1, True)
    np.testing.assert_array_equal(t, t1)
    np.testing.assert_array_equal(R, R1)


def test_pose_jitter_of_hand_worked_sequences():
    """An estimate that moves exactly as the truth has no jitter, whatever its constant offset;
    one alternating +-1 deg about a still truth has 2 deg; NaN frames break the pairs."""
    truth_R = np.stack([track_smooth.so3_exp([0.0, np.deg2rad(3.0) * k, 0.0]) for k in range(5)])
    truth_t = np.array([[5.0 * k, 0.0, 800.0] for k in range(5)])
    offset = track_smooth.so3_exp([0.1, 0.0, 0.0])
    j = track_seq.pose_jitter(truth_R @ offset, truth_t + 40.0, truth_R, truth_t)
    assert j["rotation_deg"] == pytest.approx(0.0, abs=1e-6) and j["translation_mm"] == pytest.approx(0.0, abs=1e-9)
    assert j["true_change_rotation_deg"] == pytest.approx(3.0) and j["pairs"] == 4
    still = np.repeat(np.eye(3)[None], 5, 0)
    wobble = np.stack([track_smooth.so3_exp([0.0, 0.0, np.deg2rad(1.0) * (-1) ** k]) for k in range(5)])
    t = np.zeros((5, 3))
    assert track_seq.pose_jitter(wobble, t, still, t)["rotation_deg"] == pytest.approx(2.0)
    t_nan = t.copy()
    t_nan[2] = np.nan
    assert track_seq.pose_jitter(wobble, t_nan, still, t)["pairs"] == 2


def test_mesh_overlay_matches_the_rendered_mask(seq, seq_root):
    """The OpenCV mesh render at the GT pose covers the object as the renderer's mask does
    (IoU > 0.85: the mesh is simplified), and blends over the frame inside the silhouette only."""
    meshes = mo.load_draw_meshes(seq_root / "models", [OBJ, OTHER])
    for obj_id, mesh in meshes.items():
        assert len(mesh.faces) <= mo.MAX_FACES
        inst = next(k for k, p in enumerate(seq["gt"][0]) if p.obj_id == obj_id)
        pose = seq["gt"][0][inst]
        rgb, mask = mo.render(mesh, pose.cam_R_m2c, pose.cam_t_m2c, seq["K"], (480, 640))
        truth = cv2.imread(str(seq["scene_dir"] / "mask" / f"000000_{inst:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        assert (mask & truth).sum() / (mask | truth).sum() > 0.85
        frame = images.read_rgb(seq["rgb"] / "000000.jpg")
        blended = mo.blend(frame, rgb, mask)
        outside = ~cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        np.testing.assert_array_equal(blended[outside], frame[outside])
        assert np.any(blended[mask] != frame[mask])
    assert mo.render(meshes[OBJ], np.eye(3), np.array([0.0, 0.0, 10.0]), seq["K"], (480, 640)) is None


def test_models_draw_the_mesh_side_by_side(seq, seq_root, predictor_dir, tmp_path):
    out = tmp_path / "mesh"
    assert (
        run_cli(
            predictor_dir,
            seq["rgb"],
            "--box",
            box_arg(gt_box(seq, 0, OBJ)),
            "--obj-id",
            OBJ,
            "--models",
            seq_root / "models",
            "--side-by-side",
            "--max-frames",
            3,
            "--out",
            out,
        )
        == 0
    )
    with video.open_source(out / track_loop.VIDEO_MP4) as played:
        assert played.size == (1280, 480) and played.count == 3
        first = next(played.frames()).image
    assert first[:, 640:].any() and track_loop.read_summary(out)["mesh_overlay"]
