"""Does the depth KNN read real photographs better with more neighbours? Extra rendered crops as rows.

    .venv/bin/python studies/knn_rows.py runs/lmo --knn-split knn_pbr [--splits lmo_real,lmo_twin]
        [--objects 1,5] [--json FILE]

The depth KNN's rows need not be the autoencoder's training crops: any crop of the object with a
known pose, through the same frozen autoencoder, can be a neighbour. KNN_SPLIT is such a set,
encoded into the pose run beforehand (for example the train_pbr split of a second `cvml synth`
with another seed, cut by `cvml prep` and encoded by `cvml encode RUN ... --split knn_pbr`). For
every object of the run, the KNN is refitted paired: once as the run's heads have it (checked to
be the stored one, row for row), once with KNN_SPLIT's crops and their translation copies as well
(cvmljax.pose.readout.DepthRows, as `cvml train-heads --knn-split` fits it). Everything else, the
rotation and centre MLPs, the codebook and the choice of K on the validation crops, is the run's.

Scored on the synthetic validation crops (the selection figure: no test image involved) and on
each test split: AP(ADD(S)), BOP19 AR_MSSD / AR_MSPD, median translation and relative depth
errors, CVML / codebook, model-free (no refinement).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import atomic
from cvmljax.pose import heads, readout
from cvmljax.run import ae_latents, evaluate, heads_copies, pipeline, run_layout

VALIDATION = "synthetic validation"
ROWS = ("the run's", "more rows")


def _object(run_dir: Path, o: int, knn_split: str, splits, train_split: str) -> tuple[dict, dict]:
    """({(rows, split): SplitPoses}, {rows: KNN row count and K}) for one object."""
    lat = ae_latents.load_latents(run_dir, o, train_split)
    stored = pipeline.load_heads(run_dir, o)
    cfg = heads.HeadsConfig(**stored.config["heads"])
    seed = int(stored.config.get("seed", 0))
    copies = heads_copies.load_heads_copies(run_dir, o, train_split, cfg, seed)  # the run's, reused
    pairs = readout.translation_copies(
        lat.mu,
        lat.meta["crop_box"],
        copies.get("augmented_box_mu"),
        copies.get("occluded_mu"),
        copies.get("occluded_boxes"),
    )
    fit = lambda extra: readout.fit_depth(  # noqa: E731
        lat.mu,
        lat.meta,
        ~lat.is_val,
        lat.is_val,
        cfg.depth_readout,
        [b for b, _ in pairs] or None,
        [box for _, box in pairs] or None,
        extra_rows=extra,
    )[0]
    own = fit(())
    if not np.array_equal(own.features, stored.depth.features) or own.k != stored.depth.k:
        raise SystemExit(f"obj {o}: the refitted KNN is not the run's stored one; refit the run's heads first")
    t0 = time.time()
    extra_paths = heads_copies.encode_translation_copies(run_dir, o, knn_split, cfg, seed)
    rows = heads_copies.depth_rows(run_dir, o, knn_split, extra_paths)
    t_encode = time.time() - t0
    more = fit((rows,))
    print(f"[knn rows] obj {o}: {len(own.features)} -> {len(more.features)} rows, K {own.k} -> {more.k} "
          f"(copies of {len(rows.mu)} extra crops encoded in {t_encode:.0f} s)", flush=True)  # fmt: skip
    fitted = {ROWS[0]: stored, ROWS[1]: dataclasses.replace(stored, depth=more)}
    val = np.flatnonzero(lat.is_val)
    tests = {
        VALIDATION: ae_latents.Latents(
            mu=lat.mu[val], meta={k: v[val] for k, v in lat.meta.items()}, info=lat.info, is_val=None
        )
    }
    tests.update({s: ae_latents.load_latents(run_dir, o, s) for s in splits})
    poses = {(r, s): readout.estimate_poses(t, h, o, s, seed=seed) for r, h in fitted.items() for s, t in tests.items()}
    return poses, {r: {"rows": len(m.features), "k": m.k} for r, m in ((ROWS[0], own), (ROWS[1], more))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--knn-split", required=True, help="encoded split of extra crops (cvml encode --split)")
    ap.add_argument("--splits", default="lmo_real,lmo_twin")
    ap.add_argument("--objects", default="", help="comma-separated obj ids (default: the run's)")
    ap.add_argument("--train-split", default="train_pbr")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    splits = [s for s in args.splits.split(",") if s]
    objs = [int(o) for o in args.objects.split(",") if o] or run_layout.run_objects(args.run_dir)
    poses, knn_rows = {}, {}
    for o in objs:
        figures, knn_rows[o] = _object(args.run_dir, o, args.knn_split, splits, args.train_split)
        for key, p in figures.items():
            poses.setdefault(key, []).append(p)
    out = {}
    print(f"\n{'split':<22}{'KNN rows':>10}{'AP cvml / book %':>20}{'transl. mm':>12}{'depth':>8}"
          f"{'AR_MSSD cvml / book':>22}{'AR_MSPD cvml / book':>22}")  # fmt: skip
    for s in (VALIDATION, *splits):
        root = Path(poses[(ROWS[0], s)][0].info["source_root"])
        info, pts = bop.load_eval_models(root, objs)
        for r in ROWS:
            lm = evaluate.linemod_report(poses[(r, s)], info, pts, readouts=readout.METHOD_READOUTS)["mean"]
            ar = {}
            if s != VALIDATION:
                scores = evaluate.bop19_report(poses[(r, s)], readouts=readout.METHOD_READOUTS)["scores"]
                ar = {m: [scores[m][f"bop19_average_recall_{k}"] for k in ("mssd", "mspd")] for m in scores}
            out[f"{s}/{r}"] = {"linemod": lm, "bop19": ar}
            ap_ = lm["ap_adds"]
            ar_txt = [f"{ar['cvml'][i]:.3f} / {ar['codebook'][i]:.3f}" for i in (0, 1)] if ar else ["-", "-"]
            print(f"{s:<22}{r:>10}{100 * ap_['cvml']:>10.2f} / {100 * ap_['codebook']:<7.2f}"
                  f"{lm['translation_error_mm_median']:>10.1f}{100 * lm['depth_error_relative_median']:>9.1f}%"
                  f"{ar_txt[0]:>21}{ar_txt[1]:>22}")  # fmt: skip
    if args.json:
        atomic.write_json(args.json, {"knn_split": args.knn_split, "objects": objs, "knn": knn_rows, "figures": out})
    return 0


if __name__ == "__main__":
    sys.exit(main())
