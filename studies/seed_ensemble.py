"""What a second autoencoder seed gives: each run alone, and the poses of several runs averaged.

    .venv/bin/python studies/seed_ensemble.py runs/lmo runs/lmo_s1 [--splits lmo_real,lmo_twin] [--json FILE]

The runs must hold the same objects and have encoded the same test crops (the same shard rows, in
the same order; checked per object); typically the same preset with another `train.seed`. For each
object and split, the poses that `cvml evaluate` scores (cvmljax.run.pipeline.predict_split, each run's
own heads) are combined:

- rotations (each read-out): the chordal mean of the runs' rotations, each rotation first moved to
  its symmetry equivalent nearest the first run's (the eggbox's and the glue's 180-degree turns would
  otherwise average to a pose neither run predicted);
- translation: the runs' 2D centres (px) averaged, and their depths t_z; t from both (Eq. 5-6).

Rows: each run alone, "ensemble: translation" (the first run's rotations, the averaged translation)
and "ensemble" (both averaged). Columns: AP(ADD(S)) %, BOP19 AR_MSSD / AR_MSPD (where the split has
a targets file), the median rotation error up to symmetry, the median translation error and median
|t_z error| / t_z. The ground truth is only read, never used by a combination.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop, metrics
from cvmljax.core import atomic, geometry
from cvmljax.pose import readout
from cvmljax.run import evaluate, pipeline, run_layout

READOUTS = readout.METHOD_READOUTS
_ROW_KEYS = ("scene_id", "im_id", "inst_idx")


def _check_same_rows(poses: list, where: str) -> None:
    first = poses[0]
    for p in poses[1:]:
        if len(p) != len(first) or any(not np.array_equal(p.meta[k], first.meta[k]) for k in _ROW_KEYS):
            raise SystemExit(f"seed_ensemble: {where}: the runs encoded different test crops (rows differ)")


def align_to_symmetry(R_ref_Nx3x3, R_Nx3x3, R_sym_Sx3x3) -> np.ndarray:
    """Each R (N, 3, 3) replaced by its symmetry equivalent R S nearest to R_ref, over the object's
    symmetry rotations S (S, 3, 3), the identity among them (cvmljax.bopkit.metrics.symmetry_transformations)."""
    turned = np.einsum("nij,sjk->nsik", R_Nx3x3, R_sym_Sx3x3)  # (N, S, 3, 3)
    closeness = np.einsum("nij,nsij->ns", R_ref_Nx3x3, turned)  # trace(R_ref^T R S): larger is closer
    return turned[np.arange(len(R_Nx3x3)), np.argmax(closeness, axis=1)]


def combine(poses: list, info: bop.ModelInfo, rotations: bool = True) -> readout.SplitPoses:
    """One SplitPoses from the same rows' poses of several runs (the module docstring's rule)."""
    first = poses[0]
    K = first.meta["K"]
    centres = np.mean([geometry.centre_from_translation(p.t, K) for p in poses], axis=0)
    t_z = np.mean([p.t[:, 2] for p in poses], axis=0)
    t = geometry.translation_from_centre_depth(centres, t_z, K)
    R = dict(first.R)
    if rotations:
        symmetries, _ = metrics.symmetry_transformations(info)  # the identity alone without symmetries
        for r in READOUTS:
            aligned = [first.R[r]] + [align_to_symmetry(first.R[r], p.R[r], symmetries) for p in poses[1:]]
            R[r] = readout.nearest_rotation(np.sum(aligned, axis=0))
    return dataclasses.replace(first, R=R, t=t)


def split_rows(runs: list[Path], split: str, objects) -> dict:
    """{row name: {AP, AR_MSSD, AR_MSPD per read-out, medians}} for one split."""
    per_run = [[pipeline.predict_split(run, o, split) for o in objects] for run in runs]
    for i, o in enumerate(objects):
        _check_same_rows([rp[i] for rp in per_run], f"object {o}, split {split}")
    info, points = bop.load_eval_models(per_run[0][0].info["source_root"], objects)
    sets = {f"run {run}": rp for run, rp in zip(runs, per_run)}
    sets["ensemble: translation"] = [combine([rp[i] for rp in per_run], info[o], False) for i, o in enumerate(objects)]
    sets["ensemble"] = [combine([rp[i] for rp in per_run], info[o]) for i, o in enumerate(objects)]
    out = {}
    for name, poses in sets.items():
        lm = evaluate.linemod_report(poses, info, points, readouts=READOUTS)["mean"]
        bop19 = evaluate.bop19_report(poses, readouts=READOUTS)
        out[name] = {
            "ap_adds": {r: 100.0 * lm["ap_adds"][r] for r in READOUTS},
            "rotation_error_deg_median": lm["rotation_error_deg_median"],
            "translation_error_mm_median": lm["translation_error_mm_median"],
            "depth_error_relative_median": lm["depth_error_relative_median"],
            "bop19": None if bop19 is None else {r: bop19["scores"][r] for r in READOUTS},
        }
    return out


def _fmt_pair(d: dict, fmt: str) -> str:
    return " / ".join(fmt.format(d[r]) for r in READOUTS)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="two or more pose runs of the same objects")
    parser.add_argument("--splits", default="lmo_real,lmo_twin")
    parser.add_argument("--json", type=Path, help="write the figures here too")
    args = parser.parse_args(argv)
    if len(args.runs) < 2:
        parser.error("give two or more runs")
    objects = run_layout.run_objects(args.runs[0])
    for run in args.runs[1:]:
        if run_layout.run_objects(run) != objects:
            parser.error(f"{run}: objects {run_layout.run_objects(run)}, the first run has {objects}")
    figures = {}
    for split in [s for s in args.splits.split(",") if s]:
        figures[split] = rows = split_rows(args.runs, split, objects)
        print(
            f"\n{split} (cvml / codebook): AP(ADD(S)) % | AR_MSSD | AR_MSPD | rot. median deg | transl. mm | |dt_z|/t_z"
        )
        for name, r in rows.items():
            ar = r["bop19"]
            mssd = "-" if ar is None else " / ".join(f"{ar[k]['bop19_average_recall_mssd']:.3f}" for k in READOUTS)
            mspd = "-" if ar is None else " / ".join(f"{ar[k]['bop19_average_recall_mspd']:.3f}" for k in READOUTS)
            print(
                f"  {name:<28}{_fmt_pair(r['ap_adds'], '{:.2f}'):>15} | {mssd} | {mspd} | "
                f"{_fmt_pair(r['rotation_error_deg_median'], '{:.1f}')} | {r['translation_error_mm_median']:.1f} | "
                f"{r['depth_error_relative_median']:.4f}"
            )
    if args.json:
        atomic.write_json(args.json, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
