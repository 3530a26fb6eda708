"""`cvml train-ae`: train one autoencoder on one or more objects' shard folders."""

from __future__ import annotations

import shutil
from pathlib import Path

from cvmljax.core import config, presets

HELP = "train the autoencoder (VAE) on prepared shard folders; writes checkpoints, metrics, plots"
EXAMPLE = (
    "cvml train-ae shards/lm/train_pbr/obj_000001/s128 --out runs/ae_obj1 --preset paper --set train.batch_size=64"
)


def add_arguments(parser) -> None:
    parser.add_argument(
        "shard_dirs",
        nargs="+",
        metavar="SHARD_DIR",
        help="finished shard folders (several: one AE over all their objects)",
    )
    parser.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory to write")
    parser.add_argument(
        "--preset",
        choices=presets.names("ae"),
        default=None,
        help="the autoencoder of a preset (cvmljax.core.presets; default: demo, the demo's 32 px net; "
        "with --resume: the run's own config); paper: the paper's 128 px net; medium: the demo's net "
        "at 64 px; lmo: that with the real-image augmentation (augment_real); lmo-gpu: the paper's net with it",
    )
    parser.add_argument(
        "--arch", choices=config.ARCHS, default=None, help="autoencoder architecture (default: the preset's, CVML-base)"
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a config field (repeatable)",
    )
    parser.add_argument("--max-epochs", type=int, default=None, help="override train.max_epochs")
    parser.add_argument(
        "--dtype", choices=("float32", "bfloat16"), default=None, help="compute dtype (parameters stay float32)"
    )
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR from its latest checkpoint")
    group.add_argument("--overwrite", action="store_true", help="delete the run in RUN_DIR and start again")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_config(args):
    from cvmljax.training import checkpoint

    run_dir = Path(args.out)
    if args.resume and (run_dir / checkpoint.CONFIG_NAME).is_file() and args.preset is None:
        cfg = checkpoint.read_config(run_dir)
    else:
        preset = args.preset or "demo"
        make_config = presets.preset(preset, "ae").ae
        cfg = make_config(args.arch) if args.arch else make_config()
    overrides = list(args.overrides)
    if args.max_epochs is not None:
        overrides.append(f"train.max_epochs={args.max_epochs}")
    if args.dtype is not None:
        overrides.append(f"model.dtype={args.dtype}")
    if args.arch and args.resume and args.preset is None:
        overrides.append(f"model.arch={args.arch}")
    return config.with_overrides(cfg, *overrides)


def run(args) -> int:
    from cvmljax.data import batches, sharding, shards
    from cvmljax.training import checkpoint, train

    sharding.maybe_initialize_distributed()
    cfg = build_config(args)
    run_dir = Path(args.out)
    if args.overwrite and run_dir.exists():
        if not checkpoint.looks_like_run(run_dir) and any(run_dir.iterdir()):
            raise ValueError(
                f"{run_dir}: --overwrite refuses to delete a folder that is not a "
                f"train-ae run directory (no config.json, no checkpoints/)"
            )
        shutil.rmtree(run_dir)
    sets = [shards.open_shards(d) for d in args.shard_dirs]
    data = sets[0] if len(sets) == 1 else shards.combine(sets)
    if data.image_size != cfg.model.image_size:
        raise ValueError(
            f"{args.shard_dirs[0]}: crops are {data.image_size} px but the config "
            f"has model.image_size={cfg.model.image_size} (use --set "
            f"model.image_size={data.image_size} or prep shards at that size)"
        )
    train_idx, val_idx = batches.ae_split(data, cfg.train)
    objects = sorted(int(o) for o in set(data.meta["obj_id"].tolist()))
    print(
        f"train-ae: {len(train_idx)} train / {len(val_idx)} val crops of object(s) "
        f"{objects}, arch {cfg.model.arch}, {cfg.model.image_size} px, batch "
        f"{cfg.train.batch_size}, -> {run_dir}",
        flush=True,
    )
    result = train.train_autoencoder(
        cfg,
        batches.Subset(data, train_idx),
        batches.Subset(data, val_idx),
        run_dir,
        resume=args.resume,
        progress=not args.no_progress,
    )
    print(
        f"train-ae: {result.stop_reason} after {result.epochs_completed} epochs "
        f"({result.steps} steps); best val loss {result.best_val_loss:.4f} per crop at epoch "
        f"{result.best_epoch + 1}; weights in {run_dir / 'checkpoints' / 'best'}",
        flush=True,
    )
    return 0
