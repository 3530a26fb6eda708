"""Pose errors: worked examples, symmetries, and the vectorised code against per-pose loops
written the way bop_toolkit's pose_error.py computes them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from cvmljax.bopkit import metrics
from cvmljax.bopkit.bop import ModelInfo

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def _info(obj_id=1, diameter=100.0, discrete=(), continuous=()):
    return ModelInfo(
        obj_id=obj_id,
        diameter=diameter,
        min_xyz=np.full(3, -50.0),
        size_xyz=np.full(3, 100.0),
        symmetries_discrete=np.asarray(discrete, np.float64).reshape(-1, 4, 4),
        symmetries_continuous=tuple(continuous),
    )


def _rot_z(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def _poses(rng, p):
    R = Rotation.random(p, random_state=int(rng.integers(1 << 31))).as_matrix()
    t = np.stack([rng.uniform(-100, 100, p), rng.uniform(-100, 100, p), rng.uniform(600, 1200, p)], 1)
    return R, t


# Per-pose references in bop_toolkit's formulation (transform, then project with P = K [R|t]).
def _transform(pts, R, t):
    return (R.dot(pts.T) + t.reshape(3, 1)).T


def _project(pts, K, R, t):
    P = K.dot(np.hstack((R, t.reshape(3, 1))))
    im = P.dot(np.hstack((pts, np.ones((len(pts), 1)))).T)
    im /= im[2, :]
    return im[:2, :].T


def _ref_mssd(R_e, t_e, R_g, t_g, pts, syms):
    est = _transform(pts, R_e, t_e)
    return min(np.linalg.norm(est - _transform(pts, R_g.dot(R), R_g.dot(t) + t_g), axis=1).max() for R, t in zip(*syms))


def _ref_mspd(R_e, t_e, R_g, t_g, K, pts, syms):
    est = _project(pts, K, R_e, t_e)
    return min(
        np.linalg.norm(est - _project(pts, K, R_g.dot(R), R_g.dot(t) + t_g), axis=1).max() for R, t in zip(*syms)
    )


def _ref_adi(R_e, t_e, R_g, t_g, pts):
    est, gt = _transform(pts, R_e, t_e), _transform(pts, R_g, t_g)
    return np.sqrt(((gt[:, None] - est[None]) ** 2).sum(-1)).min(axis=1).mean()


def _half_turn_symmetric_points(rng, n=300):
    """Points closed under a half turn about the z axis through (10, 0, 0) mm, and that 4x4."""
    half = rng.uniform(-40, 40, size=(n, 3))
    R = _rot_z(180.0)
    offset = np.array([10.0, 0.0, 0.0])
    t = -R @ offset + offset
    pts = np.concatenate([half, half @ R.T + t])
    sym = np.eye(4)
    sym[:3, :3], sym[:3, 3] = R, t
    return pts, sym


def test_identity_pose_gives_zero_everywhere():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, size=(200, 3))
    R, t = _poses(rng, 4)
    assert np.all(metrics.add(pts, R, t, R, t) == 0.0)
    assert np.all(metrics.adds(pts, R, t, R, t) < 1e-9)
    assert np.all(metrics.mssd(pts, R, t, R, t) < 1e-9)
    assert np.all(metrics.mspd(pts, R, t, R, t, K) < 1e-9)
    assert np.all(metrics.rotation_error_deg(R, R) < 1e-5)
    assert np.all(metrics.translation_error_mm(t, t) == 0.0)


def test_translation_offset_is_the_add_and_mssd():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-50, 50, size=(200, 3))
    R, t = _poses(rng, 3)
    offset = np.array([3.0, -4.0, 12.0])  # 13 mm
    np.testing.assert_allclose(metrics.add(pts, R, t + offset, R, t), 13.0, rtol=1e-12)
    np.testing.assert_allclose(metrics.mssd(pts, R, t + offset, R, t), 13.0, rtol=1e-12)
    np.testing.assert_allclose(metrics.translation_error_mm(t + offset, t), 13.0, rtol=1e-12)
    assert np.all(metrics.adds(pts, R, t + offset, R, t) <= 13.0 + 1e-9)


def test_rotation_error_of_a_known_angle():
    rng = np.random.default_rng(2)
    R, _ = _poses(rng, 5)
    R_e = R @ _rot_z(30.0)
    np.testing.assert_allclose(metrics.rotation_error_deg(R_e, R), 30.0, rtol=1e-9)
    # arccos is ill-conditioned at -1: 1e-16 in the trace is ~1e-6 deg there.
    np.testing.assert_allclose(metrics.rotation_error_deg(R @ _rot_z(180.0), R), 180.0, atol=1e-5)


def test_mspd_of_a_known_pixel_shift():
    # A planar object facing the camera at 1000 mm: every point moves by fx * dx / 1000 px.
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-50, 50, size=(100, 2)), np.zeros((100, 1))], 1)
    R, t = np.eye(3)[None], np.array([[20.0, -10.0, 1000.0]])
    shifted = t + np.array([[5.0, 0.0, 0.0]])
    np.testing.assert_allclose(metrics.mspd(pts, R, shifted, R, t, K), K[0, 0] * 5.0 / 1000.0, rtol=1e-10)


def test_symmetric_object_rotated_by_its_symmetry_is_error_free():
    rng = np.random.default_rng(4)
    pts, sym = _half_turn_symmetric_points(rng)
    syms = metrics.symmetry_transformations(_info(discrete=[sym]))
    assert syms[0].shape == (2, 3, 3)
    R, t = _poses(rng, 3)
    R_e = R @ sym[:3, :3]
    t_e = R @ sym[:3, 3] + t
    assert np.all(metrics.mssd(pts, R_e, t_e, R, t, syms) < 1e-9)
    assert np.all(metrics.mspd(pts, R_e, t_e, R, t, K, syms) < 1e-9)
    assert np.all(metrics.adds(pts, R_e, t_e, R, t) < 1e-9)
    assert np.all(metrics.add(pts, R_e, t_e, R, t) > 10.0)
    assert np.all(metrics.mssd(pts, R_e, t_e, R, t) > 10.0)  # without the symmetry


def test_continuous_symmetry_discretisation_as_bop_toolkit():
    axis, offset = np.array([0.0, 0.0, 2.0]), np.array([5.0, 0.0, 0.0])
    disc = np.eye(4)
    disc[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    R_s, t_s = metrics.symmetry_transformations(_info(discrete=[disc], continuous=[(axis, offset)]))
    n = math.ceil(math.pi / 0.01)
    assert n == 315 and R_s.shape == (2 * n, 3, 3) and t_s.shape == (2 * n, 3)
    # Order: for each discrete (identity first), every continuous step i * 2 pi / n.
    for j, (d_R, d_t) in enumerate([(np.eye(3), np.zeros(3)), (disc[:3, :3], disc[:3, 3])]):
        for i in (0, 1, 100, n - 1):
            R_c = _rot_z(np.degrees(i * 2 * np.pi / n))
            t_c = -R_c @ offset + offset
            np.testing.assert_allclose(R_s[j * n + i], R_c @ d_R, atol=1e-12)
            np.testing.assert_allclose(t_s[j * n + i], R_c @ d_t + t_c, atol=1e-12)
    # A cylinder about that axis turned by a grid angle has MSSD 0; any angle stays small.
    rng = np.random.default_rng(5)
    ang = rng.uniform(0, 2 * np.pi, 400)
    pts = np.stack([5 + 30 * np.cos(ang), 30 * np.sin(ang), rng.uniform(-20, 20, 400)], 1)
    R, t = _poses(rng, 2)
    for deg, bound in ((np.degrees(7 * 2 * np.pi / n), 1e-9), (33.3, 30 * 2 * np.pi / n)):
        R_e = R @ _rot_z(deg)
        t_e = R @ (-_rot_z(deg) @ offset + offset) + t
        assert np.all(metrics.mssd(pts, R_e, t_e, R, t, (R_s, t_s)) <= bound)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_pts=st.integers(1, 60), chunk=st.integers(1, 2000))
def test_vectorised_errors_equal_per_pose_loops(seed, n_pts, chunk):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-60, 60, size=(n_pts, 3))
    R_g, t_g = _poses(rng, 4)
    R_e, t_e = _poses(rng, 4)
    R_e[0], t_e[0] = R_g[0] @ _rot_z(2.0), t_g[0] + 1.0
    _, sym = _half_turn_symmetric_points(rng, 1)
    syms = metrics.symmetry_transformations(_info(discrete=[sym]))
    Ks = np.stack([K, K * [[0.5], [0.5], [1]], K, K])
    got_mssd = metrics.mssd(pts, R_e, t_e, R_g, t_g, syms, chunk_entries=chunk)
    got_mspd = metrics.mspd(pts, R_e, t_e, R_g, t_g, Ks, syms, chunk_entries=chunk)
    got_adds = metrics.adds(pts, R_e, t_e, R_g, t_g)
    for p in range(4):
        np.testing.assert_allclose(got_mssd[p], _ref_mssd(R_e[p], t_e[p], R_g[p], t_g[p], pts, syms), rtol=1e-10)
        np.testing.assert_allclose(got_mspd[p], _ref_mspd(R_e[p], t_e[p], R_g[p], t_g[p], Ks[p], pts, syms), rtol=1e-10)
        np.testing.assert_allclose(got_adds[p], _ref_adi(R_e[p], t_e[p], R_g[p], t_g[p], pts), rtol=1e-10, atol=1e-10)
        ref_add = np.linalg.norm(_transform(pts, R_e[p], t_e[p]) - _transform(pts, R_g[p], t_g[p]), axis=1).mean()
        np.testing.assert_allclose(metrics.add(pts, R_e, t_e, R_g, t_g)[p], ref_add, rtol=1e-10)


def test_recall_is_strictly_below_threshold():
    np.testing.assert_array_equal(metrics.recall_at([1.0, 2.0, 3.0, 4.0], [2.0, 4.5, 0.5]), [0.25, 1.0, 0.0])


def test_linemod_protocol_per_object_and_mean():
    rng = np.random.default_rng(6)
    pts_a = rng.uniform(-50, 50, size=(150, 3))
    pts_b, sym = _half_turn_symmetric_points(rng, 100)
    infos = {1: _info(1, 100.0), 10: _info(10, 120.0, discrete=[sym])}
    R, t = _poses(rng, 6)
    obj_ids = np.array([1, 1, 1, 1, 10, 10])
    R_e, t_e = R.copy(), t.copy()
    t_e[0] += [0, 0, 5.0]  # ADD 5 mm < 10 mm: correct
    t_e[1] += [0, 0, 15.0]  # 15 mm: wrong
    t_e[2] += [0, 0, 10.0]  # exactly 10 mm: wrong (strict <)
    R_e[4] = R[4] @ sym[:3, :3]  # eggbox-like: its symmetry, ADD-S 0: correct
    t_e[4] = R[4] @ sym[:3, 3] + t[4]
    t_e[5] += [50.0, 0, 0]  # far: wrong
    report = metrics.evaluate_linemod(infos, {1: pts_a, 10: pts_b}, obj_ids, R_e, t_e, R, t)
    assert report.accuracy == {1: 50.0, 10: 50.0}
    assert report.metric == {1: "ADD", 10: "ADD-S"} and report.counts == {1: 4, 10: 2}
    assert report.mean == 50.0
    table = report.table()
    assert "| ape (1) | ADD | 4 | 50.00 |" in table and "| eggbox (10) | ADD-S | 2 | 50.00 |" in table
    assert table.splitlines()[-1] == "| **mean** | | 6 | **50.00** |"
    forced = metrics.evaluate_linemod(infos, {1: pts_a, 10: pts_b}, obj_ids, R_e, t_e, R, t, symmetric_obj_ids=())
    assert forced.metric[10] == "ADD" and forced.accuracy[10] == 0.0


def test_bad_shapes_raise():
    pts = np.zeros((10, 3))
    with pytest.raises(metrics.MetricsError, match=r"expected R \(P, 3, 3\)"):
        metrics.add(pts, np.eye(3)[None], np.zeros((2, 3)), np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(metrics.MetricsError, match="model points"):
        metrics.mssd(np.zeros((10, 2)), np.eye(3), np.zeros(3), np.eye(3), np.zeros(3))
    with pytest.raises(metrics.MetricsError, match="K"):
        metrics.mspd(pts, np.eye(3), np.ones(3), np.eye(3), np.ones(3), np.eye(2))


def test_rotation_error_up_to_symmetry():
    """Half a turn about a 2-fold axis and any turn about a continuous axis are no error; an
    object without symmetries gets the plain angle; the rest is the smallest angle left."""
    box = np.array([-10.0, -10.0, -10.0]), np.array([20.0, 20.0, 20.0])
    flip_z = np.eye(4)
    flip_z[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    two_fold = ModelInfo(1, 30.0, *box, symmetries_discrete=flip_z[None])
    spinning = ModelInfo(2, 30.0, *box, symmetries_continuous=((np.array([0.0, 0.0, 1.0]), np.zeros(3)),))
    plain = ModelInfo(3, 30.0, *box)
    R_g = Rotation.from_euler("xyz", [20, -35, 60], degrees=True).as_matrix()[None]
    half_turn = R_g @ flip_z[:3, :3]
    assert metrics.symmetric_rotation_error_deg(half_turn, R_g, two_fold)[0] == pytest.approx(0.0, abs=1e-6)
    assert metrics.rotation_error_deg(half_turn, R_g)[0] == pytest.approx(180.0, abs=1e-6)
    off = R_g @ Rotation.from_euler("z", 170, degrees=True).as_matrix()
    assert metrics.symmetric_rotation_error_deg(off, R_g, two_fold)[0] == pytest.approx(10.0, abs=1e-6)
    spun = R_g @ Rotation.from_euler("z", 77, degrees=True).as_matrix()
    # the continuous symmetry in steps of 2 pi / ceil(pi / 0.01) = 1.14 deg
    assert metrics.symmetric_rotation_error_deg(spun, R_g, spinning)[0] < 0.6
    tilted = R_g @ Rotation.from_euler("x", 25, degrees=True).as_matrix()
    assert metrics.symmetric_rotation_error_deg(tilted, R_g, spinning)[0] == pytest.approx(25.0, abs=0.6)
    R_e = Rotation.random(5, random_state=1).as_matrix()
    R_gs = Rotation.random(5, random_state=2).as_matrix()
    np.testing.assert_array_equal(
        metrics.symmetric_rotation_error_deg(R_e, R_gs, plain), metrics.rotation_error_deg(R_e, R_gs)
    )
