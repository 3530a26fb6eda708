"""`cvml predict`: poses of objects in one RGB image from a predictor folder (or a pose run)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from cvmljax.commands import image_inputs
from cvmljax.core.heads_config import METHOD_READOUTS

HELP = "estimate 6D poses in one RGB image from boxes (or a detections file) and the camera"
EXAMPLE = (
    "cvml predict runs/lmo_predictor scene/rgb/000003.png --box 210,150,60,72 --obj-id 1 "
    "--camera camera.json --out poses.json --overlay poses.png"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("predictor", help="predictor folder (cvml export) or pose run directory")
    parser.add_argument("image", help="8-bit RGB image (PNG, JPEG)")
    parser.add_argument(
        "--box",
        action="append",
        default=[],
        metavar="X,Y,W,H",
        help="object box in px (repeatable; each needs an --obj-id, in order)",
    )
    parser.add_argument(
        "--obj-id",
        action="append",
        type=int,
        default=[],
        metavar="N",
        help="object id of the matching --box (one id for all boxes is fine)",
    )
    parser.add_argument(
        "--detections", metavar="DETS_JSON", help="BOP detections file (scene_id, image_id, category_id, bbox, score)"
    )
    parser.add_argument("--scene-id", type=int, help="keep the detections (and camera) of this scene")
    parser.add_argument("--im-id", type=int, help="keep the detections (and camera entry) of this image")
    parser.add_argument(
        "--skip-unknown-objects",
        action="store_true",
        help="drop detections of objects the predictor does not hold (else an error)",
    )
    parser.add_argument(
        "--camera",
        metavar="CAMERA_JSON",
        help="camera JSON: cam_K (9 numbers), K, fx/fy/cx/cy, or a scene_camera.json with --im-id",
    )
    for name in ("fx", "fy", "cx", "cy"):
        parser.add_argument(f"--{name}", type=float, help=f"camera {name} in px (instead of --camera)")
    parser.add_argument(
        "--readout",
        choices=METHOD_READOUTS,
        default="cvml",
        help="rotation read-out: the rotation MLP (default) or AAE's codebook",
    )
    parser.add_argument(
        "--backend",
        choices=("model", "exported"),
        default="model",
        help="run the networks with the model code (default) or the jax.export artifacts",
    )
    parser.add_argument(
        "--refine",
        action="store_true",
        help="refine each pose against the image with the object's mesh (needs --models; "
        "off: the paper's model-free poses)",
    )
    parser.add_argument("--models", metavar="DIR", help="the objects' meshes, obj_%%06d.ply in mm (for --refine)")
    parser.add_argument(
        "--refine-set",
        action="append",
        default=[],
        metavar="refine.FIELD=VALUE",
        help="refinement setting (repeatable), e.g. refine.codebook_hypotheses=0 (cvmljax.pose.refine.RefineConfig)",
    )
    parser.add_argument("--out", required=True, help="poses JSON to write")
    parser.add_argument("--overlay", metavar="PNG", help="also write the image with the poses drawn")


def _camera(args):
    from cvmljax.serve import predictor as pred

    manual = image_inputs.intrinsics(args)
    if args.camera and any(v is not None for v in manual):
        raise ValueError("give either --camera or --fx --fy --cx --cy, not both")
    if args.camera:
        return pred.camera_from_json(image_inputs.read_camera_json(args.camera), str(Path(args.camera)), args.im_id)
    if any(v is None for v in manual):
        raise ValueError("the camera is needed: --camera CAMERA_JSON or all of --fx --fy --cx --cy")
    return image_inputs.camera_from_intrinsics(*manual)


def _detections(args, known):
    import numpy as np

    from cvmljax.bopkit import bop_results

    if args.detections and (args.box or args.obj_id):
        raise ValueError("give either --box/--obj-id or --detections, not both")
    if args.detections:
        dets = bop_results.load_detections(args.detections)
        keep = np.ones(len(dets["score"]), bool)
        if args.scene_id is not None:
            keep &= dets["scene_id"] == args.scene_id
        if args.im_id is not None:
            keep &= dets["im_id"] == args.im_id
        images = {(int(s), int(i)) for s, i in zip(dets["scene_id"][keep], dets["im_id"][keep])}
        if len(images) > 1:
            raise ValueError(f"{args.detections}: detections of {len(images)} images; pick one with --scene-id/--im-id")
        if args.skip_unknown_objects:
            keep &= np.isin(dets["obj_id"], list(known))
        return dets["bbox"][keep], dets["obj_id"][keep], dets["score"][keep]
    if not args.box:
        raise ValueError("no boxes: give --box X,Y,W,H with --obj-id N, or --detections DETS_JSON")
    boxes, obj_ids = image_inputs.boxes_with_ids(args.box, args.obj_id)
    if args.skip_unknown_objects:
        keep = np.isin(obj_ids, list(known))
        boxes, obj_ids = boxes[keep], obj_ids[keep]
    return boxes, obj_ids, np.ones(len(boxes))


def run(args: argparse.Namespace) -> int:
    from cvmljax.core import atomic, images
    from cvmljax.serve import predictor as pred

    if args.refine and not args.models:
        raise ValueError("--refine needs the objects' meshes: --models DIR (obj_%06d.ply per object)")
    if (args.models or args.refine_set) and not args.refine:
        raise ValueError("--models and --refine-set only apply with --refine")
    K = _camera(args)
    image = images.read_rgb(args.image)
    predictor = pred.load_predictor(args.predictor, backend=args.backend)
    boxes, obj_ids, scores = _detections(args, predictor.objects)
    refined = None
    if args.refine:
        import numpy as np

        from cvmljax.pose import refine

        config = refine.with_overrides(refine.RefineConfig(), *args.refine_set)
        refiner = pred.load_refiner(predictor, args.models, config)
        refined = pred.estimate_poses_refined(predictor, refiner, image, boxes, K, obj_ids, readout=args.readout)
        R, t = refined.R, refined.t
    else:
        R, t = pred.estimate_poses(predictor, image, boxes, K, obj_ids, readout=args.readout)
    record = {
        "image": str(Path(args.image)),
        "predictor": str(Path(args.predictor)),
        "readout": args.readout,
        "K": K.tolist(),
        "units": {"t": "mm", "box": "px [x, y, w, h]", "R": "row-major cam_R_m2c"},
        "poses": pred.poses_record(R, t, obj_ids, boxes, scores),
    }
    if refined is not None:
        record["refined"] = {"models": str(Path(args.models)), "config": dataclasses.asdict(refiner.config)}
        for pose, fit, R0, t0 in zip(record["poses"], refined.score, refined.R_start, refined.t_start):
            pose["refine_score"] = float(fit) if np.isfinite(fit) else None  # None: nothing to align with
            pose["model_free"] = {"R": [float(v) for v in R0.reshape(9)], "t": [float(v) for v in t0]}
    atomic.write_json(args.out, record, layout="bop")
    if args.overlay:
        atomic.write_png(args.overlay, pred.draw_overlay(predictor, image, R, t, K, obj_ids))
    print(f"{len(R)} pose(s) -> {args.out}" + (f", overlay -> {args.overlay}" if args.overlay else ""))
    return 0
