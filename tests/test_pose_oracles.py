"""studies/pose_oracles.py's swaps: each oracle replaces exactly one part of the pose by the GT
(the whole benchmark needs a pose run; the scoring is cvmljax.bopkit.metrics', tested on its own)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

_PATH = Path(__file__).resolve().parents[1] / "studies" / "pose_oracles.py"
_spec = importlib.util.spec_from_file_location("pose_oracles", _PATH)
oracles = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(oracles)


def _unit(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_each_oracle_replaces_one_part():
    R_e, R_g = Rotation.random(5, random_state=0).as_matrix(), Rotation.random(5, random_state=1).as_matrix()
    rng = np.random.default_rng(2)
    t_e = np.column_stack([rng.uniform(-90, 90, (5, 2)), rng.uniform(600, 1200, 5)])
    t_g = np.column_stack([rng.uniform(-90, 90, (5, 2)), rng.uniform(600, 1200, 5)])
    same = oracles._swap("predicted", R_e, t_e, R_g, t_g)
    assert same[0] is R_e and same[1] is t_e
    R, t = oracles._swap("GT rotation", R_e, t_e, R_g, t_g)
    assert R is R_g and t is t_e
    R, t = oracles._swap("GT translation", R_e, t_e, R_g, t_g)
    assert R is R_e and t is t_g
    # GT depth: the predicted ray (so the predicted 2D centre), at the GT t_z.
    R, t = oracles._swap("GT depth", R_e, t_e, R_g, t_g)
    np.testing.assert_allclose(t[:, 2], t_g[:, 2])
    np.testing.assert_allclose(_unit(t), _unit(t_e))
    # GT centre: the GT ray, at the predicted t_z.
    R, t = oracles._swap("GT centre", R_e, t_e, R_g, t_g)
    np.testing.assert_allclose(t[:, 2], t_e[:, 2])
    np.testing.assert_allclose(_unit(t), _unit(t_g))
    assert R is R_e
    assert set(oracles.ORACLES) == {"predicted", "GT rotation", "GT translation", "GT depth", "GT centre"}
