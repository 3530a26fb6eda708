"""The read-out math shared by training, evaluation and serving: latents + boxes -> poses.

One definition of each: the depth KNN's features
(the reference's [mu, w, h, s] or the size-ratio read-out's) and its depth, the centre MLP's
features [mu, x, y, w, h, s], the translation from centre and depth (Eq. 5-6 with the
test/train camera ratio), the nearest rotation, the baselines' rotations,
fitting the read-outs on latents (`fit_heads`) and applying them (`estimate_poses`), and the
read-out names (docs/method.md, Heads and KNN).
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cvmljax.bopkit import bop, metrics
from cvmljax.core import crop, geometry
from cvmljax.core.heads_config import METHOD_READOUTS, READOUTS  # noqa: F401  (their names, re-exported)
from cvmljax.pose import codebook, heads, knn

READOUT_TITLES = {
    "cvml": "CVML (MLP)",
    "codebook": "codebook (AAE)",
    "chance": "chance",
    "mean_rotation": "mean rotation",
}


class ReadoutError(ValueError):
    """Read-outs that cannot be fitted on what was given, in one line."""


# ------------------------------------------------------------------------------- features


def knn_features(mu_NxL, boxes_Nx4, crop_scale_N) -> np.ndarray:
    """The depth KNN's features [mu, w, h, s] (N, L + 3) float64: box size (px) and crop scale s."""
    box = np.asarray(boxes_Nx4, np.float64)
    return np.concatenate(
        [np.asarray(mu_NxL, np.float64), box[:, 2:4], np.asarray(crop_scale_N, np.float64)[:, None]], axis=1
    )


# The size-ratio read-out's weight of log(w / h) against the standardised latent (whose pairs lie
# ~sqrt(2 L) = 16 apart for L = 128): chosen from 0, 10 and 30 on the validation crops of our
# lmo-preset renders (docs/method.md, Heads and KNN: depth under occlusion), never on test images.
ASPECT_WEIGHT = 30.0


def box_diagonal(boxes_Nx4) -> np.ndarray:
    """hypot(w, h) (N,) float64 px of boxes [x, y, w, h]: the size the size-ratio depth scales by."""
    box = np.asarray(boxes_Nx4, np.float64).reshape(-1, 4)
    return np.hypot(box[:, 2], box[:, 3])


def depth_features(readout: str, mu_NxL, boxes_Nx4, crop_scale_N, mu_scale_L=None) -> np.ndarray:
    """The depth KNN's features (N, F) float64 for a read-out of cvmljax.pose.knn.DEPTH_READOUTS.

    reference: [mu, w, h, s] (knn_features), the paper's; size_ratio: [mu / mu_scale,
    ASPECT_WEIGHT * log(w / h)], the view alone (the latent and the box's shape, not its size).
    """
    if readout == "reference":
        return knn_features(mu_NxL, boxes_Nx4, crop_scale_N)
    if readout != "size_ratio":
        raise ReadoutError(f"depth read-out: expected one of {knn.DEPTH_READOUTS}, got {readout!r}")
    if mu_scale_L is None:
        raise ReadoutError("depth read-out 'size_ratio' needs mu_scale (the training latents' std)")
    box = np.asarray(boxes_Nx4, np.float64).reshape(-1, 4)
    aspect = np.log(box[:, 2] / box[:, 3])
    return np.concatenate([np.asarray(mu_NxL, np.float64) / mu_scale_L, ASPECT_WEIGHT * aspect[:, None]], axis=1)


def depth_feature_count(readout: str, latent_dim: int) -> int:
    """How many features depth_features gives for latents of latent_dim numbers."""
    if readout not in knn.DEPTH_READOUTS:
        raise ReadoutError(f"depth read-out: expected one of {knn.DEPTH_READOUTS}, got {readout!r}")
    return int(latent_dim) + (3 if readout == "reference" else 1)


def depth_target_scale(readout: str, boxes_Nx4) -> np.ndarray:
    """What a depth KNN's target is t_z times (N,): the box diagonal for "size_ratio", 1 for "reference"."""
    return box_diagonal(boxes_Nx4) if readout == "size_ratio" else np.ones(len(np.asarray(boxes_Nx4).reshape(-1, 4)))


def predict_depth(model: knn.KnnDepthModel, mu_NxL, boxes_Nx4, crop_scale_N) -> np.ndarray:
    """t_z (N,) mm in the training camera from a fitted depth KNN of either read-out.

    size_ratio: the neighbours' t_z * diagonal averaged, over the query's diagonal: a training
    crop of the same view at another distance still gives the right depth (pinhole: t_z times the
    projected size is constant for one view), which a neighbour in [mu, w, h, s] needs the same
    distance for.
    """
    pred = model.predict(depth_features(model.readout, mu_NxL, boxes_Nx4, crop_scale_N, model.mu_scale))
    return pred / depth_target_scale(model.readout, boxes_Nx4)


def centre_features(mu_NxL, boxes_Nx4, crop_size: int = 128) -> np.ndarray:
    """The centre head's input [mu, x, y, w, h, s] (N, L + 5) float32; s = crop_size / max(w, h).

    boxes are the crop boxes [x, y, w, h] in px (bbox_visib or a detector's), as the reference.
    """
    mu = np.asarray(mu_NxL, dtype=np.float32)
    boxes = np.asarray(boxes_Nx4, dtype=np.float32)
    if mu.ndim != 2 or boxes.shape != (mu.shape[0], 4):
        raise heads.HeadsError(
            f"centre_features: expected mu (N, L) and boxes (N, 4), got {mu.shape} and {boxes.shape}"
        )
    with np.errstate(divide="ignore"):
        scale = crop.crop_scale(boxes, crop_size, dtype=np.float32)
    ok = (scale > 0) & np.isfinite(scale)
    if not ok.all():
        raise heads.HeadsError(f"centre_features: {int((~ok).sum())} box(es) with max(w, h) <= 0 px")
    return np.concatenate([mu, boxes, scale[:, None]], axis=1)


def centre_features_jax(mu_BxL: jax.Array, boxes_Bx4: jax.Array, crop_size: int) -> jax.Array:
    """centre_features inside a jitted function (float32, no checks: the caller checked the boxes)."""
    boxes = boxes_Bx4.astype(jnp.float32)
    return jnp.concatenate(
        [mu_BxL, boxes, crop.crop_scale(boxes, crop_size, dtype=jnp.float32, xp=jnp)[:, None]], axis=1
    )


# ------------------------------------------------------------------------------ rotations


def nearest_rotation(R_Nx3x3) -> np.ndarray:
    """The nearest rotations (SVD projection, float64): float32 Gram-Schmidt outputs made exact."""
    U, _, Vt = np.linalg.svd(np.asarray(R_Nx3x3, np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def mean_rotation(R_Nx3x3: np.ndarray) -> np.ndarray:
    """The chordal L2 mean of rotations: the SO(3) projection of their arithmetic mean."""
    U, _, Vt = np.linalg.svd(np.mean(np.asarray(R_Nx3x3, np.float64), axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def random_rotations(n: int, seed) -> np.ndarray:
    """n rotations uniform on SO(3) (normalised Gaussian quaternions), (n, 3, 3) float64."""
    q = np.random.default_rng(seed).normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def symmetry_rotations(info: bop.ModelInfo, max_sym_disc_step: float = 0.01) -> np.ndarray:
    """The rotation parts (S, 3, 3) of the object's symmetry transformations, identity left out
    (the symmetry-aware loss adds it): cvmljax.bopkit.metrics.symmetry_transformations, bop_toolkit's
    discretisation. Translations do not enter a rotation loss."""
    R_s, _ = metrics.symmetry_transformations(info, max_sym_disc_step)
    keep = np.abs(R_s - np.eye(3)).max(axis=(1, 2)) > 1e-12
    return R_s[keep]


# ---------------------------------------------------------------------------- translation


def translation(centre_Nx2, depth_train_N, K_test, K_train) -> np.ndarray:
    """cam_t_m2c (N, 3) mm from the centre MLP (px) and the KNN depth (mm, training camera).

    t_z = depth * sqrt(fx^2 + fy^2)_test / sqrt(fx^2 + fy^2)_train; t_x, t_y by Eq. 5-6 with
    the test camera (K_test 3x3 or one per row).
    """
    t_z = np.asarray(depth_train_N, np.float64) * geometry.depth_camera_ratio(K_test, K_train)
    return geometry.translation_from_centre_depth(np.asarray(centre_Nx2, np.float64), t_z, K_test)


# ---------------------------------------------------------------------------- fit / apply


@dataclass(frozen=True)
class Heads:
    """The fitted read-outs of one object (what RUN_DIR/obj/heads/ holds)."""

    rotation: heads.MLPHead
    centre: heads.MLPHead
    depth: knn.KnnDepthModel
    codebook: codebook.Codebook
    K_train: np.ndarray  # (3, 3) the camera the depths were learnt with
    mean_rotation: np.ndarray  # (3, 3) chordal mean of the training rotations
    config: dict  # heads_config.json


@dataclass(frozen=True)
class FittedHeads:
    """What fit_heads learnt (the read-outs, config empty) and how: training histories."""

    heads: Heads
    rotation_history: dict
    centre_history: dict
    knn_errors: np.ndarray  # validation translation MAE (mm) for K = 1..k_max
    symmetries: np.ndarray | None  # the symmetry-aware loss's rotations, None for the plain loss


def _reference_camera(K_Nx3x3: np.ndarray) -> np.ndarray:
    # The first training camera; depths of samples seen through another camera are rescaled to
    # it (the same focal-length ratio the test-time correction uses), a no-op for one camera.
    return np.asarray(K_Nx3x3[0], np.float64)


@dataclass(frozen=True)
class DepthRows:
    """More rows for the depth KNN beyond the training crops (`cvml train-heads --knn-split`): the latents
    (M, L) of other crops of the same object through the same autoencoder, their shard metadata
    (the fields fit_depth reads: cam_t_m2c, K, crop_box, crop_scale, ...), and latents of C copies of
    them (C, M, L) with those copies' boxes (C, M, 4) px (None: the crops' own), as the training
    rows' translation copies. Every row is a training row: K is still chosen on the validation crops."""

    mu: np.ndarray
    meta: dict
    copies: np.ndarray | None = None
    copy_boxes: np.ndarray | None = None


def _depth_blocks(readout: str, mu, meta: dict, copies, copy_boxes, mu_scale):
    """Depth features of a set of crops and their copies, one block after another, and the
    metadata of every row (the copies with their own boxes and crop scales)."""
    copies = [] if copies is None else list(np.asarray(copies, np.float64))
    clean_boxes = np.asarray(meta["crop_box"], np.float64)
    if copy_boxes is None:
        copy_boxes = [clean_boxes] * len(copies)
    else:
        copy_boxes = list(np.asarray(copy_boxes, np.float64))
        if len(copy_boxes) != len(copies):
            raise ReadoutError(f"fit_depth: {len(copies)} copies but {len(copy_boxes)} sets of copy boxes")
    blocks = [(np.asarray(mu, np.float64), clean_boxes), *zip(copies, copy_boxes)]
    scales = [rescaled_crop_scale(meta, b) for _, b in blocks]
    features = np.concatenate([depth_features(readout, m, b, s, mu_scale) for (m, b), s in zip(blocks, scales)])
    if len(blocks) > 1:
        meta = {k: np.concatenate([np.asarray(meta[k])] * len(blocks)) for k in _DEPTH_FIELDS}
        meta["crop_box"] = np.concatenate([b for _, b in blocks])
        meta["crop_scale"] = np.concatenate(scales)
    return features, meta, len(blocks)


def fit_depth(
    mu_NxL,
    meta: dict,
    train_rows,
    val_rows,
    readout: str = "reference",
    copies_CxNxL=None,
    copy_boxes_CxNx4=None,
    extra_rows: tuple[DepthRows, ...] = (),
):
    """The depth KNN of a read-out (cvmljax.pose.knn.DEPTH_READOUTS; docs/method.md, Heads and KNN)
    on latents (N, L) of samples with shard metadata `meta`. Returns as fit_depth_on.

    copies_CxNxL: latents of C augmented copies of the same crops (heads.augmented_translation,
    heads.augmented_occluded_copies): the copies of the training rows join the neighbours with
    their depths and boxes, copy_boxes_CxNx4 (C, N, 4) px where a copy has its own (an occluder
    shrank it), else their crops'. extra_rows: DepthRows of other crops that join the neighbours
    with their copies. K is still chosen on the clean validation rows, and mu_scale comes from the
    clean training latents, so the features of a query depend on neither the copies nor the extra rows."""
    mu = np.asarray(mu_NxL, np.float64)
    tr, va = _row_mask(train_rows, len(mu)), _row_mask(val_rows, len(mu))
    mu_scale = None
    if readout == "size_ratio":
        mu_scale = mu[tr].std(axis=0) + 1e-6  # no dimension divides by zero
    features, meta, n_blocks = _depth_blocks(readout, mu, meta, copies_CxNxL, copy_boxes_CxNx4, mu_scale)
    if n_blocks > 1:
        tr = np.concatenate([tr] * n_blocks)
        va = np.concatenate([va, np.zeros(len(mu) * (n_blocks - 1), bool)])
    for rows in extra_rows:
        missing = [k for k in _DEPTH_FIELDS if k not in rows.meta]
        if missing or np.shape(rows.mu)[1:] != mu.shape[1:]:
            raise ReadoutError(
                f"fit_depth: extra rows need latents of {mu.shape[1]} numbers and the fields {_DEPTH_FIELDS}; "
                f"got shape {np.shape(rows.mu)}, missing {missing}"
            )
        f, m, _ = _depth_blocks(readout, rows.mu, rows.meta, rows.copies, rows.copy_boxes, mu_scale)
        features = np.concatenate([features, f])
        meta = {k: np.concatenate([np.asarray(meta[k]), np.asarray(m[k])]) for k in _DEPTH_FIELDS}
        tr = np.concatenate([tr, np.ones(len(f), bool)])
        va = np.concatenate([va, np.zeros(len(f), bool)])
    return fit_depth_on(features, meta, tr, va, readout=readout, mu_scale=mu_scale)


def rescaled_crop_scale(meta: dict, boxes_Nx4) -> np.ndarray:
    """The crop scale s = S / side (N,) of meta's crops cut around other boxes (N, 4) instead (the
    same S): the crops' own where the side is theirs, bit for bit."""
    clean = np.asarray(meta["crop_box"], np.float64)
    side, new_side = np.maximum(clean[:, 2], clean[:, 3]), np.maximum(boxes_Nx4[:, 2], boxes_Nx4[:, 3])
    scale = np.asarray(meta["crop_scale"], np.float64)
    return np.where(new_side == side, scale, scale * side / new_side)


def _row_mask(rows, n: int) -> np.ndarray:
    """Boolean or index rows as a boolean mask of n rows."""
    mask = np.zeros(n, bool)
    mask[np.asarray(rows)] = True
    return mask


def fit_depth_on(features_NxF, meta: dict, train_rows, val_rows, *, readout: str = "reference", mu_scale=None):
    """The depth KNN on given features (N, F) of samples with shard metadata `meta`: depths
    rescaled to the first training camera (times the crop box's diagonal for "size_ratio"), K
    from 1..19 by the validation translation MAE. Returns (cvmljax.pose.knn.KnnDepthModel,
    validation MAE (mm) per K, K_train 3x3)."""
    features = np.asarray(features_NxF)
    K_train = _reference_camera(meta["K"][train_rows])
    ratio = geometry.depth_camera_ratio(meta["K"], K_train)
    per_size = depth_target_scale(readout, meta["crop_box"])
    target = meta["cam_t_m2c"][:, 2] / ratio * per_size
    centres = geometry.centre_from_translation(meta["cam_t_m2c"][val_rows], meta["K"][val_rows])
    mae = knn.translation_mae_fn(centres, meta["K"][val_rows], meta["cam_t_m2c"][val_rows])
    k_max = int(min(knn.K_MAX, len(features[train_rows])))
    model, errors = knn.fit_depth_knn(
        features[train_rows],
        target[train_rows],
        features[val_rows],
        lambda pred: mae(pred / per_size[val_rows] * ratio[val_rows]),
        k_max=k_max,
        readout=readout,
        mu_scale=mu_scale,
    )
    return model, errors, K_train


_FIT_FIELDS = ("cam_R_m2c", "cam_t_m2c", "K", "crop_box", "crop_scale")
_DEPTH_FIELDS = _FIT_FIELDS[1:]  # what fit_depth_on reads


def _check_fit_meta(meta: dict, used_N: np.ndarray) -> None:
    n = len(used_N)
    for name in _FIT_FIELDS:
        if name not in meta:
            raise ReadoutError(f"fit_heads: metadata lacks field {name!r}")
        if len(meta[name]) != n:
            raise ReadoutError(f"fit_heads: field {name!r} has {len(meta[name])} rows, mu has {n}")
    if "inst_idx" in meta and np.any(np.asarray(meta["inst_idx"])[used_N] < 0):
        raise ReadoutError("fit_heads: rows without a GT pose (inst_idx -1) cannot train heads")


def _models_info_for(latents) -> dict:
    root = latents.info.get("source_root")
    path = Path(root or ".") / "models" / "models_info.json"
    if not root or not path.is_file():
        raise ReadoutError(f"models_info.json not found at {path} (source root of the shards)")
    return bop.load_models_info(path)


def stack_copies(copies_CxNxL, rows, *labels):
    """Each copy's rows `rows` one after another, (C * n, L), and each label array's rows tiled to
    match: the one row layout of latents with augmented copies (fit_heads, the benchmarks).
    copies_CxNxL: a (C, N, L) array or a sequence of C (N, L) arrays (only the rows are copied)."""
    x = np.concatenate([np.asarray(c)[rows] for c in copies_CxNxL])
    return (x, *(np.concatenate([np.asarray(lab)[rows]] * len(copies_CxNxL)) for lab in labels))


def _with_copies(mu_NxL, augmented_CxNxL, rows, *labels):
    """mu[rows] followed by each augmented copy's rows, and each label array tiled to match."""
    if augmented_CxNxL is None:
        return (mu_NxL[rows], *(lab[rows] for lab in labels))
    return stack_copies([mu_NxL, *np.asarray(augmented_CxNxL, mu_NxL.dtype)], rows, *labels)


def translation_copies(mu_NxL, crop_box_Nx4, box_mu_CxNxL=None, occluded_mu_CxNxL=None, occluded_boxes_CxNx4=None):
    """The copies of a set of crops (latents (N, L), boxes (N, 4) px) that the translation read-outs
    fit on, a list of (latents (N, L) in mu's dtype, boxes (N, 4)): the box-keeping ones
    (heads.augmented_translation) with the crops' boxes, then the occluded ones
    (heads.augmented_occluded_copies) with their own; [] for neither."""
    dtype, clean_box = np.asarray(mu_NxL).dtype, np.asarray(crop_box_Nx4, np.float64)
    out = [(b, clean_box) for b in ([] if box_mu_CxNxL is None else np.asarray(box_mu_CxNxL, dtype))]
    if occluded_mu_CxNxL is not None:
        out += list(zip(np.asarray(occluded_mu_CxNxL, dtype), np.asarray(occluded_boxes_CxNx4, np.float64)))
    return out


def fit_heads(
    lat,
    train_rows,
    val_rows,
    heads_cfg,
    *,
    obj_id: int,
    seed: int = 0,
    progress: bool = False,
    augmented_mu=None,
    augmented_box_mu=None,
    occluded_mu=None,
    occluded_boxes=None,
    extra_depth_rows: tuple[DepthRows, ...] = (),
) -> FittedHeads:
    """Fit the rotation MLP, centre MLP, depth KNN and codebook on lat's train_rows (boolean or
    index arrays), selecting by val_rows: arrays in, arrays out (pipeline.train_heads writes them).

    lat: latents with .mu (N, L), .meta (shard metadata, cvmljax.data.shards.META_FIELDS) and .info
    ("image_size"; "source_root" for the symmetries of a symmetry-aware config).
    augmented_mu: (C, N, L) latents of C augmented copies of lat's crops (cvmljax.training.augmented_latents),
    needed when heads_cfg.augmented_copies = C > 0: the rotation MLP trains and early-stops on the
    clean latents and the copies of the same rows. augmented_box_mu: (C, N, L) latents of C copies
    drawn without the window's shift and scale, so each keeps its crop's box, needed when
    heads_cfg.augmented_translation: the centre MLP trains and early-stops on the clean latents and
    these copies, and the depth KNN holds the copies of the training rows too (fit_depth). The
    codebook stays on the clean latents (docs/method.md, Heads and KNN: why). occluded_mu (C', N, L)
    and occluded_boxes (C', N, 4) px: latents of heads_cfg.augmented_occluded_copies = C' copies whose
    object an occluder cut so that the visible box shrank, cut anew around it from the training image
    (cvmljax.data.occlusion), and those boxes: the centre MLP and the depth KNN fit on them too, each with its own box.
    extra_depth_rows: DepthRows of other crops of the object that the depth KNN holds as well (only it).
    """
    tr, va = _row_mask(train_rows, len(lat)), _row_mask(val_rows, len(lat))
    if tr.sum() < 1 or va.sum() < 1 or (tr & va).any():
        raise ReadoutError(
            f"fit_heads: {int(tr.sum())} training and {int(va.sum())} validation rows "
            f"({int((tr & va).sum())} in both); need disjoint, non-empty sets"
        )
    m, S = lat.meta, int(lat.info["image_size"])
    _check_fit_meta(m, tr | va)
    copies = int(heads_cfg.augmented_copies)
    if copies > 0:
        shape = None if augmented_mu is None else np.shape(augmented_mu)
        if shape != (copies, len(lat), lat.mu.shape[1]):
            raise ReadoutError(
                f"fit_heads: augmented_copies={copies} needs augmented latents of shape "
                f"{(copies, len(lat), lat.mu.shape[1])}, got {shape}"
            )
    else:
        augmented_mu = None
    if heads_cfg.augmented_translation:
        shape = None if augmented_box_mu is None else np.shape(augmented_box_mu)
        if shape != (copies, len(lat), lat.mu.shape[1]):
            raise ReadoutError(
                f"fit_heads: augmented_translation needs latents of {copies} copies that kept their boxes, "
                f"of shape {(copies, len(lat), lat.mu.shape[1])}, got {shape}"
            )
        box_copies = np.asarray(augmented_box_mu, lat.mu.dtype)
    else:
        box_copies = None
    occluded = int(heads_cfg.augmented_occluded_copies)
    if occluded:
        shapes = tuple(None if a is None else np.shape(a) for a in (occluded_mu, occluded_boxes))
        want = ((occluded, len(lat), lat.mu.shape[1]), (occluded, len(lat), 4))
        if shapes != want:
            raise ReadoutError(
                f"fit_heads: augmented_occluded_copies={occluded} needs occluded latents and boxes of shapes "
                f"{want[0]} and {want[1]}, got {shapes[0]} and {shapes[1]}"
            )
    copies_of_translation = translation_copies(
        lat.mu, m["crop_box"], box_copies, *((occluded_mu, occluded_boxes) if occluded else (None, None))
    )
    symmetries, rot_cfg = None, heads_cfg
    if heads_cfg.symmetry_aware:
        info = _models_info_for(lat).get(int(obj_id))
        if info is None:
            raise ReadoutError(f"object {obj_id} is not in the models_info.json of {lat.info.get('source_root')}")
        symmetries = symmetry_rotations(info)
        if len(symmetries) == 0:  # nothing to be aware of: the plain loss is the same loss
            symmetries, rot_cfg = None, dataclasses.replace(heads_cfg, symmetry_aware=False)
    key_rot, key_cen = jax.random.split(jax.random.key(seed))
    x_tr, R_tr = _with_copies(lat.mu, augmented_mu, tr, m["cam_R_m2c"])
    x_va, R_va = _with_copies(lat.mu, augmented_mu, va, m["cam_R_m2c"])
    rot_head, rot_hist = heads.train_rotation_head(
        x_tr, R_tr, x_va, R_va, rot_cfg, key_rot, symmetries=symmetries, progress=progress
    )
    feats = [centre_features(b, box, crop_size=S) for b, box in [(lat.mu, m["crop_box"]), *copies_of_translation]]
    centres = geometry.centre_from_translation(m["cam_t_m2c"], m["K"])
    f_tr, c_tr = stack_copies(feats, tr, centres)
    f_va, c_va = stack_copies(feats, va, centres)
    cen_head, cen_hist = heads.train_centre_head(f_tr, c_tr, f_va, c_va, heads_cfg, key_cen, progress=progress)
    depth_model, knn_errors, K_train = fit_depth(
        lat.mu,
        m,
        tr,
        va,
        heads_cfg.depth_readout,
        [b for b, _ in copies_of_translation] or None,
        [box for _, box in copies_of_translation] or None,
        extra_rows=tuple(extra_depth_rows),
    )
    book = codebook.build_codebook(lat.mu[tr], m["cam_R_m2c"][tr])
    fitted = Heads(
        rotation=rot_head, centre=cen_head, depth=depth_model, codebook=book, K_train=K_train,
        mean_rotation=mean_rotation(m["cam_R_m2c"][tr]), config={},
    )  # fmt: skip
    return FittedHeads(
        heads=fitted, rotation_history=rot_hist, centre_history=cen_hist, knn_errors=knn_errors, symmetries=symmetries
    )


@dataclass(frozen=True)
class SplitPoses:
    """Estimated poses of one object on one split: a rotation per read-out, one translation.

    R: read-out name (READOUTS) -> cam_R_m2c (N, 3, 3); t: cam_t_m2c (N, 3) mm (centre MLP +
    KNN depth, Eq. 5-6 with each sample's camera); meta: the latents' shard metadata (GT pose,
    K, ids, crop windows, det_score); info: the latents' info dict.
    """

    obj_id: int
    split: str
    R: dict
    t: np.ndarray
    meta: dict
    info: dict

    def __len__(self) -> int:
        return len(self.t)


def estimate_poses(latents, fitted: Heads, obj_id: int, split: str, seed: int = 0) -> SplitPoses:
    """Every read-out (READOUTS) on a latents set (arrays in, arrays out; docs/method.md, Heads and KNN)."""
    m, S = latents.meta, int(latents.info["image_size"])
    n = len(latents)
    R_cvml = nearest_rotation(heads.predict_rotation(fitted.rotation, latents.mu))
    R_book = nearest_rotation(codebook.query_codebook(fitted.codebook, latents.mu)[0])
    centre = heads.predict_centre(fitted.centre, centre_features(latents.mu, m["crop_box"], crop_size=S))
    depth = predict_depth(fitted.depth, latents.mu, m["crop_box"], m["crop_scale"])
    t = translation(centre, depth, m["K"], fitted.K_train)
    chance_seed = [int(seed), int(obj_id), zlib.crc32(split.encode())]
    R = {
        "cvml": R_cvml,
        "codebook": R_book,
        "chance": random_rotations(n, chance_seed),
        "mean_rotation": np.broadcast_to(fitted.mean_rotation, (n, 3, 3)).copy(),
    }
    return SplitPoses(obj_id=int(obj_id), split=split, R=R, t=t, meta=dict(m), info=dict(latents.info))
