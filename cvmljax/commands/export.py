"""`cvml export`: a pose run -> a self-contained predictor folder (weights, KNN, codebook, networks)."""

from __future__ import annotations

import argparse

HELP = "export a pose run as a self-contained predictor folder (orbax weights, KNN, jax.export networks)"
EXAMPLE = "cvml export runs/lmo runs/lmo_predictor"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="pose run directory (RUN_DIR/obj_%%06d/{ae,heads})")
    parser.add_argument("out_dir", help="predictor folder to write (must not exist unless --overwrite)")
    parser.add_argument(
        "--which", choices=("best", "latest"), default="best", help="autoencoder checkpoint to export (default: best)"
    )
    parser.add_argument(
        "--models-info",
        metavar="JSON",
        help="models_info.json whose model boxes go into the folder for overlays "
        "(default: the run's dataset, where run.json names it)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing out_dir")


def run(args: argparse.Namespace) -> int:
    from cvmljax.serve import export

    out = export.export_predictor(
        args.run_dir, args.out_dir, which=args.which, models_info=args.models_info, overwrite=args.overwrite
    )
    record = export.read_record(out)
    objects = ", ".join(
        f"{o['obj_id']} ({o['model_config']['arch']}, {o['image_size']} px, K={o['knn_k']})"
        for o in record["objects"].values()
    )
    print(f"predictor folder {out} (format {export.FORMAT_NAME} v{export.FORMAT_VERSION}): objects {objects}")
    return 0
