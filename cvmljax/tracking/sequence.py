"""Tracking a synthetic sequence (data_prep.sequence, `cvml synth --sequence`) and scoring it
against its ground truth: the per-frame errors, the frame-to-frame jitter, the frames without a
pose (the demo's last stage and studies/track_accuracy.py)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop, bop_results, metrics
from cvmljax.core import atomic
from cvmljax.serve import predictor as pred
from cvmljax.tracking import TrackError, loop, video
from cvmljax.tracking import mesh_overlay as meshes_lib
from cvmljax.tracking.boxes import DetectionBoxes, FollowBoxes, model_extents
from cvmljax.tracking.smooth import SmoothConfig

VISIBLE_ENOUGH = 0.3  # the targets' "object >= 30 % visible": frames where a track must not be lost


def pose_jitter(R_est_Nx3x3, t_est_Nx3, R_gt_Nx3x3, t_gt_Nx3) -> dict:
    """Frame-to-frame jitter of a pose sequence (one pose per frame, NaN rows where there is none)
    against its ground truth: the median, over pairs of consecutive frames that both have a pose,
    of how far the estimated change differs from the true change: rotation, the angle (deg)
    between R_est[i+1] R_est[i]^T and R_gt[i+1] R_gt[i]^T; translation,
    ||(t_est[i+1] - t_est[i]) - (t_gt[i+1] - t_gt[i])|| (mm). Also the median changes themselves."""
    R_e, R_g = np.asarray(R_est_Nx3x3, np.float64), np.asarray(R_gt_Nx3x3, np.float64)
    t_e, t_g = np.asarray(t_est_Nx3, np.float64), np.asarray(t_gt_Nx3, np.float64)
    ok = np.isfinite(t_e).all(axis=1) if len(t_e) else np.zeros(0, bool)
    pairs = np.flatnonzero(ok[1:] & ok[:-1]) if len(ok) > 1 else np.zeros(0, np.int64)
    if pairs.size == 0:
        return {"rotation_deg": None, "translation_mm": None, "pairs": 0}
    dR_e = R_e[pairs + 1] @ np.transpose(R_e[pairs], (0, 2, 1))
    dR_g = R_g[pairs + 1] @ np.transpose(R_g[pairs], (0, 2, 1))
    d_e, d_g = t_e[pairs + 1] - t_e[pairs], t_g[pairs + 1] - t_g[pairs]
    identity = np.broadcast_to(np.eye(3), dR_e.shape)
    return {
        "rotation_deg": float(np.median(metrics.rotation_error_deg(dR_e, dR_g))),
        "translation_mm": float(np.median(np.linalg.norm(d_e - d_g, axis=1))),
        "change_rotation_deg": float(np.median(metrics.rotation_error_deg(dR_e, identity))),
        "true_change_rotation_deg": float(np.median(metrics.rotation_error_deg(dR_g, identity))),
        "change_translation_mm": float(np.median(np.linalg.norm(d_e, axis=1))),
        "true_change_translation_mm": float(np.median(np.linalg.norm(d_g, axis=1))),
        "pairs": int(pairs.size),
    }


def load_sequence(root, split: str = "test") -> dict:
    """The one scene of a synthetic sequence's split: {"scene_dir", "scene_id", "rgb", "K",
    "gt": {im_id: [GtPose]}, "info": {im_id: [GtInfo]}}; a TrackError names what is missing."""
    root = Path(root)
    scenes = sorted(p for p in (root / split).glob("[0-9]" * 6) if (p / "scene_gt.json").is_file())
    if len(scenes) != 1:
        raise TrackError(f"{root / split}: expected one scene folder with scene_gt.json, found {len(scenes)}")
    scene = scenes[0]
    cameras = bop.load_scene_camera(scene / "scene_camera.json")
    return {
        "scene_dir": scene,
        "scene_id": int(scene.name),
        "rgb": scene / "rgb",
        "K": np.asarray(cameras[min(cameras)].K, np.float64),
        "gt": bop.load_scene_gt(scene / "scene_gt.json"),
        "info": bop.load_scene_gt_info(scene / "scene_gt_info.json"),
    }


def score_sequence(
    results: Mapping[str, np.ndarray], sequence: Mapping, frames: int | None = None, obj_ids=None
) -> dict:
    """Per object of a loaded sequence (of obj_ids, default all): median rotation (deg) and
    translation (mm) errors of the results rows (one instance per object and frame), jitter, and
    the frames without a pose, also among those where the object is >= VISIBLE_ENOUGH visible."""
    frames = len(sequence["gt"]) if frames is None else frames
    present = sorted({p.obj_id for poses in sequence["gt"].values() for p in poses})
    out = {}
    for obj_id in [o for o in present if obj_ids is None or o in obj_ids]:
        R_g, t_g, vis, R_e, t_e, have = [], [], [], [], [], []
        for im_id in range(frames):
            match = [(p, i) for p, i in zip(sequence["gt"][im_id], sequence["info"][im_id]) if p.obj_id == obj_id]
            if not match:
                continue
            pose, info = match[0]
            rows = np.flatnonzero((results["im_id"] == im_id) & (results["obj_id"] == obj_id))
            R_g.append(pose.cam_R_m2c)
            t_g.append(pose.cam_t_m2c)
            vis.append(info.visib_fract)
            have.append(rows.size > 0)
            R_e.append(results["R"][rows[0]] if rows.size else np.full((3, 3), np.nan))
            t_e.append(results["t"][rows[0]] if rows.size else np.full(3, np.nan))
        have, vis = np.array(have), np.array(vis)
        R_g, t_g, R_e, t_e = (np.array(a, np.float64) for a in (R_g, t_g, R_e, t_e))
        rot = metrics.rotation_error_deg(R_e[have], R_g[have]) if have.any() else np.zeros(0)
        tra = metrics.translation_error_mm(t_e[have], t_g[have]) if have.any() else np.zeros(0)
        jitter = pose_jitter(R_e, t_e, R_g, t_g)
        out[int(obj_id)] = {
            "frames": int(len(have)),
            "poses": int(have.sum()),
            "rotation_error_deg_median": float(np.median(rot)) if rot.size else None,
            "translation_error_mm_median": float(np.median(tra)) if tra.size else None,
            "jitter": jitter,
            "missing_frames": int((~have).sum()),
            "missing_frames_visible": int((~have & (vis >= VISIBLE_ENOUGH)).sum()),
        }
    return out


def track_sequence(
    predictor,
    sequence_root,
    out_dir,
    *,
    follow: bool = True,
    smooth: SmoothConfig | None = None,
    models_dir=None,
    refine: bool = False,
    refine_config=None,
    previous_pose: bool = False,
    follow_config=None,
    obj_ids=None,
    max_frames: int | None = None,
    strip: int = 4,
    video_path=None,
    strip_path=None,
    progress: bool = False,
    echo: Callable[[str], None] = print,
) -> dict:
    """Track a synthetic sequence (data_prep.sequence) into out_dir and score it.

    predictor: a Predictor or a path for pred.load_predictor (a run directory or a predictor
    folder); boxes: with follow, each object's ground-truth box (bbox_visib) in the first frame,
    then FollowBoxes; else the ground-truth box in every frame. models_dir: draw the meshes (the
    sequence's own models/ when None and present); refine: refine every pose with those meshes
    (pred.load_refiner with refine_config, default refine.RefineConfig(); loop.refiner_for), from
    each track's previous pose as well with previous_pose=True. follow_config: the FollowConfig of
    the followed boxes (default FollowConfig()).
    Writes out_dir/{poses.csv, boxes.csv, summary.json}, the video (video_path, default
    out_dir/track.mp4) and a strip of `strip` frames side by side (strip_path, default
    out_dir/track_strip.png; strip=0: none).
    Returns {"frames", "fps", "rotation_error_deg_median", "translation_error_mm_median",
    "lost_frames", "per_object": score_sequence's, "video", "strip", "summary"}.
    """
    if not isinstance(predictor, pred.Predictor):
        predictor = pred.load_predictor(predictor)
    sequence = load_sequence(sequence_root)
    wanted = [o for o in predictor.obj_ids if obj_ids is None or o in obj_ids]
    first = [(p.obj_id, i.bbox_visib) for p, i in zip(sequence["gt"][0], sequence["info"][0]) if p.obj_id in wanted]
    first = [(o, np.asarray(b, np.float64)) for o, b in first if b[2] > 0 and b[3] > 0]
    if not first:
        raise TrackError(f"{sequence['scene_dir']}: none of the predictor's objects {wanted} is visible in frame 0")
    models_dir = Path(sequence_root) / "models" if models_dir is None else Path(models_dir)
    meshes = None
    if (models_dir / "models_info.json").is_file():
        meshes = meshes_lib.load_draw_meshes(models_dir, [o for o, _ in first])
    refiner = None
    if refine:
        if meshes is None:
            raise TrackError(f"{models_dir}: refine needs the objects' meshes (no models_info.json there)")
        refiner = pred.load_refiner(predictor, models_dir, refine_config)
    if follow:
        policy = FollowBoxes(
            [b for _, b in first], [o for o, _ in first], model_extents(predictor, meshes), follow_config
        )
    else:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        dets_path = out_dir / "gt_detections.json"
        dets = bop_results.gt_detections(sequence["scene_id"], sequence["gt"], sequence["info"], [o for o, _ in first])
        atomic.write_json(dets_path, dets, layout="bop")
        policy = DetectionBoxes(dets_path, predictor.obj_ids, sequence["scene_id"])
    with video.open_source(sequence["rgb"]) as source:
        summary = loop.track(
            predictor,
            source,
            policy,
            sequence["K"],
            out_dir,
            smooth=smooth,
            meshes=meshes,
            previous_pose=previous_pose,
            scene_id=sequence["scene_id"],
            max_frames=max_frames,
            progress=progress,
            echo=echo,
            video_path=video_path,
            refiner=refiner,
        )
    results = bop_results.load_results_csv(Path(out_dir) / loop.POSES_CSV)
    per_object = score_sequence(results, sequence, summary["frames"], [o for o, _ in first])
    rot = [v["rotation_error_deg_median"] for v in per_object.values()]
    tra = [v["translation_error_mm_median"] for v in per_object.values()]
    rot, tra = [v for v in rot if v is not None], [v for v in tra if v is not None]
    video_path = Path(summary["outputs"]["video"])
    if strip:
        strip_path = Path(out_dir) / loop.STRIP_PNG if strip_path is None else strip_path
        strip_path = video.write_strip(video_path, strip_path, strip)
    else:
        strip_path = None
    return {
        "frames": summary["frames"],
        "fps": summary["frames_per_s"],
        "rotation_error_deg_median": float(np.median(rot)) if rot else None,
        "translation_error_mm_median": float(np.median(tra)) if tra else None,
        "lost_frames": summary["lost_frames"],
        "per_object": per_object,
        "video": str(video_path),
        "strip": None if strip_path is None else str(strip_path),
        "summary": summary,
    }
