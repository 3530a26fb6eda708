"""`cvml tsne`: t-SNE of a multi-object autoencoder's latents, coloured by object, marked by genus."""

from __future__ import annotations

HELP = "t-SNE of one (multi-object) autoencoder's latents of several objects: PNG by object and genus"
EXAMPLE = "cvml tsne runs/ae_multi shards/synth/test/obj_000001/s128 shards/synth/test/obj_000002/s128 --out tsne.png"


def add_arguments(parser) -> None:
    parser.add_argument("ae_run_dir", metavar="AE_RUN_DIR", help="cvml train-ae run directory")
    parser.add_argument("shard_dirs", nargs="+", metavar="SHARD_DIR", help="shard folders to encode (test crops)")
    parser.add_argument("--out", required=True, metavar="PNG", help="figure to write (and PNG stem .npz, .json)")
    parser.add_argument(
        "--genus",
        metavar="JSON",
        default=None,
        help="genus file {obj_id: {name, genus}} (default models/objects_genus.json of the data)",
    )
    parser.add_argument("--perplexity", type=float, default=30.0, help="t-SNE perplexity (capped below N)")
    parser.add_argument("--max-per-object", type=int, default=None, help="seeded subsample per object")
    parser.add_argument("--which", choices=("best", "latest"), default="best", help="checkpoint to use")
    parser.add_argument("--seed", type=int, default=0, help="t-SNE and subsampling seed")


def run(args) -> int:
    from pathlib import Path

    from cvmljax.core import atomic
    from cvmljax.run import tsne

    summary = tsne.latent_study(
        args.ae_run_dir,
        args.shard_dirs,
        args.out,
        which=args.which,
        genus_file=args.genus,
        perplexity=args.perplexity,
        seed=args.seed,
        max_per_object=args.max_per_object,
    )
    atomic.write_json(Path(args.out).with_suffix(".json"), summary)
    genus = "by genus" if summary["genus_known"] else "genus unknown: markers by object"
    agree = ", ".join(f"{k} {v:.2f}" for k, v in summary["neighbour_agreement_k5"].items())
    print(
        f"tsne: {summary['points']} latents of objects {list(summary['per_object'])} ({genus}) -> "
        f"{summary['png']}; 5-NN label agreement: {agree}",
        flush=True,
    )
    return 0
