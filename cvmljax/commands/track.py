"""`cvml track`: poses in every frame of a video, an image folder or a camera (cvmljax.tracking)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from cvmljax.commands import image_inputs
from cvmljax.core.heads_config import METHOD_READOUTS

HELP = "estimate 6D poses in every frame of a video, image folder or camera; poses.csv, track.mp4, summary.json"
EXAMPLE = (
    "cvml track runs/demo/predictor clip.mp4 --box 260,197,91,123 --obj-id 1 --follow --smooth "
    "--camera camera.json --out runs/track\n"
    "  cvml track runs/demo/predictor seq/test/000001/rgb --detections seq/gt_detections.json "
    "--models seq/models --out runs/track_gt"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("predictor", help="predictor folder (cvml export) or pose run directory")
    parser.add_argument(
        "source", help="a video file OpenCV reads, a folder of images (in name order) or a camera index (0, 1, ...)"
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder: poses.csv, track.mp4, summary.json")
    parser.add_argument(
        "--box",
        action="append",
        default=[],
        metavar="X,Y,W,H",
        help="object box in px in the first frame (repeatable, one --obj-id each): fixed in every frame, "
        "or the first box of --follow",
    )
    parser.add_argument(
        "--obj-id", action="append", type=int, default=[], metavar="N", help="object id of the matching --box"
    )
    parser.add_argument(
        "--detections",
        metavar="DETS_JSON",
        help="BOP detections file, image_id = frame index (instead of --box; clipped to the image)",
    )
    parser.add_argument(
        "--follow",
        action="store_true",
        help="each next box is the previous pose's reprojection (the object's mesh or 3D box), from --box; "
        "a track is lost when its box leaves the image, becomes too small or jumps implausibly, or (with "
        "--refine) when its fit to the image stays poor; with --refine a lost track (or one whose fit was poor) "
        "looks for its object again by the colours learned while it fitted well. Use it with "
        "--refine --models: the model-free poses do not see how far a lagging box is off, and the box drifts",
    )
    parser.add_argument(
        "--follow-set",
        action="append",
        default=[],
        metavar="follow.FIELD=VALUE",
        help="lost-track rule setting (repeatable), e.g. follow.max_size_drift=1.3 (tracking.boxes.FollowConfig)",
    )
    parser.add_argument(
        "--smooth", action="store_true", help="filter each track's poses: a one-euro filter on SO(3) and translation"
    )
    parser.add_argument(
        "--smooth-set",
        action="append",
        default=[],
        metavar="smooth.FIELD=VALUE",
        help="one-euro setting (repeatable), e.g. smooth.rot_min_cutoff_hz=0.5 (cvmljax.tracking.smooth.SmoothConfig)",
    )
    parser.add_argument(
        "--models",
        metavar="DIR",
        help="the objects' meshes (obj_%%06d.ply, mm): drawn at the pose in track.mp4 (and used by --follow)",
    )
    parser.add_argument(
        "--refine",
        action="store_true",
        help="refine every pose against the frame with the object's mesh (needs --models; as cvml predict "
        "--refine); with --follow it keeps the box on a moving object, at a few frames/s",
    )
    parser.add_argument(
        "--refine-set",
        action="append",
        default=[],
        metavar="refine.FIELD=VALUE",
        help="refinement setting (repeatable), e.g. refine.codebook_hypotheses=0 (cvmljax.pose.refine.RefineConfig)",
    )
    parser.add_argument(
        "--previous-pose",
        action="store_true",
        help="with --refine: each track's previous pose is one more starting pose of the refinement (a "
        "temporal prior: steadier raw poses, but it can hold on to a wrong pose; off by default)",
    )
    parser.add_argument(
        "--side-by-side", action="store_true", help="with --models: the mesh render beside each frame, as the reference"
    )
    parser.add_argument(
        "--camera",
        metavar="CAMERA_JSON",
        help="camera JSON: cam_K (9 numbers), K, fx/fy/cx/cy, or a scene_camera.json (its first frame's); "
        "default for a BOP scene's rgb/ folder: its scene_camera.json",
    )
    for name in ("fx", "fy", "cx", "cy"):
        parser.add_argument(f"--{name}", type=float, help=f"camera {name} in px (instead of --camera)")
    parser.add_argument(
        "--fov", type=float, metavar="DEG", help="or: the horizontal field of view (principal point at the centre)"
    )
    parser.add_argument(
        "--scene-id",
        type=int,
        help="scene_id of poses.csv (and of --detections); default: a BOP scene folder's id, else 0",
    )
    parser.add_argument("--fps", type=float, help="frame rate of an image folder (default 30) or to override a video's")
    parser.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    parser.add_argument("--readout", choices=METHOD_READOUTS, default="cvml", help="rotation read-out")
    parser.add_argument("--backend", choices=("model", "exported"), default="model", help="how the networks run")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _bop_scene(source: str) -> Path | None:
    """The BOP scene folder of SOURCE when it is one's rgb/ folder (NNNNNN/rgb), else None."""
    path = Path(source)
    if path.is_dir() and path.name in ("rgb", "gray") and path.parent.name.isdigit() and len(path.parent.name) == 6:
        return path.parent
    return None


def _camera(args, size) -> tuple:
    """(K, where it came from)."""
    import numpy as np

    from cvmljax.serve import predictor as pred

    manual = image_inputs.intrinsics(args)
    given = [args.camera is not None, any(v is not None for v in manual), args.fov is not None]
    if sum(given) > 1:
        raise ValueError("give one camera: --camera, --fx --fy --cx --cy, or --fov")
    scene = _bop_scene(args.source)
    path = Path(args.camera) if args.camera else (scene / "scene_camera.json" if scene else None)
    if path is not None and (args.camera or path.is_file()):
        obj = image_inputs.read_camera_json(path)
        first = None
        if isinstance(obj, dict) and obj and all(str(k).isdigit() for k in obj):
            first = min(int(k) for k in obj)  # a scene_camera.json: its first frame's camera
        return pred.camera_from_json(obj, str(path), first), str(path)
    if args.fov is not None:
        if not 1.0 <= args.fov <= 179.0:
            raise ValueError(f"--fov {args.fov}: expected a horizontal field of view in degrees, 1-179")
        width, height = size
        f = (width / 2.0) / math.tan(math.radians(args.fov) / 2.0)
        K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return K, f"--fov {args.fov:g}"
    if any(v is None for v in manual):
        raise ValueError("the camera is needed: --camera CAMERA_JSON, all of --fx --fy --cx --cy, or --fov DEG")
    return image_inputs.camera_from_intrinsics(*manual), "--fx/--fy/--cx/--cy"


def _given_boxes(args, predictor):
    boxes, ids = image_inputs.boxes_with_ids(args.box, args.obj_id)
    unknown = sorted(set(ids.tolist()) - set(predictor.objects))
    if unknown:
        raise ValueError(f"--obj-id {unknown[0]}: not in this predictor (it holds {predictor.obj_ids})")
    return boxes, ids


def _policy(args, predictor, meshes, scene_id):
    from cvmljax.tracking import boxes

    if args.detections and args.box:
        raise ValueError("give either --box/--obj-id or --detections, not both")
    if args.detections:
        if args.follow:
            raise ValueError("--follow starts from --box boxes; --detections gives every frame's boxes itself")
        return boxes.DetectionBoxes(args.detections, predictor.obj_ids, scene_id if args.scene_id is not None else None)
    if not args.box:
        raise ValueError("no boxes: give --box X,Y,W,H with --obj-id N (with or without --follow), or --detections")
    given, ids = _given_boxes(args, predictor)
    if args.follow:
        rule = boxes.follow_with_overrides(boxes.FollowConfig(), *args.follow_set)
        return boxes.FollowBoxes(given, ids, boxes.model_extents(predictor, meshes), rule)
    return boxes.FixedBoxes(given, ids)


def run(args: argparse.Namespace) -> int:
    from cvmljax.pose import refine
    from cvmljax.serve import predictor as pred
    from cvmljax.tracking import boxes, loop, mesh_overlay, smooth, video

    if args.side_by_side and not args.models:
        raise ValueError("--side-by-side draws the mesh render beside the frame: it needs --models DIR")
    if args.refine and not args.models:
        raise ValueError("--refine needs the objects' meshes: --models DIR (obj_%06d.ply per object)")
    if args.refine_set and not args.refine:
        raise ValueError("--refine-set only applies with --refine")
    if args.previous_pose and not args.refine:
        raise ValueError("--previous-pose only applies with --refine")
    if args.smooth_set and not args.smooth:
        raise ValueError("--smooth-set only applies with --smooth")
    if args.follow_set and not args.follow:
        raise ValueError("--follow-set only applies with --follow")
    if args.max_frames is not None and args.max_frames < 1:
        raise ValueError(f"--max-frames {args.max_frames}: expected >= 1")
    if args.fps is not None and not args.fps > 0:
        raise ValueError(f"--fps {args.fps}: expected > 0")
    smoothing = smooth.smooth_with_overrides(smooth.SmoothConfig(), *args.smooth_set) if args.smooth else None
    refine_config = refine.with_overrides(refine.RefineConfig(), *args.refine_set)
    predictor = pred.load_predictor(args.predictor, backend=args.backend)
    meshes = mesh_overlay.load_draw_meshes(args.models, predictor.obj_ids) if args.models else None
    refiner = pred.load_refiner(predictor, args.models, refine_config) if args.refine else None
    scene = _bop_scene(args.source)
    scene_id = args.scene_id if args.scene_id is not None else (int(scene.name) if scene else 0)
    policy = _policy(args, predictor, meshes, scene_id)
    if args.follow and not args.refine:
        print(
            "track: --follow without --refine: the model-free poses do not measure how far the object sits off a "
            "lagging box, so the box may drift off a moving object (add --refine --models DIR)"
        )
    with video.open_source(args.source, fps=args.fps) as source:
        K, camera = _camera(args, source.size)
        print(
            f"track: {source.kind} {source.name}, {source.size[0]}x{source.size[1]} at {source.fps:g} fps"
            + (f", {source.count} frames" if source.count else "")
            + f"; boxes: {policy.kind}; camera: {camera}"
        )
        summary = loop.track(
            predictor,
            source,
            policy,
            K,
            args.out,
            readout=args.readout,
            smooth=smoothing,
            meshes=meshes,
            refiner=refiner,
            previous_pose=args.previous_pose,
            side_by_side=args.side_by_side,
            scene_id=scene_id,
            max_frames=args.max_frames,
            progress=not args.no_progress,
            settings={"camera": camera},
        )
    out = Path(args.out)
    stages = ", ".join(f"{name} {s['ms_per_frame']:.1f}" for name, s in summary["stages"].items() if s["seconds"] > 0)
    print(
        f"{summary['frames']} frames, {summary['poses']} poses, {summary['frames_per_s']} frames/s "
        f"(ms per frame: {stages}); lost frames: {summary['lost_frames']}"
    )
    for event in summary["lost"]:
        print(
            f"  obj {event['obj_id']} (track {event['track_id']}): lost from frame {event['frame']}: {event['reason']}"
        )
    for event in summary["found_again"]:
        print("  " + boxes.FoundTrack(**event).message())
    print(f"-> {out / loop.POSES_CSV}, {out / loop.VIDEO_MP4}, {out / loop.SUMMARY_JSON}")
    if summary["stopped"] and not summary["complete"] and summary["stopped"].startswith("stopped at a broken frame"):
        print(f"cvml track: {summary['stopped']}")
        return 1
    if summary["stopped"]:
        print(f"track: {summary['stopped']}")
    return 0
