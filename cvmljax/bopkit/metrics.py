"""Pose errors, vectorised over poses, as bop_toolkit's pose_error.py defines them.

Every function takes the model points pts (N, 3) in mm and P poses at once: rotations
R (P, 3, 3), translations t (P, 3) in mm (BOP `cam_R_m2c`, `cam_t_m2c`), and returns (P,)
errors. Symmetries are the (S, 3, 3) rotations and (S, 3) translations (mm) of
`symmetry_transformations`, identity first. The LineMod protocol (ADD(S) accuracy at 10 % of
the diameter, averaged over objects) is here too; the BOP19 protocol is in cvmljax.bopkit.bop19.
Projection is plain pinhole like bop_toolkit's misc.project_pts: no check that points are in
front of the camera (an estimate behind it just gets a large error).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cvmljax.bopkit.bop_format import ModelInfo

# Bound on the (P, S, N, 3) intermediates of mssd / mspd, in float64 entries (64 MiB).
_MAX_ENTRIES = 8 * 2**20

# LineMod object names (BOP obj_id), for tables.
LINEMOD_NAMES = {
    1: "ape",
    2: "benchvise",
    3: "bowl",
    4: "cam",
    5: "can",
    6: "cat",
    7: "cup",
    8: "driller",
    9: "duck",
    10: "eggbox",
    11: "glue",
    12: "holepuncher",
    13: "iron",
    14: "lamp",
    15: "phone",
}
# The LineMod protocol's objects (bowl 3 and cup 7 left out; docs/method.md, Metrics and BOP19).
LINEMOD_OBJ_IDS = (1, 2, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14, 15)


class MetricsError(ValueError):
    """Bad input to a pose metric (shapes, non-finite values), in one line."""


def _points(pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise MetricsError(f"model points: expected a non-empty (N, 3) array, got shape {pts.shape}")
    return pts


def _poses(R, t, name: str) -> tuple[np.ndarray, np.ndarray]:
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim == 2:
        R, t = R[None], t.reshape(1, -1)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
        raise MetricsError(f"{name}: expected R (P, 3, 3) and t (P, 3) mm, got {R.shape} and {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise MetricsError(f"{name}: non-finite rotation or translation values")
    return R, t


def _pairs(R_e, t_e, R_g, t_g):
    R_e, t_e = _poses(R_e, t_e, "estimated pose")
    R_g, t_g = _poses(R_g, t_g, "ground-truth pose")
    if R_e.shape[0] != R_g.shape[0]:
        raise MetricsError(f"{R_e.shape[0]} estimated poses but {R_g.shape[0]} ground-truth poses")
    return R_e, t_e, R_g, t_g


def _symmetries(syms) -> tuple[np.ndarray, np.ndarray]:
    if syms is None:
        return np.eye(3)[None], np.zeros((1, 3))
    R_s, t_s = (np.asarray(a, dtype=np.float64) for a in syms)
    if R_s.ndim != 3 or R_s.shape[1:] != (3, 3) or t_s.shape != (R_s.shape[0], 3) or not len(R_s):
        raise MetricsError(f"symmetries: expected R (S, 3, 3) and t (S, 3), got {R_s.shape} and {t_s.shape}")
    return R_s, t_s


def transform_points(pts_Nx3, R_Px3x3, t_Px3) -> np.ndarray:
    """Model points under P poses: R x + t, (P, N, 3) mm."""
    return np.einsum("pij,nj->pni", R_Px3x3, pts_Nx3) + t_Px3[:, None, :]


def add(pts, R_e, t_e, R_g, t_g) -> np.ndarray:
    """ADD (Hinterstoisser et al. 2012): mean over model points of ||P_e x - P_g x||, (P,) mm."""
    pts = _points(pts)
    R_e, t_e, R_g, t_g = _pairs(R_e, t_e, R_g, t_g)
    diff = np.einsum("pij,nj->pni", R_e - R_g, pts) + (t_e - t_g)[:, None, :]
    return np.linalg.norm(diff, axis=2).mean(axis=1)


def adds(pts, R_e, t_e, R_g, t_g) -> np.ndarray:
    """ADD-S (bop_toolkit's `adi`): mean over GT-posed points of the distance to the nearest
    estimated-posed point, (P,) mm.

    Distances are invariant to moving both point sets rigidly, so every pose is queried in
    the estimate's model frame, R_e^T (P_g x - t_e), against one k-d tree of the model points.
    """
    pts = _points(pts)
    R_e, t_e, R_g, t_g = _pairs(R_e, t_e, R_g, t_g)
    tree = cKDTree(pts)
    gt = transform_points(pts, R_g, t_g) - t_e[:, None, :]
    in_est_frame = np.einsum("pji,pnj->pni", R_e, gt)
    dists, _ = tree.query(in_est_frame.reshape(-1, 3), k=1)
    return dists.reshape(R_e.shape[0], -1).mean(axis=1)


def _affine_rows(M_Xx3x3: np.ndarray, v_Xx3: np.ndarray, pts_3xN: np.ndarray) -> np.ndarray:
    """M x + v for every point, as one (3X, 3) x (3, N) GEMM: (X, 3, N)."""
    out = (M_Xx3x3.reshape(-1, 3) @ pts_3xN).reshape(M_Xx3x3.shape[0], 3, -1)
    out += v_Xx3[:, :, None]
    return out


def _per_symmetry_max(pts, R_e, t_e, R_g, t_g, syms, K, chunk_entries: int) -> np.ndarray:
    """max over points of the 3D (K None) or projected (K given) distance, per pose and
    symmetry, (P, S); the GT pose composed with each symmetry as bop_toolkit does:
    R_g R_s, R_g t_s + t_g."""
    R_s, t_s = _symmetries(syms)
    p, s, n = R_e.shape[0], R_s.shape[0], pts.shape[0]
    pts_3xN = np.ascontiguousarray(pts.T)
    out = np.empty((p, s))
    step = max(1, chunk_entries // (s * n * 3))
    for a in range(0, p, step):
        b = slice(a, a + step)
        m = R_e[b].shape[0]
        R_gs = np.matmul(R_g[b][:, None], R_s[None])  # (m, s, 3, 3)
        t_gs = np.matmul(R_g[b][:, None], t_s[None, :, :, None])[..., 0] + t_g[b][:, None, :]
        if K is None:
            # P_e x - P_gs x = (R_e - R_gs) x + (t_e - t_gs): one product per symmetry.
            diff = _affine_rows(
                (R_e[b][:, None] - R_gs).reshape(-1, 3, 3), (t_e[b][:, None] - t_gs).reshape(-1, 3), pts_3xN
            )
            sq = np.einsum("xcn,xcn->xn", diff, diff)
        else:
            # Homogeneous image points K (R x + t) = (K R) x + K t, then divide by the third.
            K_b = K[b]
            est = _affine_rows(K_b @ R_e[b], np.einsum("pij,pj->pi", K_b, t_e[b]), pts_3xN)
            gt = _affine_rows(
                (K_b[:, None] @ R_gs).reshape(-1, 3, 3), np.einsum("pij,psj->psi", K_b, t_gs).reshape(-1, 3), pts_3xN
            )
            uv_e = est[:, :2] / est[:, 2:3]
            uv_g = (gt[:, :2] / gt[:, 2:3]).reshape(m, s, 2, n)
            d = uv_g - uv_e[:, None]
            sq = np.einsum("pscn,pscn->psn", d, d).reshape(m * s, n)
        out[b] = np.sqrt(sq.max(axis=1)).reshape(m, s)
    return out


def mssd(pts, R_e, t_e, R_g, t_g, syms=None, *, chunk_entries: int = _MAX_ENTRIES) -> np.ndarray:
    """MSSD (BOP19): min over symmetries S of max over model points of ||P_e x - P_g S x||,
    (P,) mm. syms = (R (S,3,3), t (S,3) mm) from symmetry_transformations; None = identity."""
    pts = _points(pts)
    R_e, t_e, R_g, t_g = _pairs(R_e, t_e, R_g, t_g)
    return _per_symmetry_max(pts, R_e, t_e, R_g, t_g, syms, None, chunk_entries).min(axis=1)


def mspd(pts, R_e, t_e, R_g, t_g, K, syms=None, *, chunk_entries: int = _MAX_ENTRIES) -> np.ndarray:
    """MSPD (BOP19): min over symmetries of max over model points of the distance between the
    projections (px) of P_e x and P_g S x with intrinsics K (3, 3) or one per pose (P, 3, 3);
    (P,) px, before BOP's 640 / image-width scaling."""
    pts = _points(pts)
    R_e, t_e, R_g, t_g = _pairs(R_e, t_e, R_g, t_g)
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (R_e.shape[0], 3, 3))
    if K.shape != (R_e.shape[0], 3, 3):
        raise MetricsError(f"mspd: expected K (3, 3) or ({R_e.shape[0]}, 3, 3), got {K.shape}")
    return _per_symmetry_max(pts, R_e, t_e, R_g, t_g, syms, K, chunk_entries).min(axis=1)


def rotation_error_deg(R_e, R_g) -> np.ndarray:
    """Angle of R_e R_g^-1 in degrees, (P,): bop_toolkit's `re` (inverse, not transpose, so
    a slightly non-orthonormal GT gives the same number as there)."""
    R_e = np.asarray(R_e, dtype=np.float64).reshape(-1, 3, 3)
    R_g = np.asarray(R_g, dtype=np.float64).reshape(-1, 3, 3)
    if R_e.shape != R_g.shape:
        raise MetricsError(f"rotation_error_deg: {R_e.shape} vs {R_g.shape} rotations")
    cos = 0.5 * (np.trace(R_e @ np.linalg.inv(R_g), axis1=1, axis2=2) - 1.0)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def symmetric_rotation_error_deg(R_e, R_g, model_info: ModelInfo, max_sym_disc_step: float = 0.01) -> np.ndarray:
    """The rotation error up to the object's symmetries, (P,) degrees: the smallest angle of
    R_e (R_g R_s)^-1 over its symmetry transformations R_s (symmetry_transformations; the
    identity alone for an object without symmetries, giving rotation_error_deg). A 2-fold
    object estimated half a turn off in its symmetry is 0 degrees off, as its MSSD counts it."""
    R_s, _ = symmetry_transformations(model_info, max_sym_disc_step)
    if len(R_s) == 1:
        return rotation_error_deg(R_e, R_g)
    R_e = np.asarray(R_e, dtype=np.float64).reshape(-1, 3, 3)
    R_g = np.asarray(R_g, dtype=np.float64).reshape(-1, 3, 3)
    if R_e.shape != R_g.shape:
        raise MetricsError(f"symmetric_rotation_error_deg: {R_e.shape} vs {R_g.shape} rotations")
    # trace(R_e (R_g R_s)^-1) = trace(R_s^T R_g^-1 R_e) = sum_ij R_s[i, j] (R_g^-1 R_e)[i, j]
    M = np.linalg.inv(R_g) @ R_e
    cos = 0.5 * (np.einsum("sij,nij->ns", R_s, M).max(axis=1) - 1.0)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def translation_error_mm(t_e, t_g) -> np.ndarray:
    """||t_g - t_e|| in mm, (P,): bop_toolkit's `te`."""
    t_e = np.asarray(t_e, dtype=np.float64).reshape(-1, 3)
    t_g = np.asarray(t_g, dtype=np.float64).reshape(-1, 3)
    if t_e.shape != t_g.shape:
        raise MetricsError(f"translation_error_mm: {t_e.shape} vs {t_g.shape} translations")
    return np.linalg.norm(t_g - t_e, axis=1)


def _rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    # bop_toolkit transform.rotation_matrix: Rodrigues about the normalised axis.
    d = axis / math.sqrt(float(np.dot(axis, axis)))
    sina, cosa = math.sin(angle), math.cos(angle)
    R = np.diag([cosa, cosa, cosa])
    R += np.outer(d, d) * (1.0 - cosa)
    d = d * sina
    R += np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    return R


def symmetry_transformations(model_info: ModelInfo, max_sym_disc_step: float = 0.01):
    """bop_toolkit's misc.get_symmetry_transformations, as arrays (R (S,3,3), t (S,3) mm).

    The identity, then each discrete 4x4 of models_info; each continuous symmetry
    {axis, offset} becomes n = ceil(pi / max_sym_disc_step) rotations by i 2 pi / n about the
    axis with t = -R offset + offset; the result is every continuous one composed with every
    discrete one (R = R_c R_d, t = R_c t_d + t_c), in bop_toolkit's order.
    """
    disc_R = [np.eye(3)] + [np.asarray(m, np.float64)[:3, :3] for m in model_info.symmetries_discrete]
    disc_t = [np.zeros(3)] + [np.asarray(m, np.float64)[:3, 3] for m in model_info.symmetries_discrete]
    cont_R, cont_t = [], []
    for axis, offset in model_info.symmetries_continuous:
        axis, offset = np.asarray(axis, np.float64), np.asarray(offset, np.float64)
        steps = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / steps
        for i in range(steps):
            R = _rotation_about(axis, i * step)
            cont_R.append(R)
            cont_t.append(-R.dot(offset) + offset)
    if not cont_R:
        return np.stack(disc_R), np.stack(disc_t)
    Rs, ts = [], []
    for R_d, t_d in zip(disc_R, disc_t):
        for R_c, t_c in zip(cont_R, cont_t):
            Rs.append(R_c.dot(R_d))
            ts.append(R_c.dot(t_d) + t_c)
    return np.stack(Rs), np.stack(ts)


def is_symmetric(model_info: ModelInfo) -> bool:
    """Whether models_info lists any symmetry (such objects use ADD-S in the LineMod protocol)."""
    return len(model_info.symmetries_discrete) > 0 or len(model_info.symmetries_continuous) > 0


def recall_at(errors, thresholds) -> np.ndarray:
    """Fraction of errors strictly below each threshold (BOP and LineMod use `<`), (T,)."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    thresholds = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    if errors.size == 0:
        return np.zeros(thresholds.shape)
    return np.mean(errors[None, :] < thresholds[:, None], axis=1)


@dataclass(frozen=True)
class LinemodReport:
    """LineMod protocol result: per object (accuracy %, instances, metric name), and the mean
    accuracy over objects, AP(ADD(S)) in %."""

    accuracy: dict  # obj_id -> % of instances with ADD(S) < threshold x diameter
    counts: dict  # obj_id -> number of test instances
    metric: dict  # obj_id -> "ADD" or "ADD-S"
    mean: float  # mean of accuracy over objects, %
    threshold: float  # fraction of the diameter

    def table(self, names: Mapping[int, str] | None = None, title: str = "AP(ADD(S))") -> str:
        """A markdown table like the paper's Tables 10 and 13: one row per object, then the mean."""
        names = LINEMOD_NAMES if names is None else names
        lines = [f"| object | metric | instances | {title} (%) |", "|---|---|---:|---:|"]
        for obj_id in sorted(self.accuracy):
            name = names.get(obj_id, f"obj {obj_id}")
            lines.append(
                f"| {name} ({obj_id}) | {self.metric[obj_id]} | {self.counts[obj_id]} | {self.accuracy[obj_id]:.2f} |"
            )
        lines.append(f"| **mean** | | {sum(self.counts.values())} | **{self.mean:.2f}** |")
        return "\n".join(lines)


def evaluate_linemod(
    models_info: Mapping[int, ModelInfo],
    model_points: Mapping[int, np.ndarray],
    obj_ids: Sequence[int],
    R_est,
    t_est,
    R_gt,
    t_gt,
    *,
    symmetric_obj_ids: Sequence[int] | None = None,
    threshold: float = 0.1,
) -> LinemodReport:
    """The LineMod protocol (as the reference's evaluate.py): per instance ADD, or ADD-S for a
    symmetric object (default: any symmetry in models_info; LineMod: eggbox 10, glue 11), is
    correct when < threshold x diameter; accuracy per object; AP(ADD(S)) = their mean.

    obj_ids (P,) names each instance's object; poses (P, 3, 3) and (P, 3) mm; model_points
    from models_eval.
    """
    obj_ids = np.asarray(obj_ids, dtype=np.int64).reshape(-1)
    R_est, t_est, R_gt, t_gt = _pairs(R_est, t_est, R_gt, t_gt)
    if obj_ids.shape[0] != R_est.shape[0]:
        raise MetricsError(f"evaluate_linemod: {obj_ids.shape[0]} obj_ids for {R_est.shape[0]} poses")
    if obj_ids.size == 0:
        raise MetricsError("evaluate_linemod: no poses to evaluate")
    accuracy, counts, metric = {}, {}, {}
    for obj_id in np.unique(obj_ids).tolist():
        if obj_id not in models_info or obj_id not in model_points:
            raise MetricsError(f"evaluate_linemod: obj_id {obj_id} has no models_info entry or model points")
        rows = obj_ids == obj_id
        symmetric = (
            (obj_id in symmetric_obj_ids) if symmetric_obj_ids is not None else is_symmetric(models_info[obj_id])
        )
        error = (adds if symmetric else add)(model_points[obj_id], R_est[rows], t_est[rows], R_gt[rows], t_gt[rows])
        accuracy[obj_id] = 100.0 * float(np.mean(error < threshold * models_info[obj_id].diameter))
        counts[obj_id] = int(rows.sum())
        metric[obj_id] = "ADD-S" if symmetric else "ADD"
    return LinemodReport(
        accuracy=accuracy,
        counts=counts,
        metric=metric,
        mean=float(np.mean(list(accuracy.values()))),
        threshold=threshold,
    )
