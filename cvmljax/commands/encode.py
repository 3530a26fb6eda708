"""`cvml encode`: shard folders -> latents of a pose run (RUN_DIR/obj_%06d/latents/<split>.npz)."""

from __future__ import annotations

HELP = "encode shard folders with each object's trained autoencoder into the pose run's latents"
EXAMPLE = "cvml encode runs/lm shards/lm/test/obj_000001/s128 shards/lm/test/obj_000005/s128 --split test"


def add_arguments(parser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR", help="pose run (obj_%%06d/ae/ holds each object's AE)")
    parser.add_argument(
        "shard_dirs",
        nargs="+",
        metavar="SHARD_DIR",
        help="finished shard folders, one object each (its id is read from the folder)",
    )
    parser.add_argument(
        "--split", default=None, help="name of the latents split (default: the shard folder's split, e.g. test)"
    )
    parser.add_argument(
        "--which", choices=("best", "latest"), default="best", help="autoencoder checkpoint to use (default best)"
    )
    parser.add_argument("--batch-size", type=int, default=256, help="crops per encode batch")
    parser.add_argument("--force", action="store_true", help="re-encode even when the latents are current")


def run(args) -> int:
    from cvmljax.data import shards
    from cvmljax.run import ae_latents

    for folder in args.shard_dirs:
        data = shards.open_shards(folder)
        objs = sorted(set(int(o) for o in data.meta["obj_id"].tolist()))
        if len(objs) != 1:
            raise ValueError(f"{folder}: holds objects {objs}; cvml encode takes one object per shard folder")
        split = args.split or data.manifest.get("split")
        if not split:
            raise ValueError(f"{folder}: the manifest names no split; pass --split")
        out = ae_latents.encode_split(
            args.run_dir, objs[0], folder, split, which=args.which, batch_size=args.batch_size, force=args.force
        )
        print(f"encode: obj {objs[0]} split {split}: {len(data)} crops -> {out}", flush=True)
    return 0
