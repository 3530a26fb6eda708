"""The frozen pose predictor: image + boxes + camera -> cam_R_m2c, cam_t_m2c (SPEC section 5).

A `Predictor` holds, per object (one model per object, as the paper), everything inference
needs and nothing it does not: the autoencoder's encoder weights and BatchNorm statistics
(not the decoder), the rotation and centre MLPs, the depth KNN's training features and K, the
AAE codebook, the training camera K_train and the crop size S. It comes from a pose run
directory (`from_run`, via the in-memory Flax model) or from an exported predictor folder
(cvmljax.export: orbax weights + npz arrays, run either through the model code or through the
serialized `jax.export` artifact, which needs no model code at all). `load_predictor` picks.

Per object the network is one pure function `network(weights, crops_BxSxSx3 uint8,
boxes_Bx4 px) -> (mu_BxL, R_Bx3x3, centre_Bx2 px)`, jitted; batches are padded to a few fixed
sizes (BUCKETS) so that any number of detections compiles at most len(BUCKETS) times. The depth
KNN and Eq. 5-6 run in float64 NumPy on the host:
    t_z = KNN([mu, w, h, s]) * sqrt(fx^2 + fy^2)_test / sqrt(fx^2 + fy^2)_train
    t_x = (x_c - cx) t_z / fx,  t_y = (y_c - cy) t_z / fy   (test camera).
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from cvmljax import atomic, crop, geometry
from cvmljax.config import ModelConfig

# Padded batch sizes of the jitted network; larger inputs run in chunks of the last one.
BUCKETS = (1, 8, 32, 128)
READOUTS = ("cvml", "codebook")
# The attributes of each autoencoder class that its encode() reads (the decoder is left out).
_ENCODE_ATTRS = {"aae": ("convs", "fc_latent")}
_VAE_ENCODE_ATTRS = ("encoder", "fc_mu", "fc_logvar")


class PredictorError(ValueError):
    """Bad input to the predictor (image, box, camera, obj_id) or a bad predictor, in one line."""


@dataclass(frozen=True)
class ModelBox:
    """The model's axis-aligned box from models_info.json (mm), for overlays; None if unknown."""

    diameter: float  # mm
    min_xyz: np.ndarray  # (3,) mm
    size_xyz: np.ndarray  # (3,) mm


@dataclass(frozen=True, eq=False)
class ObjectPredictor:
    """Everything needed to estimate the pose of one object from a crop."""

    obj_id: int
    model_config: ModelConfig  # the autoencoder's architecture (image_size = crop side S)
    weights: dict  # {"encoder", "batch_stats", "rotation", "centre"}: nested dicts of arrays
    network: Callable  # jitted network(weights, crops_u8, boxes) -> (mu, R, centre)
    depth: Any  # cvmljax.knn.KnnDepthModel: features [mu, w, h, s], t_z in mm (K_train)
    codebook: Any  # cvmljax.codebook.Codebook or None
    K_train: np.ndarray  # (3, 3) the camera the KNN depths were learnt with
    heads_config: dict  # the run's heads_config.json (provenance)
    model_box: ModelBox | None = None

    @property
    def image_size(self) -> int:
        """The crop side S in px the encoder takes."""
        return int(self.model_config.image_size)


@dataclass(frozen=True, eq=False)
class Predictor:
    """A frozen predictor: obj_id -> ObjectPredictor; `backend` says how the networks run."""

    objects: Mapping[int, ObjectPredictor]
    backend: str  # "model" (Flax model code) or "exported" (serialized jax.export artifacts)
    source: str  # where it was loaded from

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.objects)


# ------------------------------------------------------------------------------ the network


def _stringify(tree):
    # jax.export serializes dicts with string keys only; nnx lists have int keys.
    if isinstance(tree, Mapping):
        return {str(k): _stringify(v) for k, v in tree.items()}
    return tree


def _unstringify(tree, like):
    if isinstance(like, Mapping):
        return {k: _unstringify(tree[str(k)], v) for k, v in like.items()}
    return tree


def head_to_tree(head) -> dict:
    """A cvmljax.heads.MLPHead as a nested dict of arrays with string keys."""
    return {"layers": {str(i): {"kernel": layer["kernel"], "bias": layer["bias"]}
                       for i, layer in enumerate(head.layers)},
            "in_shift": head.in_shift, "in_scale": head.in_scale}


def head_from_tree(tree):
    from cvmljax.heads import MLPHead

    layers = tree["layers"]
    return MLPHead(tuple(layers[str(i)] for i in range(len(layers))), tree["in_shift"], tree["in_scale"])


def _encoder_part(model, arch: str):
    """An nnx module holding only what `type(model).encode` reads (no decoder)."""
    from flax import nnx

    class EncoderPart(nnx.Module):
        def __init__(self, attrs):
            for name in attrs:
                setattr(self, name, getattr(model, name))

    return EncoderPart(_ENCODE_ATTRS.get(arch, _VAE_ENCODE_ATTRS))


@functools.lru_cache(maxsize=None)
def _network_parts(model_cfg: ModelConfig):
    """(graphdef, abstract params, abstract stats, encode fn) of a config's encoder (no init)."""
    from flax import nnx

    from cvmljax import models

    def build():
        model = models.build_autoencoder(model_cfg, nnx.Rngs(0))
        return nnx.split(_encoder_part(model, model_cfg.arch), nnx.Param, nnx.BatchStat)

    graphdef, params, stats = nnx.eval_shape(build)
    encode = (models.AAE if model_cfg.arch == "aae" else models.CvmlVAE).encode
    return graphdef, nnx.to_pure_dict(params), nnx.to_pure_dict(stats), encode


def make_network(model_cfg: ModelConfig) -> Callable:
    """The pure network of a config: (weights, crops_BxSxSx3 uint8, boxes_Bx4 px) ->
    (mu_BxL float32, R_Bx3x3 float32 (Gram-Schmidt of the 6D head), centre_Bx2 px float32).

    Crops become float in [0, 1] as in training; BatchNorm uses its running statistics; the
    centre MLP reads [mu, x, y, w, h, s] with s = S / max(w, h) (cvmljax.heads.centre_features).
    """
    from flax import nnx

    from cvmljax.heads import mlp_apply

    graphdef, like_params, like_stats, encode = _network_parts(model_cfg)
    size = float(model_cfg.image_size)

    def network(weights, crops_BxSxSx3, boxes_Bx4):
        part = nnx.merge(graphdef, _unstringify(weights["encoder"], like_params),
                         _unstringify(weights["batch_stats"], like_stats))
        mu, _ = encode(part, crops_BxSxSx3.astype(jnp.float32) / 255.0, train=False)
        R = geometry.rot6d_to_matrix(mlp_apply(head_from_tree(weights["rotation"]), mu))
        boxes = boxes_Bx4.astype(jnp.float32)
        scale = jnp.float32(size) / jnp.maximum(boxes[:, 2], boxes[:, 3])
        features = jnp.concatenate([mu, boxes, scale[:, None]], axis=1)
        centre = mlp_apply(head_from_tree(weights["centre"]), features)
        return mu, R, centre

    return network


@functools.lru_cache(maxsize=None)
def jitted_network(model_cfg: ModelConfig) -> Callable:
    """make_network(model_cfg), jitted once per config (objects with one config share it)."""
    return jax.jit(make_network(model_cfg))


def abstract_weights(model_cfg: ModelConfig, rotation_sizes, centre_sizes) -> dict:
    """Shapes (jax.ShapeDtypeStruct on the default device) of a network's weights tree."""
    _, like_params, like_stats, _ = _network_parts(model_cfg)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def leaf(shape, dtype=jnp.float32):
        return jax.ShapeDtypeStruct(tuple(shape), dtype, sharding=sharding)

    def head(sizes):
        return {"layers": {str(i): {"kernel": leaf((a, b)), "bias": leaf((b,))}
                           for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))},
                "in_shift": leaf((sizes[0],)), "in_scale": leaf((sizes[0],))}

    to_leaf = lambda x: leaf(x.shape, x.dtype)  # noqa: E731
    return {"encoder": jax.tree.map(to_leaf, _stringify(like_params)),
            "batch_stats": jax.tree.map(to_leaf, _stringify(like_stats)),
            "rotation": head(rotation_sizes), "centre": head(centre_sizes)}


def head_sizes(head_tree) -> tuple[int, ...]:
    """The layer sizes (in, hidden..., out) of a head tree."""
    layers = head_tree["layers"]
    kernels = [np.shape(layers[str(i)]["kernel"]) for i in range(len(layers))]
    return tuple([kernels[0][0]] + [k[1] for k in kernels])


def weights_from_model(model, model_cfg: ModelConfig, rotation_head, centre_head) -> dict:
    """The network weights tree of a trained autoencoder (nnx module) and its two MLP heads."""
    from flax import nnx

    _, params, stats = nnx.split(_encoder_part(model, model_cfg.arch), nnx.Param, nnx.BatchStat)
    to_array = lambda x: jnp.asarray(x)  # noqa: E731
    weights = {"encoder": _stringify(nnx.to_pure_dict(params)), "batch_stats": _stringify(nnx.to_pure_dict(stats)),
               "rotation": head_to_tree(rotation_head), "centre": head_to_tree(centre_head)}
    weights = jax.tree.map(to_array, weights)
    check_weights(weights, model_cfg, f"object weights ({model_cfg.arch})")
    return weights


def check_weights(weights: dict, model_cfg: ModelConfig, where: str) -> None:
    """Raises PredictorError unless the heads fit the encoder (latent size, centre input)."""
    latent = model_cfg.latent_dim
    rot, cen = head_sizes(weights["rotation"]), head_sizes(weights["centre"])
    if rot[0] != latent or rot[-1] != 6:
        raise PredictorError(f"{where}: rotation head {rot} does not map the latent ({latent}) to 6D")
    if cen[0] != latent + 5 or cen[-1] != 2:
        raise PredictorError(f"{where}: centre head {cen} does not map [mu ({latent}), box, s] to 2")


# ------------------------------------------------------------------------------- loading


def from_run(run_dir, which: str = "best") -> Predictor:
    """The predictor of a pose run directory (RUN_DIR/obj_%06d/{ae,heads}), in memory.

    which: the autoencoder checkpoint ("best" or "latest"). Models come from
    cvmljax.checkpoint.load_autoencoder, heads from cvmljax.pipeline.load_heads.
    """
    from cvmljax import checkpoint, pipeline

    run_dir = Path(run_dir)
    obj_ids = pipeline.run_objects(run_dir)
    if not obj_ids:
        raise PredictorError(f"{run_dir}: no objects (no run.json objects and no obj_%06d folders)")
    objects = {}
    for obj_id in obj_ids:
        model, cfg = checkpoint.load_autoencoder(pipeline.ae_dir(run_dir, obj_id), which=which)
        fitted = pipeline.load_heads(run_dir, obj_id)
        size = fitted.config.get("image_size", cfg.model.image_size)
        if int(size) != cfg.model.image_size:
            raise PredictorError(f"{pipeline.heads_dir(run_dir, obj_id)}: heads trained on {size} px crops, "
                                 f"the autoencoder takes {cfg.model.image_size} px")
        objects[int(obj_id)] = ObjectPredictor(
            obj_id=int(obj_id), model_config=cfg.model,
            weights=weights_from_model(model, cfg.model, fitted.rotation, fitted.centre),
            network=jitted_network(cfg.model), depth=fitted.depth, codebook=fitted.codebook,
            K_train=check_K(fitted.K_train, f"{pipeline.heads_dir(run_dir, obj_id)} K_train"),
            heads_config=dict(fitted.config), model_box=_run_model_box(run_dir, obj_id))
    return Predictor(objects=objects, backend="model", source=str(run_dir))


def _run_model_box(run_dir, obj_id: int) -> ModelBox | None:
    """The object's box from the run's dataset models_info.json, where the run names one."""
    from cvmljax import bop, pipeline

    root = pipeline.read_run(run_dir).get("dataset_root")
    path = Path(root) / "models" / "models_info.json" if root else None
    if path is None or not path.is_file():
        return None
    info = bop.load_models_info(path).get(int(obj_id))
    if info is None:
        return None
    return ModelBox(float(info.diameter), np.asarray(info.min_xyz, np.float64), np.asarray(info.size_xyz, np.float64))


def is_run_dir(path) -> bool:
    path = Path(path)
    return (path / "run.json").is_file() or any(p.is_dir() for p in path.glob("obj_*/heads"))


def load_predictor(path, backend: str = "model") -> Predictor:
    """A Predictor from an exported predictor folder (cvml export) or a pose run directory.

    backend (exported folders): "model" runs the networks through cvmljax.models with the
    orbax weights; "exported" runs the serialized jax.export artifacts (no model code). A run
    directory always uses the model. Raises PredictorError (a ValueError) naming the problem.
    """
    from cvmljax import export

    path = Path(path)
    if backend not in ("model", "exported"):
        raise PredictorError(f"backend: expected 'model' or 'exported', got {backend!r}")
    if (path / export.PREDICTOR_JSON).is_file():
        return export.load_exported(path, backend=backend)
    if not path.is_dir():
        raise PredictorError(f"{path}: no such predictor folder or run directory")
    if is_run_dir(path):
        if backend != "model":
            raise PredictorError(f"{path}: a run directory has no exported networks; run cvml export first")
        return from_run(path)
    raise PredictorError(f"{path}: neither a predictor folder ({export.PREDICTOR_JSON}) nor a pose run "
                         f"directory (run.json, obj_%06d/heads)")


# ------------------------------------------------------------------------------ validation


def check_K(K, name: str = "K") -> np.ndarray:
    """K as float64 (3, 3); a PredictorError unless finite pinhole intrinsics (fx, fy > 0)."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise PredictorError(f"{name}: expected a 3x3 camera matrix of numbers") from None
    if K.shape != (3, 3):
        raise PredictorError(f"{name}: expected a 3x3 camera matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise PredictorError(f"{name}: not finite ({K.tolist()})")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise PredictorError(f"{name}: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
                             f"got {K.tolist()}")
    return K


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
    for i, (x, y, w, h) in enumerate(boxes):
        if not np.all(np.isfinite([x, y, w, h])):
            raise PredictorError(f"box {i} {[x, y, w, h]}: not finite")
        if w <= 0 or h <= 0:
            raise PredictorError(f"box {i} {[x, y, w, h]}: w and h must be > 0 px")
        if image_shape is not None:
            height, width = image_shape[:2]
            if x < 0 or y < 0 or x + w > width or y + h > height:
                raise PredictorError(f"box {i} {[x, y, w, h]}: outside the {width}x{height} image "
                                     f"(expected 0 <= x, x + w <= {width}, 0 <= y, y + h <= {height})")
    return boxes


def check_obj_ids(predictor: Predictor, obj_ids, n: int) -> np.ndarray:
    """obj_ids as int64 (N,), each one the predictor holds."""
    ids = np.asarray(obj_ids)
    if ids.ndim == 0:
        ids = np.full(n, ids)
    integral = np.issubdtype(ids.dtype, np.integer) or (
        np.issubdtype(ids.dtype, np.floating) and np.all(np.isfinite(ids)) and np.all(ids == np.round(ids)))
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
        crops = crops_NxSxSx3[start:start + BUCKETS[-1]]
        boxes = boxes_Nx4[start:start + BUCKETS[-1]].astype(np.float32)
        rows, size = len(crops), _bucket(len(crops))
        if rows < size:  # padding rows: black crops with a valid box, dropped below
            crops = np.concatenate([crops, np.zeros((size - rows,) + crops.shape[1:], np.uint8)])
            boxes = np.concatenate([boxes, np.repeat(boxes[:1], size - rows, axis=0)])
        out = obj.network(obj.weights, jnp.asarray(crops), jnp.asarray(boxes))
        for acc, value in zip((mu, R, centre), out):
            acc.append(np.asarray(value)[:rows])
    return tuple(np.concatenate(a) for a in (mu, R, centre))


def nearest_rotation(R_Nx3x3) -> np.ndarray:
    """The nearest rotations (SVD projection, float64) of float32 Gram-Schmidt outputs."""
    U, _, Vt = np.linalg.svd(np.asarray(R_Nx3x3, np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def knn_features(mu_NxL, boxes_Nx4, image_size: int) -> np.ndarray:
    """The depth KNN's features [mu, w, h, s] (N, L + 3) float64, s = S / max(w, h)."""
    boxes = np.asarray(boxes_Nx4, np.float64)
    scale = image_size / np.maximum(boxes[:, 2], boxes[:, 3])
    return np.concatenate([np.asarray(mu_NxL, np.float64), boxes[:, 2:4], scale[:, None]], axis=1)


def translation(centre_Nx2, depth_train_N, K_test, K_train) -> np.ndarray:
    """cam_t_m2c (N, 3) mm from the centre MLP (px) and the KNN depth (mm, training camera).

    t_z = depth * sqrt(fx^2 + fy^2)_test / sqrt(fx^2 + fy^2)_train; t_x, t_y by Eq. 5-6 with
    the test camera.
    """
    t_z = np.asarray(depth_train_N, np.float64) * geometry.depth_camera_ratio(K_test, K_train)
    return geometry.translation_from_centre_depth(np.asarray(centre_Nx2, np.float64), t_z, K_test)


def _estimate_object(obj: ObjectPredictor, crops, boxes, K, readout: str):
    mu, R_gs, centre = run_network(obj, crops, boxes)
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(R_gs)) and np.all(np.isfinite(centre))):
        raise PredictorError(f"obj_id {obj.obj_id}: the network gave non-finite outputs (corrupt weights?)")
    if readout == "codebook":
        if obj.codebook is None:
            raise PredictorError(f"obj_id {obj.obj_id}: read-out 'codebook' but the predictor has no codebook")
        from cvmljax.codebook import query_codebook

        R = nearest_rotation(query_codebook(obj.codebook, mu)[0])
    else:
        R = nearest_rotation(R_gs)
    depth = obj.depth.predict(knn_features(mu, boxes, obj.image_size))
    t = translation(centre, depth, K, obj.K_train)
    if not (np.all(np.isfinite(t)) and np.all(t[:, 2] > 0)):
        raise PredictorError(f"obj_id {obj.obj_id}: non-finite or non-positive depth estimate")
    return R, t


def _check_readout(readout: str) -> None:
    if readout not in READOUTS:
        raise PredictorError(f"readout: expected one of {READOUTS}, got {readout!r}")


def _assemble(predictor: Predictor, obj_ids: np.ndarray, crops_for, boxes, K, readout):
    n = len(obj_ids)
    R_out = np.zeros((n, 3, 3), np.float64)
    t_out = np.zeros((n, 3), np.float64)
    for obj_id in sorted(set(obj_ids.tolist())):
        rows = np.flatnonzero(obj_ids == obj_id)
        obj = predictor.objects[obj_id]
        R, t = _estimate_object(obj, crops_for(obj, rows), boxes[rows], K, readout)
        R_out[rows], t_out[rows] = R, t
    return R_out, t_out


def estimate_from_crops(predictor: Predictor, crops_NxSxSx3, boxes_Nx4, K_3x3, obj_ids_N,
                        readout: str = "cvml") -> tuple[np.ndarray, np.ndarray]:
    """Poses of pre-cut crops: (cam_R_m2c (N, 3, 3), cam_t_m2c (N, 3) mm), float64.

    crops: uint8 (N, S, S, 3) RGB cut with cvmljax.crop's rule around boxes_Nx4, the original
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
            raise PredictorError(f"crops: {crops.shape[1]}x{crops.shape[2]} px, the model of obj_id {obj_id} "
                                 f"takes {size}x{size}")
    return _assemble(predictor, ids, lambda obj, rows: crops[rows], boxes, K, readout)


def cut_crops(image_HxWx3, boxes_Nx4, size: int) -> np.ndarray:
    """uint8 (N, size, size, 3) crops: the square window of side max(w, h) centred on each box,
    zero padding outside the image, bicubic resize (cvmljax.crop, as in data preparation)."""
    crops = [crop.crop_and_resize(image_HxWx3, crop.square_window(box), size) for box in boxes_Nx4]
    return np.stack(crops) if crops else np.zeros((0, size, size, 3), np.uint8)


def estimate_poses(predictor: Predictor, image_HxWx3, boxes_Nx4, K_3x3, obj_ids_N,
                   readout: str = "cvml") -> tuple[np.ndarray, np.ndarray]:
    """Poses of the objects in boxes of one RGB image: (cam_R_m2c (N, 3, 3), cam_t_m2c (N, 3) mm).

    image: uint8 (H, W, 3) RGB; boxes: (N, 4) [x, y, w, h] px inside the image (a detector's
    or bbox_visib); K_3x3: the image's camera (px); obj_ids_N: the object of each box (or one
    id for all). Each box is cut into the object's S x S crop (cvmljax.crop), then as
    estimate_from_crops. Raises PredictorError for any bad input; never a pose from garbage.
    """
    _check_readout(readout)
    image = check_image(image_HxWx3)
    boxes = check_boxes(boxes_Nx4, None, image.shape)
    K = check_K(K_3x3)
    ids = check_obj_ids(predictor, obj_ids_N, len(boxes))
    return _assemble(predictor, ids, lambda obj, rows: cut_crops(image, boxes[rows], obj.image_size),
                     boxes, K, readout)


def replace(obj: ObjectPredictor, **changes) -> ObjectPredictor:
    """dataclasses.replace for ObjectPredictor (e.g. another network backend)."""
    return dataclasses.replace(obj, **changes)


# ------------------------------------------------------------------ files around a prediction


def read_image(path) -> np.ndarray:
    """An 8-bit 3-channel image file (PNG, JPEG, ...) as uint8 (H, W, 3) RGB."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise PredictorError(f"{path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise PredictorError(f"{path}: not a readable image (OpenCV could not decode it)")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise PredictorError(f"{path}: expected an 8-bit RGB image, got {image.dtype} with {channels} channel(s)")
    return np.ascontiguousarray(image[:, :, ::-1])


def camera_from_json(obj, where: str, im_id: int | None = None) -> np.ndarray:
    """K (3, 3) from a camera JSON: {"cam_K": 9 numbers row-major} (a BOP scene_camera entry),
    {"K": 3x3 or 9}, {"fx", "fy", "cx", "cy"}, or a whole scene_camera.json with im_id."""
    if isinstance(obj, Mapping) and im_id is not None and str(im_id) in obj:
        obj = obj[str(im_id)]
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
    return [{"obj_id": int(o), "box": [float(v) for v in b], "score": float(s),
             "R": [float(v) for v in np.asarray(R).reshape(9)], "t": [float(v) for v in t]}
            for R, t, o, b, s in zip(R_Nx3x3, t_Nx3, obj_ids_N, boxes_Nx4, scores_N)]


_AXIS_COLOURS = ((230, 30, 30), (30, 200, 30), (40, 110, 255))  # x red, y green, z blue (RGB)


def draw_overlay(predictor: Predictor, image_HxWx3, R_Nx3x3, t_Nx3, K_3x3, obj_ids_N) -> np.ndarray:
    """A copy of the image with each pose drawn: the model's 3D box (models_info) where the
    predictor knows it, else the model axes (x red, y green, z blue, about 60 px long)."""
    import cv2

    from cvmljax.overlays import draw_box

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
            cv2.line(out, tuple(int(v) for v in uv[0]), tuple(int(v) for v in uv[axis + 1]),
                     _AXIS_COLOURS[axis], 2, cv2.LINE_AA)
    return out


def write_png(path, image_HxWx3) -> Path:
    """An RGB uint8 image as PNG, written under a temporary name and renamed."""
    return atomic.write_png(path, image_HxWx3)
