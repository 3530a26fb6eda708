"""`cvml demo`: the main job end to end on the built-in synthetic dataset (cvmljax.demo)."""

from __future__ import annotations

from cvmljax.core import presets

HELP = "synth -> prep -> autoencoders -> heads -> evaluation -> t-SNE -> a tracked video, all under one folder"
EXAMPLE = "cvml demo --out runs/demo        # or: cvml demo --real-lmo ../shared/data/lmo --out runs/lmo"


def add_arguments(parser) -> None:
    parser.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="where everything goes (default runs/demo, or runs/demo_lmo with --real-lmo)",
    )
    parser.add_argument(
        "--preset",
        choices=presets.names("demo"),
        default=None,
        help="demo (default): 2 objects, ~14 minutes on a 2-core CPU; lmo (default with "
        "--real-lmo): the 8 LM-O objects, ~1,600 room-recipe crops each, real-image "
        "augmentation, ~80-130 minutes; lmo-gpu: lmo at the paper's 128 px for an accelerator; "
        "medium: 3x the demo's training images, every object; bench: 2 objects with 10,000+ "
        "crops each and a learning curve (47 minutes); tiny: seconds, smoke test",
    )
    parser.add_argument(
        "--real-lmo",
        metavar="LMO_ROOT",
        default=None,
        help="train on renders of this LM-O root's meshes, evaluate on its real test images",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of every stage (data, training, heads)")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes for synth, prep and the autoencoders (default all cores; 1: the autoencoders one by one)",
    )
    parser.add_argument(
        "--scene-recipe",
        default=None,
        metavar="NAME",
        help="training scenes of the synthetic data: room (default: photo-textured rooms, "
        "random lights, camera effects), plane (generator version 1), or one of the room "
        "recipe's ablations (room_procedural, room_plain_light, room_no_camera_effects)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override on top of the preset (repeatable): the autoencoder's, e.g. "
        "train.augment_preset=real, or the read-outs' with a heads. prefix, e.g. heads.depth_readout=size_ratio",
    )
    parser.add_argument(
        "--refine",
        action="store_true",
        help="also refine every test pose with the object's mesh (the meshes of --real-lmo, or of "
        "the synthetic dataset) and report it beside the model-free poses",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from cvmljax import demo

    out = args.out or ("runs/demo_lmo" if args.real_lmo else "runs/demo")
    preset = args.preset or ("lmo" if args.real_lmo else "demo")
    demo.run_demo(
        out,
        preset=preset,
        seed=args.seed,
        workers=args.workers,
        real_lmo=args.real_lmo,
        scene_recipe=args.scene_recipe,
        overrides=tuple(args.overrides),
        refine=args.refine,
        progress=not args.no_progress,
    )
    return 0
