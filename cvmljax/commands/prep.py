"""`cvml prep`: a BOP dataset split -> per-object shards of crops, targets and metadata."""

from __future__ import annotations

import argparse

from cvmljax.bopkit import bop

HELP = "cut square crops and render clean targets of a BOP split into memory-mappable shards"
EXAMPLE = (
    "cvml prep data/lm --split train_pbr --obj-ids 1 5 --size 128 --out shards --workers 8 --preview shards/preview.png"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("root", help="BOP dataset root (holds models/ and the split folder)")
    parser.add_argument(
        "--split",
        default="train_pbr",
        help="split folder: train_* renders targets; test crops only (default train_pbr)",
    )
    parser.add_argument(
        "--obj-ids",
        type=int,
        nargs="+",
        default=None,
        help="objects to prepare (default: every object of models_info.json)",
    )
    parser.add_argument(
        "--size", type=int, default=128, choices=(32, 64, 128, 256), help="crop and target side S in px (default 128)"
    )
    parser.add_argument(
        "--out", default="shards", help="output root: OUT/DATASET/SPLIT/obj_XXXXXX/sS/ (default ./shards)"
    )
    parser.add_argument("--name", default=None, help="dataset name in the output path (default: root's name)")
    parser.add_argument(
        "--detections", default=None, help="BOP detections JSON: crop around the best box per image and object"
    )
    parser.add_argument(
        "--targets-file",
        default=None,
        help="BOP test targets JSON choosing the GT instances of a test split "
        "(default ROOT/test_targets_bop19.json where present)",
    )
    parser.add_argument(
        "--min-visib",
        type=float,
        default=bop.MIN_VISIB_FRACT,
        help=f"drop GT instances with visib_fract below this (default {bop.MIN_VISIB_FRACT:g}, BOP19's)",
    )
    targets = parser.add_mutually_exclusive_group()
    targets.add_argument(
        "--targets",
        dest="render_targets",
        action="store_true",
        default=None,
        help="render targets even for a test split",
    )
    targets.add_argument(
        "--no-targets", dest="render_targets", action="store_false", help="crops only, even for a training split"
    )
    parser.add_argument(
        "--target-window",
        default="points",
        choices=("points", "bbox_obj"),
        help="target window around the projected model vertices (exact, default) or around bbox_obj",
    )
    parser.add_argument("--shard-size", type=int, default=1024, help="samples per shard file (default 1024)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    parser.add_argument(
        "--num-shards",
        type=int,
        default=1,
        help="split the job into this many pieces (e.g. one per node of an array job)",
    )
    parser.add_argument(
        "--shard-index",
        type=int,
        default=0,
        help="which piece this run does, 0..num-shards-1; the piece that finds all "
        "shards finished writes the manifests (or re-run without it to merge)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace shards made from another source or other arguments"
    )
    parser.add_argument(
        "--backgrounds",
        default=None,
        metavar="DIR",
        help="photographs (JPG/PNG, recursively) for the training folders' background patches "
        "(train.background_prob); default: the built-in photo bank",
    )
    parser.add_argument("--preview", default=None, help="write a PNG contact sheet of crops next to targets")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from data_prep.plan import PrepOptions
    from data_prep.prep import prep_dataset

    options = PrepOptions(
        image_size=args.size,
        detections=args.detections,
        targets_file=args.targets_file,
        min_visib_fract=args.min_visib,
        render_targets=args.render_targets,
        target_window=args.target_window,
        shard_size=args.shard_size,
    )
    report = prep_dataset(
        args.root,
        args.split,
        args.obj_ids,
        args.out,
        options,
        name=args.name,
        workers=args.workers,
        num_shards=args.num_shards,
        shard_index=args.shard_index,
        overwrite=args.overwrite,
        preview=args.preview,
        progress=not args.quiet,
        backgrounds=args.backgrounds,
    )
    print(report.summary())
    if not report.complete:
        print(
            f"piece {args.shard_index} of {args.num_shards} done; the manifests are written "
            "once every piece has finished"
        )
    elif args.preview:
        print(f"preview: {args.preview}")
    return 0
