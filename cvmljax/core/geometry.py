"""Pose geometry: the 6D rotation representation, projection, Eq. 5-6 and the camera ratio.

Conventions (docs/method.md, Data and crops; Heads and KNN): BOP / OpenCV camera frames (x right, y down, z forward),
`cam_R_m2c` (3, 3) and `cam_t_m2c` (3,) in mm map model points into the camera frame,
K is the 3x3 pinhole intrinsics (fx, fy, cx, cy in pixels, zero skew as in every BOP dataset).

The 6D representation (Zhou et al. 2019, as PyTorch3D's `matrix_to_rotation_6d`) is the first
two ROWS of R. Everything here is NumPy in and out except `rot6d_to_matrix`, which is
jax.numpy so it can sit inside a jitted loss; `matrix_to_rot6d` is plain slicing and works on
either kind of array.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


class GeometryError(ValueError):
    """Bad geometric input (wrong shape, a point behind the camera, ...), in one line."""


# torch.nn.functional.normalize's eps: keeps a zero row finite (and its gradient defined).
_NORMALIZE_EPS = 1e-12


def _normalize(v: jnp.ndarray) -> jnp.ndarray:
    # sqrt of the clamped square sum, not max(norm, eps): the norm's own gradient is NaN at 0.
    norm = jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=-1, keepdims=True), _NORMALIZE_EPS**2))
    return v / norm


def rot6d_to_matrix(x_6: jnp.ndarray) -> jnp.ndarray:
    """Gram-Schmidt of the 6D representation (...x6) into rotation matrices (...x3x3).

    a1 = x[..., :3], a2 = x[..., 3:]; b1 = N(a1), b2 = N(a2 - (b1 . a2) b1), b3 = b1 x b2;
    R has ROWS (b1, b2, b3), so det R = +1 for every non-degenerate input. Jittable, jax.numpy.
    """
    x_6 = jnp.asarray(x_6)
    a1, a2 = x_6[..., :3], x_6[..., 3:6]
    b1 = _normalize(a1)
    b2 = _normalize(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-2)


def matrix_to_rot6d(R_3x3):
    """The first two rows of R (...x3x3), flattened to ...x6 (works on NumPy and JAX arrays)."""
    if R_3x3.shape[-2:] != (3, 3):
        raise GeometryError(f"matrix_to_rot6d: expected ...x3x3 rotations, got shape {R_3x3.shape}")
    return R_3x3[..., :2, :].reshape(*R_3x3.shape[:-2], 6)


def _check_K(K, name: str = "K") -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape[-2:] != (3, 3):
        raise GeometryError(f"{name}: expected 3x3 intrinsics (or ...x3x3), got shape {K.shape}")
    return K


def project_points(pts_Nx3, R_3x3, t_3, K_3x3) -> np.ndarray:
    """Pinhole projection of model points (mm) under a pose into pixels.

    pts_Nx3 with R (3, 3), t (3,) -> (N, 2) px; with R (P, 3, 3), t (P, 3) -> (P, N, 2) px.
    Raises GeometryError for a point at or behind the camera (z <= 0), which has no image.
    """
    pts = np.asarray(pts_Nx3, dtype=np.float64)
    R = np.asarray(R_3x3, dtype=np.float64)
    t = np.asarray(t_3, dtype=np.float64)
    K = _check_K(K_3x3, "project_points K")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GeometryError(f"project_points: expected points Nx3, got shape {pts.shape}")
    if R.shape[-2:] != (3, 3) or t.shape != R.shape[:-1] or R.ndim not in (2, 3):
        raise GeometryError(
            f"project_points: expected R 3x3 with t 3 or R Px3x3 with t Px3, got {R.shape} and {t.shape}"
        )
    if K.shape != (3, 3):
        raise GeometryError(f"project_points: expected one 3x3 K, got shape {K.shape}")
    cam = np.einsum("...ij,nj->...ni", R, pts) + t[..., None, :]
    z = cam[..., 2]
    if np.any(z <= 0):
        raise GeometryError(f"project_points: {int(np.sum(z <= 0))} point(s) at or behind the camera (z <= 0 mm)")
    uvw = cam @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


def centre_from_translation(t_3, K) -> np.ndarray:
    """The object's projected 2D centre (...x2 px) from cam_t_m2c (...x3 mm): the heads' target.

    x_c = fx t_x / t_z + cx, y_c = fy t_y / t_z + cy (docs/method.md, Heads and KNN). K is 3x3 or ...x3x3.
    """
    t = np.asarray(t_3, dtype=np.float64)
    K = _check_K(K, "centre_from_translation K")
    if t.shape == (3,) and K.shape == (3, 3):
        # One pose in plain floats, the same arithmetic (the refinement's search asks thousands of times).
        t_x, t_y, t_z = t.tolist()
        if t_z <= 0:
            raise GeometryError("centre_from_translation: t_z <= 0 mm (object at or behind the camera)")
        fx, cx, fy, cy = K.item(0, 0), K.item(0, 2), K.item(1, 1), K.item(1, 2)
        return np.array([fx * t_x / t_z + cx, fy * t_y / t_z + cy])
    if t.shape[-1:] != (3,):
        raise GeometryError(f"centre_from_translation: expected translations ...x3, got shape {t.shape}")
    if np.any(t[..., 2] <= 0):
        raise GeometryError("centre_from_translation: t_z <= 0 mm (object at or behind the camera)")
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    x_c = fx * t[..., 0] / t[..., 2] + cx
    y_c = fy * t[..., 1] / t[..., 2] + cy
    return np.stack([x_c, y_c], axis=-1)


def translation_from_centre_depth(c_2, t_z, K) -> np.ndarray:
    """cam_t_m2c (...x3 mm) from the 2D centre (...x2 px) and depth t_z (... mm), Eq. 5-6.

    t_x = (x_c - cx) t_z / fx, t_y = (y_c - cy) t_z / fy with the (test) camera K (3x3 or ...x3x3).
    """
    c = np.asarray(c_2, dtype=np.float64)
    t_z = np.asarray(t_z, dtype=np.float64)
    K = _check_K(K, "translation_from_centre_depth K")
    if c.shape == (2,) and t_z.shape == () and K.shape == (3, 3):
        # One pose in plain floats, the same arithmetic (as centre_from_translation).
        (x_c, y_c), z = c.tolist(), t_z.item()
        fx, cx, fy, cy = K.item(0, 0), K.item(0, 2), K.item(1, 1), K.item(1, 2)
        return np.array([(x_c - cx) * z / fx, (y_c - cy) * z / fy, z])
    if c.shape[-1:] != (2,):
        raise GeometryError(f"translation_from_centre_depth: expected centres ...x2, got shape {c.shape}")
    if t_z.shape != c.shape[:-1]:
        raise GeometryError(
            f"translation_from_centre_depth: t_z shape {t_z.shape} does not match centres {c.shape[:-1]}"
        )
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    t_x = (c[..., 0] - cx) * t_z / fx
    t_y = (c[..., 1] - cy) * t_z / fy
    return np.stack([t_x, t_y, np.broadcast_to(t_z, t_x.shape)], axis=-1)


def depth_camera_ratio(K_test, K_train) -> np.ndarray:
    """sqrt(fx^2 + fy^2) of the test camera over that of the training camera (docs/method.md, Heads and KNN).

    The KNN depth learnt with the training camera is multiplied by this for a test camera.
    K_test may be ...x3x3 (one ratio per camera); K_train is one 3x3.
    """
    K_test = _check_K(K_test, "depth_camera_ratio K_test")
    K_train = _check_K(K_train, "depth_camera_ratio K_train")
    if K_train.shape != (3, 3):
        raise GeometryError(f"depth_camera_ratio: expected one 3x3 K_train, got shape {K_train.shape}")
    f_test = np.hypot(K_test[..., 0, 0], K_test[..., 1, 1])
    f_train = np.hypot(K_train[0, 0], K_train[1, 1])
    if f_train <= 0:
        raise GeometryError("depth_camera_ratio: K_train has zero focal lengths")
    return f_test / f_train


# Corners i and i | (1 << k) of box_corners differ along axis k only: the box's 12 edges.
BOX_EDGES = tuple((i, i | (1 << k)) for k in range(3) for i in range(8) if not i & (1 << k))


def box_corners(min_xyz, size_xyz) -> np.ndarray:
    """The 8 corners (8x3 mm) of the model's axis-aligned box (models_info min_xyz, size_xyz).

    Corner i takes min + size along axis k where bit k of i is set (x fastest).
    """
    lo = np.asarray(min_xyz, dtype=np.float64)
    size = np.asarray(size_xyz, dtype=np.float64)
    if lo.shape != (3,) or size.shape != (3,):
        raise GeometryError(f"box_corners: expected min_xyz and size_xyz of shape (3,), got {lo.shape}, {size.shape}")
    bits = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1
    return lo[None, :] + bits * size[None, :]
