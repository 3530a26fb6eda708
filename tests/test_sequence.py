"""data_prep.sequence (`cvml synth --sequence`): a BOP split of one scene along a smooth camera
path; objects fixed in the world, GT per frame, frames independent of how they are split
between workers, posts on the path that hide the objects for a while, scoring by cvml evaluate."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cvmljax import cli
from cvmljax.bopkit import bop, bop_results, metrics
from data_prep import layouts, scene_job, sequence
from data_prep import objects as objects_lib

FRAMES = 6
SIZE = (320, 240)


@pytest.fixture(scope="module")
def seq_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("sequence") / "seq"
    sequence.generate_sequence(root, FRAMES, width=SIZE[0], height=SIZE[1], progress=False)
    return root


def _poses(root):
    gt = bop.load_scene_gt(root / "test" / "000001" / "scene_gt.json")
    return gt, {o: np.stack([_T(next(p for p in gt[i] if p.obj_id == o)) for i in range(FRAMES)]) for o in (1, 2)}


def _T(pose) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = pose.cam_R_m2c, pose.cam_t_m2c
    return T


def test_a_bop_split_with_ground_truth_per_frame(seq_root):
    dataset = bop.load_dataset(seq_root, "test")
    assert list(dataset.scenes) == [sequence.SCENE_ID]
    scene = dataset.scenes[sequence.SCENE_ID]
    assert sorted(scene.gt) == list(range(FRAMES)) and sorted(scene.camera) == list(range(FRAMES))
    for im_id in range(FRAMES):
        assert dataset.image_path(sequence.SCENE_ID, im_id).name == f"{im_id:06d}.jpg"
        assert {p.obj_id for p in scene.gt[im_id]} == {1, 2}  # the demo's figure and mug
    np.testing.assert_allclose(scene.camera[0].K, sequence.camera_K(*SIZE))
    assert json.loads((seq_root / "camera.json").read_text())["width"] == SIZE[0]
    config = json.loads((seq_root / "sequence_config.json").read_text())
    assert config["frames"] == FRAMES and config["obj_ids"] == [1, 2]


def test_objects_stay_put_while_the_camera_moves_smoothly(seq_root):
    """The objects' relative pose is the same in every frame (they are fixed in the world); the
    camera turns and moves a little from frame to frame."""
    _, T = _poses(seq_root)
    relative = np.linalg.inv(T[1]) @ T[2]  # mug in the figure's frame, per frame
    np.testing.assert_allclose(relative, np.repeat(relative[:1], FRAMES, 0), atol=1e-6)
    turn = metrics.rotation_error_deg(T[1][1:, :3, :3], T[1][:-1, :3, :3])
    step = np.linalg.norm(T[1][1:, :3, 3] - T[1][:-1, :3, 3], axis=1)
    assert np.all(turn > 0.2) and np.all(turn < 4.0)
    assert np.all(step > 1.0) and np.all(step < 30.0)


def test_targets_and_detections_follow_the_ground_truth(seq_root):
    gt = bop.load_scene_gt(seq_root / "test" / "000001" / "scene_gt.json")
    info = bop.load_scene_gt_info(seq_root / "test" / "000001" / "scene_gt_info.json")
    targets = bop.load_test_targets(seq_root / sequence.TARGETS_FILE)
    visible = {(i, p.obj_id) for i in gt for p, g in zip(gt[i], info[i]) if g.visib_fract >= scene_job.VISIB_MIN}
    assert set(zip(targets["im_id"].tolist(), targets["obj_id"].tolist())) == visible
    dets = bop_results.load_detections(seq_root / sequence.DETECTIONS_FILE)
    for im_id, obj_id, box in zip(dets["im_id"], dets["obj_id"], dets["bbox"]):
        inst = next(k for k, p in enumerate(gt[int(im_id)]) if p.obj_id == obj_id)
        np.testing.assert_array_equal(box, info[int(im_id)][inst].bbox_visib)


def test_cvml_evaluate_scores_a_results_file(seq_root, tmp_path, capsys):
    """The ground truth written as a results CSV scores 1.0; a pose off by 30 degrees scores less."""
    gt, _ = _poses(seq_root)
    rows = [(i, p) for i in sorted(gt) for p in gt[i]]
    for name, turn in (("exact", 0.0), ("off", 30.0)):
        c, s = np.cos(np.deg2rad(turn)), np.sin(np.deg2rad(turn))
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        results = {
            "scene_id": np.full(len(rows), sequence.SCENE_ID),
            "im_id": np.array([i for i, _ in rows]),
            "obj_id": np.array([p.obj_id for _, p in rows]),
            "score": np.ones(len(rows)),
            "R": np.stack([p.cam_R_m2c @ Rz for _, p in rows]),
            "t": np.stack([p.cam_t_m2c for _, p in rows]),
            "time": np.full(len(rows), -1.0),
        }
        bop_results.write_results_csv(tmp_path / f"{name}.csv", results)
        out = tmp_path / f"{name}.json"
        argv = ["evaluate", "--bop-root", str(seq_root), "--results", str(tmp_path / f"{name}.csv"), "--json", str(out)]
        assert cli.main(argv) == 0
        scores = json.loads(out.read_text())
        mssd, mspd = scores["bop19_average_recall_mssd"], scores["bop19_average_recall_mspd"]
        if name == "exact":
            assert mssd == pytest.approx(1.0) and mspd == pytest.approx(1.0)
        else:
            assert mssd < 0.9
    capsys.readouterr()


def test_frames_do_not_depend_on_how_they_are_split(seq_root, tmp_path):
    """Frames 3..4 rendered alone (as a worker's chunk) are the full run's, byte for byte."""
    job = sequence.SequenceJob(
        root=str(seq_root),
        tmp_scene=str(tmp_path),
        start=3,
        stop=5,
        frames=FRAMES,
        seed=0,
        obj_ids=(1, 2),
        backgrounds=None,
        distractor_models=(),
        builtin=True,
        width=SIZE[0],
        height=SIZE[1],
    )
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (tmp_path / sub).mkdir()
    out = sequence.render_frames(job)
    assert sorted(out["gt"]) == [3, 4]
    for im_id in (3, 4):
        ours = (tmp_path / "rgb" / f"{im_id:06d}.jpg").read_bytes()
        assert ours == (seq_root / "test" / "000001" / "rgb" / f"{im_id:06d}.jpg").read_bytes()


def test_rerun_is_kept_and_other_settings_refused(seq_root, capsys):
    again = sequence.generate_sequence(seq_root, FRAMES, width=SIZE[0], height=SIZE[1], progress=False)
    assert again["rendered"] is False and again["frames"] == FRAMES
    with pytest.raises(scene_job.SynthError, match="frames differ"):
        sequence.generate_sequence(seq_root, FRAMES + 1, width=SIZE[0], height=SIZE[1], progress=False)
    code = cli.main(["synth", str(seq_root), "--sequence", "1"])
    assert code == 2 and "--sequence 1: expected a number of frames >= 2" in capsys.readouterr().err


def _is_post(mesh) -> bool:
    return max(mesh.extents[:2]) < 100.0 and mesh.extents[2] > 150.0  # not a wall, not a distractor


def test_posts_hide_the_objects_where_the_path_passes_them():
    """The world's posts (no rendering): at frame OCCLUDER_FIRST the camera's line of sight to
    the objects' centre passes within a post's half thickness of its axis, below its top."""
    geo = {
        o.obj_id: layouts.ObjectGeometry(np.asarray(o.mesh.vertices))
        for o in objects_lib.builtin_objects(["figure", "mug"])
    }
    world = sequence.plan_world(np.random.default_rng(3), geo, [1, 2], 60, None, [])
    posts = [(m, T) for m, T in world.extras_w if _is_post(m)]
    assert len(posts) == 1  # frames 30 (and 90 only for longer sequences)
    mesh, T = posts[0]
    cam = np.linalg.inv(sequence.camera_pose(world, sequence.OCCLUDER_FIRST))[:3, 3]
    target = world.centre_w + [0.0, 0.0, 50.0]
    axis = T[:2, 3]
    # The sight line's closest approach to the post's vertical axis, in the floor plane.
    d = target[:2] - cam[:2]
    s = np.clip(np.dot(axis - cam[:2], d) / np.dot(d, d), 0.0, 1.0)
    miss = np.linalg.norm(cam[:2] + s * d - axis)
    height = cam[2] + s * (target[2] - cam[2])
    assert miss < 100.0 and height < 1.5 * mesh.extents[2]
    longer = sequence.plan_world(np.random.default_rng(3), geo, [1, 2], 100, None, [])
    assert len([m for m, _ in longer.extras_w if _is_post(m)]) == 2
