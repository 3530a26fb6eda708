"""`cvml evaluate`: BOP19 scores (AR_MSSD, AR_MSPD) of a results file against a dataset's GT."""

from __future__ import annotations

import argparse

HELP = "score a BOP19 results CSV (ours or any method's) against a BOP dataset: AR_MSSD, AR_MSPD"
EXAMPLE = (
    "cvml evaluate --bop-root ../shared/data/lmo "
    "--results ../shared/data/lmo/results/megapose-cnosfast_lmo-test.csv --json scores.json"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--bop-root",
        default=None,
        help="BOP dataset root (models/, models_eval/, SPLIT/, targets file); required with --results",
    )
    # What is evaluated; one source at a time (a trained run is to become a second source).
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--results", metavar="CSV", help="BOP19 results file: scene_id,im_id,obj_id,score,R,t,time")
    source.add_argument(
        "--run",
        metavar="RUN_DIR",
        help="a pose run (cvml encode + train-heads): write RUN_DIR/eval/SPLIT/ reports "
        "(LineMod ADD(S) and, with test targets, BOP19) for the latents split --split",
    )
    parser.add_argument(
        "--split", default="test", help="split folder holding the GT (default test); with --run, the latents split"
    )
    parser.add_argument("--no-overlays", action="store_true", help="with --run: no overlay PNGs")
    parser.add_argument("--method", default="cvml", help="with --run: METHOD of the BOP results file names")
    parser.add_argument(
        "--targets",
        default="test_targets_bop19.json",
        help="targets file, a path or a name under --bop-root (default test_targets_bop19.json)",
    )
    parser.add_argument("--json", metavar="OUT_JSON", help="also write the scores as JSON here")
    parser.add_argument(
        "--refine",
        action="store_true",
        help="with --run: also refine every pose of the split with the meshes (RUN_DIR/eval/SPLIT/refined.md: "
        "model-free, true-depth oracle and refined rows side by side)",
    )
    parser.add_argument(
        "--models",
        metavar="DIR",
        default=None,
        help="with --refine: the meshes (default the split's dataset's models/)",
    )


def run(args: argparse.Namespace) -> int:
    from cvmljax.bopkit import bop19
    from cvmljax.core import atomic

    if (args.refine or args.models) and args.run is None:
        raise ValueError("--refine and --models only apply with --run")
    if args.models and not args.refine:
        raise ValueError("--models only applies with --refine")
    if args.run is not None:
        return _run_pose_run(args)
    if args.bop_root is None:
        raise ValueError("--results needs --bop-root (the dataset holding the ground truth)")
    if args.results is not None:
        scores = bop19.evaluate_results_file(
            args.bop_root, args.results, split=args.split, targets_filename=args.targets
        )
        label = args.results
    print(f"BOP19 scores of {label} on {args.bop_root} ({args.split})")
    print(scores.report())
    if args.json:
        atomic.write_json(
            args.json,
            {"results": str(label), "bop_root": str(args.bop_root), "split": args.split, **scores.to_dict()},
            layout="bop",
        )
        print(f"\nscores -> {args.json}")
    return 0


def _run_pose_run(args: argparse.Namespace) -> int:
    """--run mode (H8's): reports of a trained pose run, see cvmljax.run.evaluate."""
    from cvmljax.run import evaluate, run_layout

    report = evaluate.evaluate_run(args.run, args.split, method=args.method, overlays=not args.no_overlays)
    out = run_layout.eval_dir(args.run, args.split)
    print((out / "report.md").read_text())
    print(
        f"reports -> {out / 'report.md'}, {out / 'report.json'}; BOP results: "
        + ", ".join(str(out / name) for name in report["results_csv"].values())
    )
    if args.refine:
        from cvmljax.run import refine_run

        refine_run.evaluate_refined(args.run, args.split, models_dir=args.models)
        print((out / "refined.md").read_text())
        print(f"refined -> {out / 'refined.md'}, {out / 'refined.json'}")
    return 0
