"""The one table of named presets: each name bundles how much to render (synth), the autoencoder
(whose input size is the crop size that prep cuts), the read-out heads and, for `cvml demo`, the
rest of the run. Every command's `--preset NAME` takes its part of the same row, so
`cvml train-ae --preset lmo` trains what `cvml demo --preset lmo` trains.

Plain data (no jax): the command line reads its choices from here. A row need not have every
part: `paper` is the paper's networks and schedules, trained on BOP's renders (no synth part of
ours), `full` only a dataset size.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

from cvmljax.core import config as ae_config
from cvmljax.core import heads_config
from cvmljax.core.config import AEConfig, ConfigError
from cvmljax.core.heads_config import HeadsConfig

PARTS = ("synth", "ae", "heads", "demo")


class PresetError(ConfigError):
    """An unknown preset name, or one without the part a command needs, in one line."""


@dataclass(frozen=True)
class SynthPreset:
    """How much to generate (`cvml synth`, data_prep.synth); image counts per split."""

    name: str
    train_scenes: int  # train_pbr scenes
    images_per_scene: int  # images per train_pbr and test_lmo scene
    objects_per_image: tuple[int, int]  # train_pbr: annotated objects per image, inclusive range
    test_images_per_object: int  # LineMod-like test images per object (one scene each)
    test_lmo_scenes: int  # LM-O-like scenes, every object in each image
    instances_per_object: int = 1  # train_pbr: copies of each chosen object per image (BOP allows several)


@dataclass(frozen=True)
class DemoRun:
    """What `cvml demo` runs besides the synth, autoencoder and heads parts."""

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


@dataclass(frozen=True)
class Preset:
    """One row of the table: its parts (None where it has none)."""

    name: str
    synth: SynthPreset | None = None
    ae: Callable[..., AEConfig] | None = None  # ae(arch="base"): the per-object autoencoder
    heads: Callable[[], HeadsConfig] | None = None
    demo: DemoRun | None = None

    @property
    def crop_size(self) -> int | None:
        """The prep part: crops and targets are cut at the autoencoder's input size."""
        return None if self.ae is None else self.ae().model.image_size


# ---------------------------------------------------------------------------- the autoencoders


def _demo_ae(arch: str = "base") -> AEConfig:
    # 32 px crops cost 2.5x less per step than 64 px, which buys 84 epochs instead of 12 (docs/experiments.md,
    # the demo preset). The lr stays constant and anneals over the last 17 epochs: validation losses a
    # little below the plateau controller's and well below a cosine over the whole run; they still
    # fall at 90 epochs (60 -> 72 -> 90: 40.0 -> 37.4 -> 34.3 for the figure, three objects then).
    return ae_config.with_overrides(
        ae_config.demo(arch), "model.image_size=32", "train.max_epochs=84", "train.lr_schedule=constant_cosine"
    )


def _tiny_ae(arch: str = "base") -> AEConfig:
    return ae_config.with_overrides(ae_config.tiny(arch), "train.max_epochs=2", "train.batch_size=2")


# ---------------------------------------------------------------------------------- the heads


def _size_ratio_heads() -> HeadsConfig:
    # The size-ratio depth read-out (docs/method.md, Heads and KNN): on the validation crops of our
    # renders it beats the reference's KNN; the reference stays one `--set heads.depth_readout=reference` away.
    return heads_config.with_overrides(heads_config.demo(), "heads.depth_readout=size_ratio")


def _real_image_heads() -> HeadsConfig:
    # The lmo presets' heads: the size-ratio depth, and the rotation MLP also fitted on 4 augmented
    # copies of each training crop with the object over a photo patch (docs/method.md, Heads and
    # KNN). Measured paired on the 8 LM-O objects' 45-epoch autoencoders (docs/experiments.md, Read-outs and heads):
    # synthetic validation level (19.1 -> 19.0 degrees), its augmented copies 36.3 -> 30.4, the
    # real images 41.6 -> 34.9 degrees and AR_MSPD 0.404 -> 0.438; ~1.5 more minutes per object.
    # The centre MLP and the depth KNN also fit on 4 such copies that keep their boxes
    # (augmented_translation), measured the same way: real AP(ADD(S)) 4.85 -> 10.94 %, AR_MSSD
    # 0.145 -> 0.191, translation 57.4 -> 43.3 mm; synthetic validation AP 31.8 -> 32.9 %.
    return heads_config.with_overrides(
        _size_ratio_heads(),
        "heads.augmented_copies=4",
        "heads.augmented_background_prob=1.0",
        "heads.augmented_translation=true",
    )


# ---------------------------------------------------------------------------------- the table

# Real LM-O (`--real-lmo`): all 8 objects on ~1,600 room-recipe crops each (twice medium's
# images with 5-8 of the objects in each, as BOP's LM PBR images hold every object: ~2,000
# training instances per object; small synthetic test splits), the real-image augmentation,
# 45 epochs, the size-ratio depth, the rotation MLP on copies over photo patches; 77 minutes on
# 2 CPU cores from a clean clone before the copies (+~1.5 per object with them), and ~2x as long
# on a slower host (docs/results.md, Real LM-O images).
_LMO = Preset(
    "lmo",
    synth=SynthPreset(
        "lmo",
        train_scenes=96,
        images_per_scene=25,
        objects_per_image=(5, 8),
        test_images_per_object=10,
        test_lmo_scenes=1,
    ),
    ae=ae_config.lmo,
    heads=_real_image_heads,
    demo=DemoRun(
        multi_max_epochs=1,
        tsne_per_object=150,
        notes=(
            "Trained only on renders of the LM-O meshes (room recipe), evaluated on real "
            "LM-O images with ground-truth boxes.",
        ),
    ),
)


_ROWS = (
    # The paper's networks and schedules (docs/method.md): 128 px CVML-base, batch 128, the heads'
    # AdamW with plateau patience 1000; the paper trained them on BOP's PBR renders.
    Preset("paper", ae=ae_config.paper, heads=heads_config.paper),
    # Two objects of genus 0 and 1 (figure, mug), one autoencoder per CPU core side by side
    # (cvmljax.run.ae_pool): a third object (the plate, genus 2) trained after them on both cores, which
    # took the demo to 16-17 minutes when this shared machine ran slow; its time went to more crops
    # of these two (four copies per image, ~1,380 each). Within 15 CPU minutes fewer objects with
    # more crops each beat more objects with fewer. No symmetric object: random rotations score
    # 35-50 % ADD-S on the crate, which buried the headline (the medium and bench presets keep it
    # and the bottle). Synth: four copies of each object in each training image (objects_per_image
    # (3, 3) takes every object there is, both) from 400 room-recipe images (a room costs more to
    # render than its objects); 100 test crops per object on each test split: one crop is one
    # point, not ten (rendering and scoring them costs seconds).
    Preset(
        "demo",
        synth=SynthPreset(
            "demo",
            train_scenes=16,
            images_per_scene=25,
            objects_per_image=(3, 3),
            test_images_per_object=100,
            test_lmo_scenes=4,
            instances_per_object=4,
        ),
        ae=_demo_ae,
        heads=_size_ratio_heads,
        demo=DemoRun(multi_max_epochs=3, tsne_per_object=150, synth_objects=("figure", "mug"), track_frames=60),
    ),
    # Three times the data of "demo" on every object: 22 minutes for the 8 LM-O objects on 2 cores.
    # The demo's test splits (100 crops per object on each), three times its training images (each
    # scene is seeded on its own, so the training images do not depend on the test sizes); the
    # 64 px quarter-width net, the reference's depth KNN.
    Preset(
        "medium",
        synth=SynthPreset(
            "medium",
            train_scenes=48,
            images_per_scene=25,
            objects_per_image=(3, 6),
            test_images_per_object=100,
            test_lmo_scenes=4,
        ),
        ae=ae_config.demo,
        heads=heads_config.demo,
        demo=DemoRun(multi_max_epochs=3, tsne_per_object=150),
    ),
    # 10,000+ crops for each of two objects (figure and mug) from 3,700 images (three copies of
    # each object per image), 200 LineMod-like and 100 LM-O-like test images per object; the demo's
    # net trained 16 epochs at most: the data the paper's read-out comparison needs, within 90
    # minutes on 2 CPU cores.
    Preset(
        "bench",
        synth=SynthPreset(
            "bench",
            train_scenes=74,
            images_per_scene=50,
            objects_per_image=(2, 2),
            test_images_per_object=200,
            test_lmo_scenes=2,
            instances_per_object=3,
        ),
        ae=ae_config.bench,
        heads=heads_config.demo,
        demo=DemoRun(
            multi_max_epochs=1,
            tsne_per_object=200,
            synth_objects=("figure", "mug"),
            learning_curve=(100, 300, 1000, 3000),
            notes=(
                "10,000+ crops per object for two objects; the learning curve refits the "
                "heads on subsets of one autoencoder's training latents.",
            ),
        ),
    ),
    _LMO,
    # The lmo preset at the paper's size for a user with a GPU: 128 px full-width CVML-base,
    # 8,000 training images (3.3x lmo's, ~5,400 training instances per object: render them on a
    # many-core machine, ~1 room image per core-second), 200 epochs at most. Not run here (no GPU
    # was lent to this project); synth and prep run on the CPU cores.
    dataclasses.replace(
        _LMO,
        name="lmo-gpu",
        synth=dataclasses.replace(_LMO.synth, name="lmo-gpu", train_scenes=320),
        ae=ae_config.lmo_gpu,
        demo=dataclasses.replace(
            _LMO.demo,
            notes=(
                "The paper's 128 px CVML-base on renders of the LM-O meshes (room recipe), evaluated on "
                "real LM-O images with ground-truth boxes.",
            ),
        ),
    ),
    # A dataset size only: 6,000 training images with 3-6 objects each, for training the paper's
    # networks on renders of one's own meshes (README, "Your own objects").
    Preset(
        "full",
        synth=SynthPreset(
            "full",
            train_scenes=60,
            images_per_scene=100,
            objects_per_image=(3, 6),
            test_images_per_object=200,
            test_lmo_scenes=2,
        ),
    ),
    # The smallest run of every code path (tests, `cvml demo --preset tiny`).
    Preset(
        "tiny",
        synth=SynthPreset(
            "tiny",
            train_scenes=2,
            images_per_scene=3,
            objects_per_image=(4, 6),
            test_images_per_object=2,
            test_lmo_scenes=1,
        ),
        ae=_tiny_ae,
        heads=heads_config.tiny,
        demo=DemoRun(
            multi_max_epochs=1,
            tsne_per_object=20,
            synth_objects=("figure", "mug", "plate", "crate"),  # every object in every room image: >= 4 crops each
            overlays=False,
            learning_curve=(3,),
            track_frames=4,
        ),
    ),
)
PRESETS: dict[str, Preset] = {p.name: p for p in _ROWS}


def names(part: str) -> tuple[str, ...]:
    """The presets that have a part (PARTS), in the table's order: a command's --preset choices."""
    if part not in PARTS:
        raise PresetError(f"preset part {part!r}: expected one of {PARTS}")
    return tuple(name for name, p in PRESETS.items() if getattr(p, part) is not None)


def preset(name: str, part: str) -> Preset:
    """The row `name`, which must have `part`; else a one-line PresetError listing the names that do."""
    valid = names(part)
    if name not in valid:
        raise PresetError(f"--preset {name!r}: expected one of {list(valid)} (the presets with a {part} part)")
    return PRESETS[name]
