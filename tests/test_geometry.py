"""Geometry: 6D <-> R property tests, Eq. 5-6 round trip, projection worked by hand, camera ratio."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cvmljax.core import geometry

finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)


def quaternion_to_matrix(q):
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4))
def test_6d_of_any_rotation_maps_back_to_it(q):
    assume(np.linalg.norm(q) > 1e-2)
    R = quaternion_to_matrix(q)
    x6 = geometry.matrix_to_rot6d(R)
    np.testing.assert_allclose(x6, np.concatenate([R[0], R[1]]))
    np.testing.assert_allclose(np.asarray(geometry.rot6d_to_matrix(jnp.asarray(x6))), R, atol=1e-5)


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=6, max_size=6))
def test_gram_schmidt_is_orthonormal_with_det_plus_one(x):
    a1, a2 = np.array(x[:3]), np.array(x[3:])
    n1, n2 = np.linalg.norm(a1), np.linalg.norm(a2)
    # Non-degenerate: both rows of usable length and not (nearly) parallel.
    assume(n1 > 1e-1 and n2 > 1e-1)
    sin_angle = np.linalg.norm(np.cross(a1, a2)) / (n1 * n2)
    assume(sin_angle > 1e-2)
    R = np.asarray(geometry.rot6d_to_matrix(jnp.asarray(x, dtype=jnp.float32)), dtype=np.float64)
    # One float32 Gram-Schmidt step leaves b1 . b2 ~ eps / sin(angle between a1 and a2): CI found
    # 1.3e-5 at sin = 0.015, so the tolerance follows the conditioning instead of a flat 1e-5.
    tol = 1e-5 + 2e-6 / sin_angle
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=tol)
    assert abs(np.linalg.det(R) - 1.0) < tol
    # The first row keeps a1's direction; the second stays in the plane of a1 and a2.
    np.testing.assert_allclose(R[0], a1 / n1, atol=1e-5)
    assert abs(np.dot(R[1], np.cross(a1, a2))) < 1e-4 * n1 * n2


def test_rot6d_to_matrix_is_batched_jittable_and_follows_the_rows_convention():
    # A worked example: rows a1 = (2, 0, 0), a2 = (1, 3, 0) -> b1 = x, b2 = y, b3 = z.
    x = jnp.array([[2.0, 0.0, 0.0, 1.0, 3.0, 0.0], [0.0, 0.0, 5.0, 1.0, 0.0, 1.0]])
    R = jax.jit(geometry.rot6d_to_matrix)(x)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-6)
    # Rows (0,0,1), (1,0,0), their cross product (0,1,0): a rotation, not its transpose.
    np.testing.assert_allclose(R[1], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-6)
    assert R.shape == (2, 3, 3)


def test_rot6d_gradient_is_finite_for_a_zero_input():
    grad = jax.grad(lambda v: jnp.sum(geometry.rot6d_to_matrix(v)))(jnp.zeros(6))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_matrix_to_rot6d_rejects_wrong_shapes():
    with pytest.raises(geometry.GeometryError, match="3x3"):
        geometry.matrix_to_rot6d(np.zeros((3, 4)))


K_LMO = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


@settings(max_examples=100, deadline=None)
@given(st.floats(-300, 300), st.floats(-300, 300), st.floats(100, 3000))
def test_translation_centre_depth_round_trip(t_x, t_y, t_z):
    t = np.array([t_x, t_y, t_z])
    centre = geometry.centre_from_translation(t, K_LMO)
    back = geometry.translation_from_centre_depth(centre, np.float64(t_z), K_LMO)
    np.testing.assert_allclose(back, t, rtol=1e-9, atol=1e-9)


def test_centre_is_the_projected_model_origin_batched():
    rng = np.random.default_rng(0)
    t = np.column_stack([rng.uniform(-100, 100, 20), rng.uniform(-100, 100, 20), rng.uniform(300, 1500, 20)])
    R = np.stack([quaternion_to_matrix(q) for q in rng.normal(size=(20, 4))])
    origin = geometry.project_points(np.zeros((1, 3)), R, t, K_LMO)[:, 0]
    np.testing.assert_allclose(geometry.centre_from_translation(t, K_LMO), origin, rtol=1e-12)
    # Per-row cameras broadcast too.
    K_rows = np.broadcast_to(K_LMO, (20, 3, 3))
    back = geometry.translation_from_centre_depth(origin, t[:, 2], K_rows)
    np.testing.assert_allclose(back, t, rtol=1e-9)


def test_projection_against_a_hand_worked_example():
    K = np.array([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
    pts = np.array([[0.0, 0.0, 0.0], [100.0, 50.0, 0.0]])
    t = np.array([0.0, 0.0, 1000.0])
    # u = 500 * 100 / 1000 + 320 = 370, v = 400 * 50 / 1000 + 240 = 260.
    np.testing.assert_allclose(geometry.project_points(pts, np.eye(3), t, K), [[320, 240], [370, 260]])
    # 90 degrees about z: (100, 50, 0) -> (-50, 100, 0) -> u = 295, v = 280.
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    both = geometry.project_points(pts, np.stack([np.eye(3), Rz]), np.stack([t, t]), K)
    assert both.shape == (2, 2, 2)
    np.testing.assert_allclose(both[1], [[320, 240], [295, 280]])


def test_projection_rejects_points_behind_the_camera_and_bad_shapes():
    with pytest.raises(geometry.GeometryError, match="behind the camera"):
        geometry.project_points(np.zeros((1, 3)), np.eye(3), np.array([0.0, 0.0, -5.0]), K_LMO)
    with pytest.raises(geometry.GeometryError, match="Nx3"):
        geometry.project_points(np.zeros((4, 2)), np.eye(3), np.array([0.0, 0.0, 5.0]), K_LMO)
    with pytest.raises(geometry.GeometryError, match="t_z"):
        geometry.centre_from_translation(np.array([0.0, 0.0, 0.0]), K_LMO)
    with pytest.raises(geometry.GeometryError, match="does not match"):
        geometry.translation_from_centre_depth(np.zeros((3, 2)), np.ones(2), K_LMO)


def test_depth_camera_ratio():
    K_train = np.array([[6.0, 0.0, 1.0], [0.0, 8.0, 1.0], [0.0, 0.0, 1.0]])
    K_test = np.array([[3.0, 0.0, 1.0], [0.0, 4.0, 1.0], [0.0, 0.0, 1.0]])
    assert geometry.depth_camera_ratio(K_test, K_train) == pytest.approx(0.5)
    np.testing.assert_allclose(geometry.depth_camera_ratio(np.stack([K_test, K_train]), K_train), [0.5, 1.0])


def test_camera_ratio_keeps_the_image_of_an_object_when_depth_is_scaled():
    # An object seen at depth z by the training camera looks the same to a camera with focal
    # lengths scaled by r when placed at depth r z: the reason for the test-time correction.
    rng = np.random.default_rng(1)
    pts = rng.uniform(-40, 40, size=(50, 3))
    K_train = np.array([[572.0, 0.0, 320.0], [0.0, 573.0, 240.0], [0.0, 0.0, 1.0]])
    K_test = K_train.copy()
    K_test[0, 0] *= 1.3
    K_test[1, 1] *= 1.3
    ratio = geometry.depth_camera_ratio(K_test, K_train)
    t = np.array([20.0, -10.0, 800.0])
    seen_train = geometry.project_points(pts, np.eye(3), t, K_train)
    t_test = geometry.translation_from_centre_depth(geometry.centre_from_translation(t, K_train), t[2] * ratio, K_test)
    seen_test = geometry.project_points(pts, np.eye(3), t_test, K_test)
    # Same centre and (for an object small against its depth) nearly the same extent.
    np.testing.assert_allclose(
        geometry.centre_from_translation(t_test, K_test), geometry.centre_from_translation(t, K_train)
    )
    np.testing.assert_allclose(seen_test, seen_train, atol=1.5)


def test_box_corners():
    corners = geometry.box_corners([-1.0, -2.0, -3.0], [2.0, 4.0, 6.0])
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(corners.min(0), [-1, -2, -3])
    np.testing.assert_allclose(corners.max(0), [1, 2, 3])
    assert len({tuple(c) for c in corners}) == 8
    with pytest.raises(geometry.GeometryError):
        geometry.box_corners([0.0, 0.0], [1.0, 1.0, 1.0])
