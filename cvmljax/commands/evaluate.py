"""`cvml evaluate`: BOP19 scores (AR_MSSD, AR_MSPD) of a results file against a dataset's GT."""
from __future__ import annotations

import argparse

HELP = "score a BOP19 results CSV (ours or any method's) against a BOP dataset: AR_MSSD, AR_MSPD"
EXAMPLE = ("cvml evaluate --bop-root ../shared/data/lmo "
           "--results ../shared/data/lmo/results/megapose-cnosfast_lmo-test.csv --json scores.json")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bop-root", required=True,
                        help="BOP dataset root (models/, models_eval/, SPLIT/, targets file)")
    # What is evaluated; one source at a time (a trained run is to become a second source).
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--results", metavar="CSV",
                        help="BOP19 results file: scene_id,im_id,obj_id,score,R,t,time")
    parser.add_argument("--split", default="test", help="split folder holding the GT (default test)")
    parser.add_argument("--targets", default="test_targets_bop19.json",
                        help="targets file, a path or a name under --bop-root "
                             "(default test_targets_bop19.json)")
    parser.add_argument("--json", metavar="OUT_JSON", help="also write the scores as JSON here")


def run(args: argparse.Namespace) -> int:
    from cvmljax import bop, bop19

    if args.results is not None:
        scores = bop19.evaluate_results_file(args.bop_root, args.results, split=args.split,
                                             targets_filename=args.targets)
        label = args.results
    print(f"BOP19 scores of {label} on {args.bop_root} ({args.split})")
    print(scores.report())
    if args.json:
        bop.write_json_atomic(args.json, {"results": str(label), "bop_root": str(args.bop_root),
                                          "split": args.split, **scores.to_dict()})
        print(f"\nscores -> {args.json}")
    return 0
