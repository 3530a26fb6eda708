"""`cvml train-heads`: fit the pose heads (rotation MLP, centre MLP, depth KNN, codebook) of a run."""

from __future__ import annotations

import dataclasses

from cvmljax.core import presets

HELP = "fit rotation/centre MLPs, the depth KNN and the AAE codebook on a pose run's training latents"
EXAMPLE = "cvml train-heads runs/lm --preset paper --symmetry-aware"


def add_arguments(parser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="pose run with training latents (cvml encode)")
    parser.add_argument(
        "--obj",
        dest="obj_ids",
        type=int,
        action="append",
        default=None,
        help="object id (repeatable; default every object of the run)",
    )
    parser.add_argument(
        "--preset",
        choices=presets.names("heads"),
        default="paper",
        help="the heads of a preset (cvmljax.core.presets): paper (default; docs/method.md, Heads and KNN), "
        "medium and bench (patience and cap cut for a few hundred latents), demo (those with the size-ratio "
        "depth), lmo and lmo-gpu (that, and the read-outs also fitted on augmented copies) or tiny (seconds, tests)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="heads.FIELD=VALUE",
        help="override a HeadsConfig field, e.g. heads.max_epochs=20000 (repeatable)",
    )
    parser.add_argument(
        "--symmetry-aware",
        action="store_true",
        help="rotation loss = min over the object's symmetries (ours; off = the paper)",
    )
    parser.add_argument(
        "--train-split", default=None, help="latents split to train on (default: the run's one training split)"
    )
    parser.add_argument(
        "--knn-split",
        action="append",
        default=[],
        dest="knn_splits",
        metavar="SPLIT",
        help="another encoded split of the object's crops (e.g. more renders) whose crops the depth KNN "
        "holds as well: more neighbours, nothing else changes (repeatable)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the MLP initialisations")
    parser.add_argument("--force", action="store_true", help="refit even when the heads are current")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def build_config(args):
    from cvmljax.core import heads_config

    cfg = heads_config.with_overrides(presets.preset(args.preset, "heads").heads(), *args.overrides)
    return dataclasses.replace(cfg, symmetry_aware=True) if args.symmetry_aware else cfg


def run(args) -> int:
    import json

    from cvmljax.run import pipeline, run_layout

    cfg = build_config(args)
    obj_ids = args.obj_ids or run_layout.run_objects(args.run_dir)
    if not obj_ids:
        raise ValueError(f"{args.run_dir}: no objects in this run (run cvml encode first)")
    for obj_id in obj_ids:
        folder = pipeline.train_heads(
            args.run_dir,
            obj_id,
            cfg,
            train_split=args.train_split,
            seed=args.seed,
            progress=not args.no_progress,
            force=args.force,
            knn_splits=tuple(args.knn_splits),
        )
        summary = json.loads((folder / "heads_config.json").read_text())
        rows = (
            f" of {summary['knn']['rows']} rows" if "rows" in summary["knn"] else ""
        )  # heads fitted before it was said
        print(
            f"train-heads: obj {obj_id}: {summary['n_train']} train / {summary['n_val']} val latents; "
            f"rotation val L1 {summary['rotation']['best_val_loss']:.4f} "
            f"(epoch {summary['rotation']['best_epoch'] + 1}), centre val L1 "
            f"{summary['centre']['best_val_loss']:.2f} px, KNN K = {summary['knn']['k']}"
            f"{rows} -> {folder}",
            flush=True,
        )
    return 0
