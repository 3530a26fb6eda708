"""Which part of the pose decides AP(ADD(S))? Each part swapped for the ground truth, one at a time.

    .venv/bin/python studies/pose_oracles.py runs/lmo [--splits lmo_real,lmo_twin]

For every object of a pose run, the poses that `cvml evaluate` scores (RUN_DIR/obj_*/poses, the
run's heads; cvmljax.run.pipeline.predict_split) are scored as predicted and with one part replaced
by its ground truth: the rotation, the whole translation, the depth t_z alone (the predicted 2D
centre kept: t scaled along its ray), or the 2D centre alone (the predicted t_z kept). A part
whose oracle row is far above the predicted row is the one that binds. Nothing is refitted; the
ground truth is only read, never used by a read-out.

Prints, per split, AP(ADD(S)) (mean over objects, as the paper's Table 13) for CVML and the
codebook, and the median |t_z error| / t_z.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop, metrics
from cvmljax.run import pipeline, run_layout

ORACLES = ("predicted", "GT rotation", "GT translation", "GT depth", "GT centre")


def _swap(oracle: str, R_e, t_e, R_g, t_g):
    """(R, t) with one part of the estimate replaced by the ground truth."""
    if oracle == "GT rotation":
        return R_g, t_e
    if oracle == "GT translation":
        return R_e, t_g
    if oracle == "GT depth":  # the same ray through the predicted centre, at the GT depth
        return R_e, t_e * (t_g[:, 2] / t_e[:, 2])[:, None]
    if oracle == "GT centre":  # the GT ray, at the predicted depth
        return R_e, t_g * (t_e[:, 2] / t_g[:, 2])[:, None]
    return R_e, t_e


def split_oracles(run_dir: Path, split: str, objects) -> dict:
    """{oracle: {read-out: AP(ADD(S)) %}} and the median relative depth error of one split."""
    poses = [pipeline.predict_split(run_dir, o, split) for o in objects]
    info, points = bop.load_eval_models(poses[0].info["source_root"], objects)
    obj_ids = np.concatenate([np.full(len(p), p.obj_id) for p in poses])
    R_g = np.concatenate([p.meta["cam_R_m2c"] for p in poses])
    t_g = np.concatenate([p.meta["cam_t_m2c"] for p in poses])
    t_e = np.concatenate([p.t for p in poses])
    out = {"depth_error_relative_median": float(np.median(np.abs(t_e[:, 2] - t_g[:, 2]) / t_g[:, 2]))}
    for oracle in ORACLES:
        for readout in ("cvml", "codebook"):
            R_e = np.concatenate([p.R[readout] for p in poses])
            R, t = _swap(oracle, R_e, t_e, R_g, t_g)
            report = metrics.evaluate_linemod(info, points, obj_ids, R, t, R_g, t_g)
            out.setdefault(oracle, {})[readout] = report.mean
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--splits", default="lmo_real,lmo_twin")
    args = parser.parse_args(argv)
    objects = run_layout.run_objects(args.run_dir)
    for split in [s for s in args.splits.split(",") if s]:
        r = split_oracles(args.run_dir, split, objects)
        print(f"\n{split}: AP(ADD(S)) % with one part of the pose from the ground truth (cvml / codebook)")
        for oracle in ORACLES:
            print(f"  {oracle:<16}{r[oracle]['cvml']:>7.2f} / {r[oracle]['codebook']:<7.2f}")
        print(f"  median |t_z error| / t_z of the predicted poses: {r['depth_error_relative_median']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
