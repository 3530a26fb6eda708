"""studies/seed_ensemble.py's combination of several runs' poses (the whole benchmark needs two
pose runs; the scoring is cvmljax.run.evaluate's, tested on its own)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cvmljax.bopkit import bop
from cvmljax.core import geometry
from cvmljax.pose import readout

_PATH = Path(__file__).resolve().parents[1] / "studies" / "seed_ensemble.py"
_spec = importlib.util.spec_from_file_location("seed_ensemble", _PATH)
ensemble = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ensemble)

K = np.array([[570.0, 0.0, 320.0], [0.0, 572.0, 240.0], [0.0, 0.0, 1.0]])
# A 180-degree turn about the model's z axis, as the eggbox and the glue have.
TURN_Z = np.diag([-1.0, -1.0, 1.0, 1.0])[None]


def _info(symmetric: bool) -> bop.ModelInfo:
    return bop.ModelInfo(
        obj_id=1,
        diameter=100.0,
        min_xyz=np.full(3, -50.0),
        size_xyz=np.full(3, 100.0),
        symmetries_discrete=TURN_Z if symmetric else np.zeros((0, 4, 4)),
    )


def _poses(R, t) -> readout.SplitPoses:
    n = len(t)
    meta = {
        "K": np.repeat(K[None], n, 0),
        "scene_id": np.zeros(n, int),
        "im_id": np.arange(n),
        "inst_idx": np.zeros(n, int),
    }
    return readout.SplitPoses(obj_id=1, split="s", R={"cvml": R, "codebook": R[::-1].copy()}, t=t, meta=meta, info={})


def _translations(n, seed):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-80, 80, (n, 2)), rng.uniform(600, 1200, n)])


def test_a_run_combined_with_itself_is_itself():
    R, t = Rotation.random(6, random_state=0).as_matrix(), _translations(6, 1)
    p = _poses(R, t)
    for symmetric in (False, True):
        both = ensemble.combine([p, p], _info(symmetric))
        np.testing.assert_allclose(both.t, t, atol=1e-9)
        for r in ("cvml", "codebook"):
            np.testing.assert_allclose(both.R[r], p.R[r], atol=1e-9)


def test_rotations_average_to_the_middle_and_translation_by_centre_and_depth():
    axis = Rotation.random(4, random_state=2)
    tilt = Rotation.from_rotvec(np.tile([[0.0, 0.2, 0.0]], (4, 1)))
    R_a, R_b = (axis * tilt).as_matrix(), (axis * tilt.inv()).as_matrix()
    t_a, t_b = _translations(4, 3), _translations(4, 4)
    both = ensemble.combine([_poses(R_a, t_a), _poses(R_b, t_b)], _info(False))
    np.testing.assert_allclose(both.R["cvml"], axis.as_matrix(), atol=1e-9)  # half-way between +-0.2 rad
    np.testing.assert_allclose(both.t[:, 2], (t_a[:, 2] + t_b[:, 2]) / 2)
    centres = (geometry.centre_from_translation(t_a, K) + geometry.centre_from_translation(t_b, K)) / 2
    np.testing.assert_allclose(geometry.centre_from_translation(both.t, K), centres, atol=1e-9)
    # translation only: the first run's rotations stay
    only_t = ensemble.combine([_poses(R_a, t_a), _poses(R_b, t_b)], _info(False), rotations=False)
    np.testing.assert_array_equal(only_t.R["cvml"], R_a)
    np.testing.assert_allclose(only_t.t, both.t)


def test_symmetric_equivalents_are_aligned_before_averaging():
    R = Rotation.random(5, random_state=5).as_matrix()
    turned = R @ TURN_Z[0, :3, :3]  # the same pose of a symmetric object, the other way round
    t = _translations(5, 6)
    aligned = ensemble.align_to_symmetry(R, turned, np.stack([np.eye(3), TURN_Z[0, :3, :3]]))
    np.testing.assert_allclose(aligned, R, atol=1e-9)
    both = ensemble.combine([_poses(R, t), _poses(turned, t)], _info(True))
    np.testing.assert_allclose(both.R["cvml"], R, atol=1e-9)
    # without the symmetry, the same two rotations 180 degrees apart would not average to either
    plain = ensemble.combine([_poses(R, t), _poses(turned, t)], _info(False))
    assert np.abs(plain.R["cvml"] - R).max() > 0.5
