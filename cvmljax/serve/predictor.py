"""The frozen pose predictor: image + boxes + camera -> cam_R_m2c, cam_t_m2c.

`load_predictor` gives a cvmljax.serve.network.Predictor from a pose run directory (`from_run`, via
the in-memory Flax model) or from an exported predictor folder (cvmljax.serve.export: orbax weights +
npz arrays, run either through the model code or through the serialized `jax.export`
artifact, which needs no model code at all); `estimate_poses` runs it on an image.

Batches are padded to a few fixed sizes (BUCKETS) so that any number of detections compiles the
jitted network at most len(BUCKETS) times. The depth KNN and Eq. 5-6 run in float64 NumPy on
the host (cvmljax.pose.readout; docs/method.md, Heads and KNN):
    t_z = KNN([mu, w, h, s]) * sqrt(fx^2 + fy^2)_test / sqrt(fx^2 + fy^2)_train
    t_x = (x_c - cx) t_z / fx,  t_y = (y_c - cy) t_z / fy   (test camera).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np

from cvmljax.core import crop, geometry
from cvmljax.pose import codebook, refine
from cvmljax.pose.readout import METHOD_READOUTS, nearest_rotation, predict_depth, translation
from cvmljax.serve import export
from cvmljax.serve.network import ObjectPredictor, Predictor, PredictorError, check_K
from cvmljax.viz.overlays import draw_box

# Padded batch sizes of the jitted network; larger inputs run in chunks of the last one.
BUCKETS = (1, 8, 32, 128)


def load_predictor(path, backend: str = "model") -> Predictor:
    """A Predictor from an exported predictor folder (cvml export) or a pose run directory.

    backend (exported folders): "model" runs the networks through cvmljax.nn.models with the
    orbax weights; "exported" runs the serialized jax.export artifacts (no model code). A run
    directory always uses the model. Raises PredictorError (a ValueError) naming the problem.
    """
    path = Path(path)
    if backend not in ("model", "exported"):
        raise PredictorError(f"backend: expected 'model' or 'exported', got {backend!r}")
    if (path / export.PREDICTOR_JSON).is_file():
        return export.load_exported(path, backend=backend)
    if not path.is_dir():
        raise PredictorError(f"{path}: no such predictor folder or run directory")
    if export.is_run_dir(path):
        if backend != "model":
            raise PredictorError(f"{path}: a run directory has no exported networks; run cvml export first")
        return export.from_run(path)
    raise PredictorError(
        f"{path}: neither a predictor folder ({export.PREDICTOR_JSON}) nor a pose run "
        f"directory (run.json, obj_%06d/heads)"
    )


# ------------------------------------------------------------------------------ validation


def check_image(image) -> np.ndarray:
    """The image as uint8 (H, W, 3) RGB; a PredictorError for anything else."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise PredictorError(f"image: expected an HxWx3 uint8 RGB image, got {image.dtype} of shape {image.shape}")
    return image


def check_boxes(boxes, n: int | None = None, image_shape=None) -> np.ndarray:
    """Boxes as float64 (N, 4) [x, y, w, h] px: finite, w, h > 0 and, with image_shape (H, W),
    inside the image (0 <= x, x + w <= W, likewise y)."""
    try:
        boxes = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError):
        raise PredictorError("boxes: expected numbers [x, y, w, h] px") from None
    if boxes.ndim == 1 and boxes.shape == (4,) and n is None:
        boxes = boxes[None]
    if boxes.ndim != 2 or boxes.shape[1] != 4 or (n is not None and boxes.shape[0] != n):
        want = f"({n}, 4)" if n is not None else "(N, 4)"
        raise PredictorError(f"boxes: expected shape {want} [x, y, w, h] px, got {boxes.shape}")
    for i, row in enumerate(boxes):
        x, y, w, h = (float(v) for v in row)  # Python floats: messages print [900.0, ...]
        if not np.all(np.isfinite([x, y, w, h])):
            raise PredictorError(f"box {i} {[x, y, w, h]}: not finite")
        if w <= 0 or h <= 0:
            raise PredictorError(f"box {i} {[x, y, w, h]}: w and h must be > 0 px")
        if image_shape is not None:
            height, width = image_shape[:2]
            if x < 0 or y < 0 or x + w > width or y + h > height:
                raise PredictorError(
                    f"box {i} {[x, y, w, h]}: outside the {width}x{height} image "
                    f"(expected 0 <= x, x + w <= {width}, 0 <= y, y + h <= {height})"
                )
    return boxes


def check_obj_ids(predictor: Predictor, obj_ids, n: int) -> np.ndarray:
    """obj_ids as int64 (N,), each one the predictor holds."""
    ids = np.asarray(obj_ids)
    if ids.ndim == 0:
        ids = np.full(n, ids)
    integral = np.issubdtype(ids.dtype, np.integer) or (
        np.issubdtype(ids.dtype, np.floating) and np.all(np.isfinite(ids)) and np.all(ids == np.round(ids))
    )
    if ids.shape != (n,) or not integral:
        raise PredictorError(f"obj_ids: expected {n} integer object ids, got {ids.dtype} of shape {ids.shape}")
    ids = ids.astype(np.int64)
    unknown = sorted(set(ids.tolist()) - set(predictor.objects))
    if unknown:
        raise PredictorError(f"obj_id {unknown[0]}: not in this predictor (it holds {predictor.obj_ids})")
    return ids


# ------------------------------------------------------------------------------ inference


def _bucket(n: int) -> int:
    return next(b for b in BUCKETS if b >= n)


def run_network(obj: ObjectPredictor, crops_NxSxSx3: np.ndarray, boxes_Nx4: np.ndarray):
    """(mu (N, L), R (N, 3, 3), centre (N, 2) px) as float32 NumPy, in padded bucket batches."""
    n = len(crops_NxSxSx3)
    mu, R, centre = [], [], []
    for start in range(0, n, BUCKETS[-1]):
        crops = crops_NxSxSx3[start : start + BUCKETS[-1]]
        boxes = boxes_Nx4[start : start + BUCKETS[-1]].astype(np.float32)
        rows, size = len(crops), _bucket(len(crops))
        if rows < size:  # padding rows: black crops with a valid box, dropped below
            crops = np.concatenate([crops, np.zeros((size - rows,) + crops.shape[1:], np.uint8)])
            boxes = np.concatenate([boxes, np.repeat(boxes[:1], size - rows, axis=0)])
        out = obj.network(obj.weights, jnp.asarray(crops), jnp.asarray(boxes))
        for acc, value in zip((mu, R, centre), out):
            acc.append(np.asarray(value)[:rows])
    return tuple(np.concatenate(a) for a in (mu, R, centre))


def _estimate_object(obj: ObjectPredictor, crops, boxes, K, readout: str, outputs=None):
    """(R, t) of one object's crops; outputs: a dict that also gets the network's (mu, R, centre)."""
    mu, R_gs, centre = run_network(obj, crops, boxes)
    if outputs is not None:
        outputs[obj.obj_id] = (mu, R_gs, centre)
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(R_gs)) and np.all(np.isfinite(centre))):
        raise PredictorError(f"obj_id {obj.obj_id}: the network gave non-finite outputs (corrupt weights?)")
    if readout == "codebook":
        if obj.codebook is None:
            raise PredictorError(f"obj_id {obj.obj_id}: read-out 'codebook' but the predictor has no codebook")
        R = nearest_rotation(codebook.query_codebook(obj.codebook, mu)[0])
    else:
        R = nearest_rotation(R_gs)
    depth = predict_depth(obj.depth, mu, boxes, crop.crop_scale(boxes, obj.image_size))
    t = translation(centre, depth, K, obj.K_train)
    if not (np.all(np.isfinite(t)) and np.all(t[:, 2] > 0)):
        raise PredictorError(f"obj_id {obj.obj_id}: non-finite or non-positive depth estimate")
    return R, t


def _check_readout(readout: str) -> None:
    if readout not in METHOD_READOUTS:
        raise PredictorError(f"readout: expected one of {METHOD_READOUTS}, got {readout!r}")


def _assemble(predictor: Predictor, obj_ids: np.ndarray, crops_for, boxes, K, readout, outputs=None):
    n = len(obj_ids)
    R_out = np.zeros((n, 3, 3), np.float64)
    t_out = np.zeros((n, 3), np.float64)
    for obj_id in sorted(set(obj_ids.tolist())):
        rows = np.flatnonzero(obj_ids == obj_id)
        obj = predictor.objects[obj_id]
        R, t = _estimate_object(obj, crops_for(obj, rows), boxes[rows], K, readout, outputs)
        R_out[rows], t_out[rows] = R, t
    return R_out, t_out


def estimate_from_crops(
    predictor: Predictor, crops_NxSxSx3, boxes_Nx4, K_3x3, obj_ids_N, readout: str = "cvml"
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of pre-cut crops: (cam_R_m2c (N, 3, 3), cam_t_m2c (N, 3) mm), float64.

    crops: uint8 (N, S, S, 3) RGB cut with cvmljax.core.crop's rule around boxes_Nx4, the original
    [x, y, w, h] px boxes in the image (the centre MLP reads them and s = S / max(w, h));
    K_3x3: the camera of the image (px); obj_ids_N: which object each crop shows (or one id).
    readout: "cvml" (the rotation MLP) or "codebook" (AAE's cosine-similarity codebook).
    """
    _check_readout(readout)
    crops = np.asarray(crops_NxSxSx3)
    if crops.dtype != np.uint8 or crops.ndim != 4 or crops.shape[1] != crops.shape[2] or crops.shape[3] != 3:
        raise PredictorError(f"crops: expected uint8 (N, S, S, 3) RGB, got {crops.dtype} of shape {crops.shape}")
    n = len(crops)
    boxes = check_boxes(boxes_Nx4, n)
    K = check_K(K_3x3)
    ids = check_obj_ids(predictor, obj_ids_N, n)
    for obj_id in set(ids.tolist()):
        size = predictor.objects[obj_id].image_size
        if crops.shape[1] != size:
            raise PredictorError(
                f"crops: {crops.shape[1]}x{crops.shape[2]} px, the model of obj_id {obj_id} takes {size}x{size}"
            )
    return _assemble(predictor, ids, lambda obj, rows: crops[rows], boxes, K, readout)


def cut_crops(image_HxWx3, boxes_Nx4, size: int) -> np.ndarray:
    """uint8 (N, size, size, 3) crops: the square window of side max(w, h) centred on each box,
    zero padding outside the image, bicubic resize (cvmljax.core.crop, as in data preparation)."""
    crops = [crop.crop_and_resize(image_HxWx3, crop.square_window(box), size) for box in boxes_Nx4]
    return np.stack(crops) if crops else np.zeros((0, size, size, 3), np.uint8)


def estimate_poses(
    predictor: Predictor, image_HxWx3, boxes_Nx4, K_3x3, obj_ids_N, readout: str = "cvml", refiner=None
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of the objects in boxes of one RGB image: (cam_R_m2c (N, 3, 3), cam_t_m2c (N, 3) mm).

    image: uint8 (H, W, 3) RGB; boxes: (N, 4) [x, y, w, h] px inside the image (a detector's
    or bbox_visib); K_3x3: the image's camera (px); obj_ids_N: the object of each box (or one
    id for all). Each box is cut into the object's S x S crop (cvmljax.core.crop), then as
    estimate_from_crops. Raises PredictorError for any bad input; never a pose from garbage.
    refiner: a Refiner (load_refiner) to refine each pose with the object's mesh
    (estimate_poses_refined, which also gives the fit scores); None (default): the paper's
    model-free poses.
    """
    if refiner is not None:
        refined = estimate_poses_refined(predictor, refiner, image_HxWx3, boxes_Nx4, K_3x3, obj_ids_N, readout)
        return refined.R, refined.t
    _check_readout(readout)
    image = check_image(image_HxWx3)
    boxes = check_boxes(boxes_Nx4, None, image.shape)
    K = check_K(K_3x3)
    ids = check_obj_ids(predictor, obj_ids_N, len(boxes))
    return _assemble(predictor, ids, lambda obj, rows: cut_crops(image, boxes[rows], obj.image_size), boxes, K, readout)


# ------------------------------------------------------------------------------ refinement


@dataclass(frozen=True, eq=False)
class Refiner:
    """The optional mesh refinement (cvmljax.pose.refine): each object's mesh and how to search."""

    meshes: dict  # obj_id -> cvmljax.pose.refine.RefineMesh
    config: refine.RefineConfig


def load_refiner(predictor: Predictor, models_dir, config: refine.RefineConfig | None = None) -> Refiner:
    """A Refiner with models_dir/obj_%06d.ply for every object of the predictor, each mesh's
    size checked against the predictor's models_info diameter (a refine.RefineError names the
    file of a missing mesh or one in other units)."""
    diameters = {o: (None if obj.model_box is None else obj.model_box.diameter) for o, obj in predictor.objects.items()}
    return Refiner(refine.load_meshes(models_dir, diameters), config or refine.RefineConfig())


@dataclass(frozen=True)
class RefinedPoses:
    """Refined poses (cam_R_m2c (N, 3, 3), cam_t_m2c (N, 3) mm), their fit scores (N,) and the
    model-free poses they started from."""

    R: np.ndarray
    t: np.ndarray
    score: np.ndarray
    R_start: np.ndarray
    t_start: np.ndarray


def _hypotheses(obj: ObjectPredictor, mu, R_gs, readout: str, config: refine.RefineConfig) -> list:
    """Per crop, from the network's latents and rotation outputs, the starting rotations (H, 3, 3):
    the read-out's first, then the other's, then the codebook's next distinct entries."""
    R_mlp = nearest_rotation(R_gs)
    starts = []
    for i in range(len(mu)):
        own = [R_mlp[i]]
        if obj.codebook is not None:
            book = list(codebook.rotation_hypotheses(obj.codebook, mu[i], config.codebook_hypotheses + 1))
            own = [book[0], R_mlp[i]] + book[1:] if readout == "codebook" else own + book
        starts.append(np.stack(own))
    return starts


def estimate_poses_refined(
    predictor: Predictor, refiner: Refiner, image_HxWx3, boxes_Nx4, K_3x3, obj_ids_N, readout: str = "cvml"
) -> RefinedPoses:
    """estimate_poses, then each pose refined against the image with the object's mesh
    (cvmljax.pose.refine: the read-out's rotation, the other read-out's and the codebook's next
    entries as hypotheses, each with its depth and centre fitted to the image's edges). The
    model-free poses are those of estimate_poses, bit for bit."""
    _check_readout(readout)
    image = check_image(image_HxWx3)
    boxes = check_boxes(boxes_Nx4, None, image.shape)
    K = check_K(K_3x3)
    ids = check_obj_ids(predictor, obj_ids_N, len(boxes))
    _require_meshes(refiner, ids)
    outputs = {}  # the network runs once: its outputs give the model-free poses and the hypotheses
    R_start, t_start = _assemble(
        predictor, ids, lambda obj, rows: cut_crops(image, boxes[rows], obj.image_size), boxes, K, readout, outputs
    )
    R_out, t_out, score = _refine_starts(
        predictor, refiner, image, boxes, K, ids, R_start, t_start, readout, outputs=outputs
    )
    return RefinedPoses(R_out, t_out, score, R_start, t_start)


def refine_poses(
    predictor: Predictor,
    refiner: Refiner,
    image_HxWx3,
    boxes_Nx4,
    K_3x3,
    obj_ids_N,
    R_start,
    t_start,
    readout="cvml",
    priors=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, t, fit score) of poses that estimate_poses gave for these boxes (R_start, t_start),
    refined as estimate_poses_refined refines them: for a caller that has the model-free poses
    already (cvml track, which times the two apart). priors: (R (N, 3, 3), t (N, 3)) of one more
    starting pose per row, with its own translation (a tracker's pose of the previous frame), or
    None; rows of NaN have none."""
    _check_readout(readout)
    image = check_image(image_HxWx3)
    boxes = check_boxes(boxes_Nx4, None, image.shape)
    K = check_K(K_3x3)
    ids = check_obj_ids(predictor, obj_ids_N, len(boxes))
    R_start, t_start = np.asarray(R_start, np.float64), np.asarray(t_start, np.float64)
    if R_start.shape != (len(ids), 3, 3) or t_start.shape != (len(ids), 3):
        raise PredictorError(
            f"starting poses: expected ({len(ids)}, 3, 3) and ({len(ids)}, 3), got {R_start.shape} and {t_start.shape}"
        )
    _require_meshes(refiner, ids)
    if priors is not None:
        priors = tuple(np.asarray(p, np.float64) for p in priors)
        if priors[0].shape != (len(ids), 3, 3) or priors[1].shape != (len(ids), 3):
            raise PredictorError(f"priors: expected ({len(ids)}, 3, 3) and ({len(ids)}, 3), got {priors[0].shape}")
    return _refine_starts(predictor, refiner, image, boxes, K, ids, R_start, t_start, readout, priors)


def _require_meshes(refiner: Refiner, ids: np.ndarray) -> None:
    missing = sorted(set(ids.tolist()) - set(refiner.meshes))
    if missing:
        raise PredictorError(f"obj_id {missing[0]}: the refiner has no mesh for it")


def _refine_starts(predictor, refiner, image, boxes, K, ids, R_start, t_start, readout, priors=None, outputs=None):
    """outputs: obj_id -> the network's (mu, R, centre) on these boxes' crops, where known."""
    n = len(ids)
    R_out, t_out, score = R_start.copy(), t_start.copy(), np.full(n, -np.inf)
    for obj_id in sorted(set(ids.tolist())):
        rows = np.flatnonzero(ids == obj_id)
        obj = predictor.objects[obj_id]
        if outputs is not None and obj_id in outputs:
            mu, R_gs, _ = outputs[obj_id]
        else:
            mu, R_gs, _ = run_network(obj, cut_crops(image, boxes[rows], obj.image_size), boxes[rows])
        starts = _hypotheses(obj, mu, R_gs, readout, refiner.config)
        for row, hyps in zip(rows, starts):
            # The read-out's own rotation first, exactly as estimate_poses gives it.
            hyps = np.concatenate([R_start[row][None], hyps[1:]])
            t_hyps = t_start[row]
            if priors is not None and np.all(np.isfinite(priors[0][row])) and np.all(np.isfinite(priors[1][row])):
                hyps = np.concatenate([hyps, priors[0][row][None]])
                t_hyps = np.concatenate([np.repeat(t_start[row][None], len(hyps) - 1, axis=0), priors[1][row][None]])
            r = refine.refine_pose(image, boxes[row], K, refiner.meshes[obj_id], hyps, t_hyps, refiner.config)
            R_out[row], t_out[row], score[row] = r.R, r.t, r.score
    return R_out, t_out, score


def camera_from_json(obj, where: str, im_id: int | None = None) -> np.ndarray:
    """K (3, 3) from a camera JSON: {"cam_K": 9 numbers row-major} (a BOP scene_camera entry),
    {"K": 3x3 or 9}, {"fx", "fy", "cx", "cy"}, or a whole scene_camera.json with im_id."""
    if isinstance(obj, Mapping) and im_id is not None and str(im_id) in obj:
        obj = obj[str(im_id)]
    elif isinstance(obj, Mapping) and im_id is not None and obj and all(str(k).isdigit() for k in obj):
        ids = sorted(int(k) for k in obj)
        raise PredictorError(f"{where}: image {im_id} is not in the file (it holds im_ids {ids[0]}..{ids[-1]})")
    if not isinstance(obj, Mapping):
        raise PredictorError(f"{where}: expected a JSON object with cam_K, K or fx/fy/cx/cy")
    try:
        if "cam_K" in obj or "K" in obj:
            K = np.asarray(obj["cam_K"] if "cam_K" in obj else obj["K"], np.float64).reshape(3, 3)
        elif all(k in obj for k in ("fx", "fy", "cx", "cy")):
            K = np.array([[obj["fx"], 0.0, obj["cx"]], [0.0, obj["fy"], obj["cy"]], [0.0, 0.0, 1.0]], np.float64)
        else:
            hint = " (a scene_camera.json? pass --im-id)" if all(str(k).isdigit() for k in obj) else ""
            raise PredictorError(f"{where}: no cam_K, K or fx/fy/cx/cy entry{hint}")
    except (TypeError, ValueError) as err:
        if isinstance(err, PredictorError):
            raise
        raise PredictorError(f"{where}: camera matrix must be 9 numbers ({err})") from None
    return check_K(K, where)


def poses_record(R_Nx3x3, t_Nx3, obj_ids_N, boxes_Nx4, scores_N) -> list[dict]:
    """JSON-ready poses: obj_id, box [x, y, w, h] px, score, R (9 numbers, row-major), t (mm)."""
    return [
        {
            "obj_id": int(o),
            "box": [float(v) for v in b],
            "score": float(s),
            "R": [float(v) for v in np.asarray(R).reshape(9)],
            "t": [float(v) for v in t],
        }
        for R, t, o, b, s in zip(R_Nx3x3, t_Nx3, obj_ids_N, boxes_Nx4, scores_N)
    ]


_AXIS_COLOURS = ((230, 30, 30), (30, 200, 30), (40, 110, 255))  # x red, y green, z blue (RGB)


def draw_overlay(predictor: Predictor, image_HxWx3, R_Nx3x3, t_Nx3, K_3x3, obj_ids_N) -> np.ndarray:
    """A copy of the image with each pose drawn: the model's 3D box (models_info) where the
    predictor knows it, else the model axes (x red, y green, z blue, about 60 px long)."""
    out = np.ascontiguousarray(image_HxWx3, dtype=np.uint8).copy()
    K = check_K(K_3x3)
    for R, t, obj_id in zip(R_Nx3x3, t_Nx3, obj_ids_N):
        box = predictor.objects[int(obj_id)].model_box
        try:
            if box is not None:
                corners = geometry.box_corners(box.min_xyz, box.size_xyz)
                out = draw_box(out, geometry.project_points(corners, R, t, K), _AXIS_COLOURS[2], thickness=2)
                continue
            length = 60.0 * float(t[2]) / K[0, 0]  # mm that span ~60 px at the object's depth
            pts = np.array([[0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]], np.float64)
            uv = np.round(geometry.project_points(pts, R, t, K)).astype(np.int64)
        except geometry.GeometryError:
            continue  # part of the drawing behind the camera: nothing sensible to draw
        for axis in range(3):
            cv2.line(
                out,
                tuple(int(v) for v in uv[0]),
                tuple(int(v) for v in uv[axis + 1]),
                _AXIS_COLOURS[axis],
                2,
                cv2.LINE_AA,
            )
    return out
