"""Do read-outs fitted on augmented latents read photographs better? Heads refitted, encoders fixed.

    .venv/bin/python studies/augmented_heads.py runs/lmo [--copies 4] [--background-prob 1]
        [--translation] [--occluded 2] [--splits lmo_real,lmo_twin] [--objects 1,5] [--json FILE]

For every object of a pose run, the heads are refitted with `heads.augmented_copies=C`
(cvmljax.pose.readout.fit_heads: the rotation MLP on the clean training latents plus C augmented
copies of each, drawn by the autoencoder's own training input and encoded by the run's frozen
autoencoder, cvmljax.training.augmented_latents; codebook, centre MLP and depth KNN as before) with
the run's heads config and seed, for each C of --copies (with --background-prob P, the copies
also paste the object over the shards' photo patches with probability P:
heads.augmented_background_prob; with --translation, the centre MLP and the depth KNN also fit
on as many copies that kept their crops' boxes: heads.augmented_translation; with --occluded N,
also on N copies whose visible box an occluder shrank, cut from the training images:
heads.augmented_occluded_copies, cvmljax.data.occlusion). The run's own
heads are the C = 0 row. Every row has the same
encoders, so the comparison is paired: no autoencoder is retrained, none of the noise of docs/experiments.md's
"How much the figures move by chance".

Scored on the synthetic validation crops, clean, as 4 augmented copies drawn with another
seed, and as 4 occluded copies (cvmljax.run.heads_copies.encode_occluded, another seed, each with its own
box) (the selection figures: no test image involved; stored beside the heads' copies, so reused
by a second invocation), and on each test split (AP(ADD(S)),
BOP19 AR_MSSD / AR_MSPD, median rotation and translation errors), CVML / codebook. The copies
the heads fit on are written to RUN_DIR/obj_*/latents_augmented/<split>_c<C>_s<seed>.npz
(cvmljax.run.heads_copies.encode_augmented), so a later `cvml train-heads --set heads.augmented_copies=C` on the
run reuses them.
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

SELECTION_COPIES, SELECTION_SEED = 4, 1_000_003
VALIDATION = ("synthetic validation", "augmented validation", "occluded validation")


def _rows(lat: ae_latents.Latents, mu_CxNxL: np.ndarray, rows: np.ndarray) -> ae_latents.Latents:
    """The copies' latents of lat's rows `rows`, metadata repeated per copy."""
    mu, *meta = readout.stack_copies(mu_CxNxL, rows, *lat.meta.values())
    return ae_latents.Latents(mu=mu, meta=dict(zip(lat.meta, meta)), info=lat.info, is_val=None)


def _occluded_rows(lat: ae_latents.Latents, mu_CxNxL, boxes_CxNx4, rows) -> ae_latents.Latents:
    """As _rows, each copy with its own box (an occluder shrank it) and the crop scale that goes with it."""
    out = _rows(lat, mu_CxNxL, rows)
    boxes = np.concatenate([b[rows] for b in boxes_CxNx4])
    scale = readout.rescaled_crop_scale(out.meta, boxes)
    return dataclasses.replace(out, meta={**out.meta, "crop_box": boxes, "crop_scale": scale})


def _object(
    run_dir: Path,
    o: int,
    copies_list,
    splits,
    train_split: str,
    background_prob: float = 0.0,
    translation=False,
    occluded: int = 0,
) -> dict:
    """{(C, split): SplitPoses} for one object."""
    lat = ae_latents.load_latents(run_dir, o, train_split)
    stored = pipeline.load_heads(run_dir, o)
    heads_cfg = heads.HeadsConfig(**stored.config["heads"])
    seed = int(stored.config.get("seed", 0))
    val_rows = np.flatnonzero(lat.is_val)
    # A stage like the heads' copies (another seed), so a second invocation reuses it.
    _, selection = heads_copies.load_augmented(run_dir, o, train_split, SELECTION_COPIES, SELECTION_SEED)
    occl_path = heads_copies.encode_occluded(run_dir, o, train_split, SELECTION_COPIES, SELECTION_SEED)
    occl = run_layout.load_npz(occl_path, "occluded selection copies")
    tests = {
        VALIDATION[0]: _rows(lat, lat.mu[None], val_rows),
        VALIDATION[1]: _rows(lat, selection, val_rows),
        VALIDATION[2]: _occluded_rows(lat, occl["mu"], occl["crop_box"], val_rows),
    }
    tests.update({s: ae_latents.load_latents(run_dir, o, s) for s in splits})
    fitted = {0: stored}
    for c in copies_list:
        cfg_c = dataclasses.replace(
            heads_cfg,
            augmented_copies=c,
            augmented_background_prob=background_prob,
            augmented_translation=translation,
            augmented_occluded_copies=occluded,
        )
        t0 = time.time()
        copies = heads_copies.load_heads_copies(run_dir, o, train_split, cfg_c, seed)
        t_encode = time.time() - t0
        t0 = time.time()
        fit = readout.fit_heads(lat, ~lat.is_val, lat.is_val, cfg_c, obj_id=o, seed=seed, **copies)
        fitted[c] = fit.heads
        print(f"[augmented heads] obj {o}, {c} copies of {len(lat)} crops: encoded in {t_encode:.0f} s, "
              f"heads in {time.time() - t0:.0f} s (rotation MLP stopped at epoch "
              f"{fit.rotation_history['best_epoch'] + 1})", flush=True)  # fmt: skip
    return {
        (c, s): readout.estimate_poses(test, h, o, s, seed=seed) for c, h in fitted.items() for s, test in tests.items()
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--copies", default="4", help="comma-separated numbers of copies, e.g. 2,4,8")
    ap.add_argument("--splits", default="lmo_real,lmo_twin")
    ap.add_argument("--objects", default="", help="comma-separated obj ids (default: the run's)")
    ap.add_argument(
        "--background-prob",
        type=float,
        default=0.0,
        help="heads.augmented_background_prob of the refits: the copies paste the object over photo patches",
    )
    ap.add_argument(
        "--translation",
        action="store_true",
        help="heads.augmented_translation of the refits: the centre MLP and the depth KNN fit on copies too",
    )
    ap.add_argument(
        "--occluded",
        type=int,
        default=0,
        help="heads.augmented_occluded_copies of the refits: copies whose visible box an occluder shrank",
    )
    ap.add_argument("--train-split", default="train_pbr")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    copies_list = sorted({int(c) for c in args.copies.split(",") if c})
    if not copies_list or min(copies_list) < 1:
        ap.error(f"--copies: expected numbers >= 1, got {args.copies!r}")
    splits = [s for s in args.splits.split(",") if s]
    objs = [int(o) for o in args.objects.split(",") if o] or run_layout.run_objects(args.run_dir)
    poses = {}
    for o in objs:
        figures = _object(
            args.run_dir,
            o,
            copies_list,
            splits,
            args.train_split,
            args.background_prob,
            args.translation,
            args.occluded,
        )
        for key, p in figures.items():
            poses.setdefault(key, []).append(p)
    out = {}
    print(f"\n{'split':<22}{'copies':>7}{'AP cvml / book %':>20}{'rot. cvml / book':>19}{'transl.':>9}"
          f"{'AR_MSSD cvml / book':>22}{'AR_MSPD cvml / book':>22}")  # fmt: skip
    for s in (*VALIDATION, *splits):
        root = Path(poses[(0, s)][0].info["source_root"])
        info, pts = bop.load_eval_models(root, objs)
        for c in (0, *copies_list):
            lm = evaluate.linemod_report(poses[(c, s)], info, pts, readouts=readout.METHOD_READOUTS)["mean"]
            b19 = None if s in VALIDATION else evaluate.bop19_report(poses[(c, s)], readouts=readout.METHOD_READOUTS)
            ar = (
                {
                    r: [b19["scores"][r][k] for k in ("bop19_average_recall_mssd", "bop19_average_recall_mspd")]
                    for r in b19["scores"]
                }
                if b19
                else {}
            )
            out[f"{s}/{c}"] = {"linemod": lm, "bop19": ar}
            ap_, rot = lm["ap_adds"], lm["rotation_error_deg_median"]
            ar_txt = [f"{ar['cvml'][i]:.3f} / {ar['codebook'][i]:.3f}" for i in (0, 1)] if ar else ["-", "-"]
            print(f"{s:<22}{c:>7}{100 * ap_['cvml']:>10.2f} / {100 * ap_['codebook']:<7.2f}"
                  f"{rot['cvml']:>9.1f} / {rot['codebook']:<7.1f}{lm['translation_error_mm_median']:>7.1f}"
                  f"{ar_txt[0]:>22}{ar_txt[1]:>22}")  # fmt: skip
    if args.json:
        atomic.write_json(
            args.json,
            {
                "copies": copies_list,
                "background_prob": args.background_prob,
                "translation": args.translation,
                "occluded": args.occluded,
                "objects": objs,
                "figures": out,
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
