"""`cvml inspect`: validate a BOP dataset and summarise it per split and object."""

from __future__ import annotations

import argparse
import json

HELP = "validate a BOP dataset; per split and object: instances, visibility, distance range"
EXAMPLE = "cvml inspect ../shared/data/lmo --split test --preview lmo_preview.png"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset_root", help="BOP dataset root (holds models/ and split folders)")
    parser.add_argument(
        "--split", action="append", help="split folder to inspect (repeatable; default: every split present)"
    )
    parser.add_argument(
        "--preview", metavar="OUT_PNG", help="write a grid of images with GT boxes and projected 3D model boxes"
    )
    parser.add_argument("--preview-count", type=int, default=6, help="images in the preview grid (default 6)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    from cvmljax.bopkit import bop
    from cvmljax.viz import dataset_preview

    if args.preview_count < 1:
        raise ValueError(f"--preview-count {args.preview_count}: expected >= 1")
    summary = dataset_preview.summarize_dataset(args.dataset_root, args.split)
    if args.preview:
        split = next(iter(summary["splits"]))
        drawn = dataset_preview.write_preview(
            bop.load_dataset(args.dataset_root, split), args.preview, count=args.preview_count
        )
        summary["preview"] = {"path": args.preview, "split": split, "images": [list(pair) for pair in drawn]}
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(dataset_preview.format_summary(summary))
        if args.preview:
            drawn = ", ".join(f"{s}/{i}" for s, i in summary["preview"]["images"])
            print(f"\npreview of {summary['preview']['split']} (scene/im {drawn}) -> {args.preview}")
    return 0
