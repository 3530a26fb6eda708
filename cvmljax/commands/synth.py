"""`cvml synth`: generate the synthetic BOP dataset (data_prep.synth; renders with pyrender)."""

from __future__ import annotations

import argparse

from cvmljax.core import presets

HELP = "generate a synthetic BOP dataset (train_pbr, LineMod-like test, LM-O-like test_lmo), deterministic from a seed"
EXAMPLE = (
    "cvml synth data/synth --preset demo --seed 0 --workers 2\n"
    "  cvml synth data/lmo_twin --twin ../shared/data/lmo --split test\n"
    "  cvml synth data/seq --sequence 120 --objects figure mug --workers 2"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_root", metavar="OUT_ROOT", help="dataset root to write (a re-run completes it)")
    parser.add_argument(
        "--preset",
        default="demo",
        choices=presets.names("synth"),
        help="how much to generate: tiny (tests, seconds), demo (default, 400 training "
        "images, a minute), medium (1200), lmo (2400, 5-8 objects each), bench (3700, three copies of each object "
        "per image), full (6000)",
    )
    parser.add_argument("--seed", type=int, default=0, help="master seed; the same seed gives the same dataset")
    parser.add_argument("--workers", type=int, default=1, help="rendering processes (each owns one renderer)")
    parser.add_argument(
        "--models",
        metavar="DIR",
        default=None,
        help="a BOP models folder to use instead of the built-in objects "
        "(e.g. ../shared/data/lmo/models); copied into OUT_ROOT/models and models_eval",
    )
    parser.add_argument(
        "--objects",
        nargs="+",
        default=None,
        metavar="OBJ",
        help="subset: built-in names (figure mug plate crate bottle drill) or, with --models, obj_ids",
    )
    parser.add_argument(
        "--pose-distribution",
        default="upright",
        choices=("upright", "uniform"),
        help="upright: standing on a support, camera above (LineMod-like; default); uniform: uniform SO(3) rotations",
    )
    parser.add_argument(
        "--scene-recipe",
        default="room",
        choices=("room", "plane", "room_procedural", "room_plain_light", "room_no_camera_effects"),
        help="upright training scenes: room (default; photo-textured room, distractors, random "
        "light colour and materials, camera effects, JPEG 70-95), plane (generator version 1: "
        "one procedural plane), or the room with one part turned off (for ablations)",
    )
    parser.add_argument(
        "--backgrounds",
        metavar="DIR",
        default=None,
        help="photo bank of the room recipes: any folder of JPG/PNG photographs (e.g. VOC's "
        "JPEGImages); default: the public-domain / CC0 photos that ship with scikit-image "
        "and scikit-learn",
    )
    parser.add_argument(
        "--twin",
        metavar="ROOT",
        default=None,
        help="instead of a dataset: the synthetic twin of ROOT's --split (a BOP dataset root, "
        "e.g. ../shared/data/lmo): every image's annotated objects at their ground-truth "
        "poses, K and ids, re-rendered in a room of --scene-recipe",
    )
    parser.add_argument("--split", default="test", help="with --twin: the split of ROOT to re-render (default test)")
    parser.add_argument(
        "--sequence",
        type=int,
        metavar="N",
        default=None,
        help="instead of a dataset: a video of N frames along a smooth camera path through one room-recipe "
        "scene (objects passing behind posts), as a BOP test split with ground truth per frame "
        "(data_prep.sequence; --objects default: figure mug); for cvml track and cvml evaluate",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from data_prep import synth  # imports pyrender: only when this command runs

    if args.sequence is not None:
        if args.twin is not None:
            raise ValueError("give either --sequence or --twin, not both")
        from data_prep import sequence

        made = sequence.generate_sequence(
            args.out_root,
            args.sequence,
            seed=args.seed,
            workers=args.workers,
            models_dir=args.models,
            objects=args.objects,
            backgrounds=args.backgrounds,
            progress=not args.no_progress,
        )
        visible = ", ".join(f"obj {o}: {n}" for o, n in made["visible"].items())
        print(
            f"sequence -> {made['scene_dir']}: {made['frames']} frames "
            f"({'rendered' if made['rendered'] else 'already there'}), frames >= 10 % visible: {visible}; "
            f"{made['seconds']:.1f} s"
        )
        return 0
    if args.twin is not None:
        from data_prep import twin

        made = twin.generate_twin(
            args.out_root,
            args.twin,
            split=args.split,
            seed=args.seed,
            workers=args.workers,
            scene_recipe=args.scene_recipe,
            backgrounds=args.backgrounds,
            progress=not args.no_progress,
        )
        print(
            f"twin of {made['source']}/{made['split']} -> {made['root']}: {made['scenes']} scenes "
            f"({made['rendered']} rendered), {made['seconds']:.1f} s"
        )
        return 0
    summary = synth.generate(
        args.out_root,
        preset=args.preset,
        seed=args.seed,
        workers=args.workers,
        models_dir=args.models,
        objects=args.objects,
        pose_distribution=args.pose_distribution,
        scene_recipe=args.scene_recipe,
        backgrounds=args.backgrounds,
        progress=not args.no_progress,
    )
    print(synth.format_summary(summary))
    return 0
