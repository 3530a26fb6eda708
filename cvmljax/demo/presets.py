"""The demo's presets: how big each stage of `cvml demo` is, by name."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from cvmljax.core import config as ae_config
from cvmljax.pose import heads as heads_lib


class DemoError(ValueError):
    """A demo that cannot run as asked, in one line."""


@dataclass(frozen=True)
class DemoPreset:
    """How big each stage of the demo is."""

    name: str
    synth_preset: str  # data_prep.synth preset
    ae: Callable[[], ae_config.AEConfig]  # per-object autoencoder
    heads: Callable[[], heads_lib.HeadsConfig]
    multi_max_epochs: int  # epochs of the multi-object autoencoder (t-SNE study)
    tsne_per_object: int  # test latents per object in the t-SNE plot, at most
    synth_objects: tuple[str, ...] | None = None  # built-in objects (None: all)
    overlays: bool = True
    notes: tuple[str, ...] = field(default=())
    learning_curve: tuple[int, ...] = ()  # heads refitted on this many crops per object (cvmljax.run.learning_curve)
    scene_recipe: str = "room"  # data_prep.synth scene recipe of the training images
    # Frames of the synthetic sequence the demo ends with (cvml synth --sequence, then cvml track
    # with the ground-truth boxes and --smooth); 0: none. Not with --real-lmo.
    track_frames: int = 0


def _demo_ae() -> ae_config.AEConfig:
    # 32 px crops cost 2.5x less per step than 64 px, which buys 84 epochs instead of 12 (docs/experiments.md,
    # the demo preset). The lr stays constant and anneals over the last 17 epochs: validation losses a
    # little below the plateau controller's and well below a cosine over the whole run; they still
    # fall at 90 epochs (60 -> 72 -> 90: 40.0 -> 37.4 -> 34.3 for the figure, three objects then).
    return ae_config.with_overrides(
        ae_config.demo(), "model.image_size=32", "train.max_epochs=84", "train.lr_schedule=constant_cosine"
    )


def _size_ratio_heads() -> heads_lib.HeadsConfig:
    # The size-ratio depth read-out (docs/method.md, Heads and KNN): on the validation crops of our
    # renders it beats the reference's KNN; the reference stays one `--set heads.depth_readout=reference` away.
    return heads_lib.with_overrides(heads_lib.demo(), "heads.depth_readout=size_ratio")


def _real_image_heads() -> heads_lib.HeadsConfig:
    # The lmo presets' heads: the size-ratio depth, and the rotation MLP also fitted on 4 augmented
    # copies of each training crop with the object over a photo patch (docs/method.md, Heads and
    # KNN). Measured paired on the 8 LM-O objects' 45-epoch autoencoders (docs/experiments.md, Read-outs and heads):
    # synthetic validation level (19.1 -> 19.0 degrees), its augmented copies 36.3 -> 30.4, the
    # real images 41.6 -> 34.9 degrees and AR_MSPD 0.404 -> 0.438; ~1.5 more minutes per object.
    # The centre MLP and the depth KNN also fit on 4 such copies that keep their boxes
    # (augmented_translation), measured the same way: real AP(ADD(S)) 4.85 -> 10.94 %, AR_MSSD
    # 0.145 -> 0.191, translation 57.4 -> 43.3 mm; synthetic validation AP 31.8 -> 32.9 %.
    return heads_lib.with_overrides(
        _size_ratio_heads(),
        "heads.augmented_copies=4",
        "heads.augmented_background_prob=1.0",
        "heads.augmented_translation=true",
    )


def _tiny_ae() -> ae_config.AEConfig:
    return ae_config.with_overrides(ae_config.tiny(), "train.max_epochs=2", "train.batch_size=2")


PRESETS = {
    # Two objects of genus 0 and 1 (figure, mug), one autoencoder per CPU core side by side
    # (cvmljax.run.ae_pool): a third object (the plate, genus 2) trained after them on both cores, which
    # took the demo to 16-17 minutes when this shared machine ran slow; its time went to more crops
    # of these two (four copies per image, ~1,380 each). Within 15 CPU minutes fewer objects with
    # more crops each beat more objects with fewer. No symmetric object: random rotations score
    # 35-50 % ADD-S on the crate, which buried the headline (the medium and bench presets keep it
    # and the bottle).
    "demo": DemoPreset(
        "demo",
        synth_preset="demo",
        ae=_demo_ae,
        heads=_size_ratio_heads,
        multi_max_epochs=3,
        tsne_per_object=150,
        synth_objects=("figure", "mug"),
        track_frames=60,
    ),
    # Three times the data of "demo" on every object: 22 minutes for the 8 LM-O objects on 2 cores.
    "medium": DemoPreset(
        "medium",
        synth_preset="medium",
        ae=ae_config.demo,
        heads=heads_lib.demo,
        multi_max_epochs=3,
        tsne_per_object=150,
    ),
    # 10,000+ crops for each of two objects (figure and mug), the demo's net trained 16 epochs at
    # most: the data the paper's read-out comparison needs, within 90 minutes on 2 CPU cores.
    "bench": DemoPreset(
        "bench",
        synth_preset="bench",
        ae=ae_config.bench,
        heads=heads_lib.demo,
        multi_max_epochs=1,
        tsne_per_object=200,
        synth_objects=("figure", "mug"),
        learning_curve=(100, 300, 1000, 3000),
        notes=(
            "10,000+ crops per object for two objects; the learning curve refits the "
            "heads on subsets of one autoencoder's training latents.",
        ),
    ),
    # Real LM-O (`--real-lmo`): all 8 objects on ~1,600 room-recipe crops each, the real-image
    # augmentation, 45 epochs, the size-ratio depth, the rotation MLP on copies over photo patches;
    # 77 minutes on 2 CPU cores from a clean clone before the copies (+~1.5 per object with them), and
    # ~2x as long on a slower host (docs/results.md, Real LM-O images).
    "lmo": DemoPreset(
        "lmo",
        synth_preset="lmo",
        ae=ae_config.lmo,
        heads=_real_image_heads,
        multi_max_epochs=1,
        tsne_per_object=150,
        notes=(
            "Trained only on renders of the LM-O meshes (room recipe), evaluated on real "
            "LM-O images with ground-truth boxes.",
        ),
    ),
    # The lmo preset at the paper's size for a user with a GPU: 128 px full-width CVML-base,
    # 8,000 training images (~5,400 crops per object), 200 epochs at most. Not run here (no GPU
    # was lent to this project); synth and prep run on the CPU cores.
    "lmo-gpu": DemoPreset(
        "lmo-gpu",
        synth_preset="lmo-gpu",
        ae=ae_config.lmo_gpu,
        heads=_real_image_heads,
        multi_max_epochs=1,
        tsne_per_object=150,
        notes=(
            "The paper's 128 px CVML-base on renders of the LM-O meshes (room recipe), evaluated on "
            "real LM-O images with ground-truth boxes.",
        ),
    ),
    "tiny": DemoPreset(
        "tiny",
        synth_preset="tiny",
        ae=_tiny_ae,
        heads=heads_lib.tiny,
        multi_max_epochs=1,
        tsne_per_object=20,
        synth_objects=("figure", "mug", "plate", "crate"),  # every object in every room image: >= 4 crops each
        overlays=False,
        learning_curve=(3,),
        track_frames=4,
    ),
}
