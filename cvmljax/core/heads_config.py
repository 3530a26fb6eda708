"""The pose heads' config (cvmljax.pose.heads trains them) and the read-outs' names: plain data, so
that the presets table (cvmljax.core.presets), the pictures (cvmljax.viz) and the command line read
them without importing jax."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cvmljax.core.config import apply_overrides

# The depth KNN's kinds (cvmljax.pose.knn, cvmljax.pose.readout.depth_features): the reference's
# [mu, w, h, s] neighbours, and ours, the size ratio (docs/method.md, Heads and KNN).
DEPTH_READOUTS = ("reference", "size_ratio")
# The rotation read-outs compared in every report (cvmljax.pose.readout); all share one translation estimate.
READOUTS = ("cvml", "codebook", "chance", "mean_rotation")
# The read-outs that are methods: a predictor serves them, BOP results files are written for
# them; "chance" and "mean_rotation" are baselines, scored in the reports only.
METHOD_READOUTS = ("cvml", "codebook")


class HeadsError(ValueError):
    """Bad input to the heads (shapes, non-finite values, a config mismatch), in one line."""


@dataclass(frozen=True)
class HeadsConfig:
    """Training schedule of both MLP heads; `paper()` holds the numbers of docs/method.md, Heads and KNN."""

    learning_rate: float = 1e-3  # AdamW initial learning rate (reference: 1e-3)
    b1: float = 0.9  # AdamW beta1 (PyTorch default)
    b2: float = 0.999  # AdamW beta2 (PyTorch default)
    eps: float = 1e-8  # AdamW epsilon, added to sqrt(v_hat) (PyTorch default)
    weight_decay: float = 1e-2  # decoupled weight decay, PyTorch's default (optax's is 1e-4)
    plateau_factor: float = 0.5  # lr multiplier when the validation loss plateaus
    plateau_patience: int = 1000  # epochs without a relative improvement before the lr drops
    plateau_threshold: float = 1e-4  # relative improvement that counts (PyTorch 'rel' mode)
    plateau_min_delta: float = 1e-8  # PyTorch's eps: an lr change smaller than this is skipped
    lr_floor: float = 1e-7  # the lr never drops below this (PyTorch min_lr)
    early_stop_patience: int = 1000  # stop after this many epochs at the floor without a new best
    max_epochs: int = 100_000  # hard cap on full-batch epochs
    epochs_per_chunk: int = 1000  # epochs per jitted call; only sets progress-bar granularity
    standardize_inputs: bool = False  # z-score inputs with training stats (ours; reference: raw)
    symmetry_aware: bool = False  # rotation loss = min over the object's symmetries (ours; off = paper)
    depth_readout: str = "reference"  # the depth KNN's kind, cvmljax.pose.knn.DEPTH_READOUTS (reference = paper)
    # The rotation MLP also fits on this many augmented copies of each training crop's latent
    # (cvmljax.training.augmented_latents; ours, 0 = the paper's clean latents only).
    augmented_copies: int = 0
    # > 0: in those copies the object is pasted over one of the shards' photo patches with this
    # probability per crop (cvmljax.data.background), whatever the autoencoder trained with; 0: the
    # copies are exactly the autoencoder's own training input (ours).
    augmented_background_prob: float = 0.0
    # True: the translation read-outs (the centre MLP and the depth KNN, which read the crop's box)
    # also fit on as many copies, drawn the same way but with the window's shift and scale left
    # out, so that every copy keeps its crop's box (ours; False: clean latents only, the paper's).
    augmented_translation: bool = False
    # > 0: the translation read-outs also fit on this many copies whose object an occluder cut from
    # one side, so that its visible box shrank, each cut anew around that box from its training image
    # at full resolution (cvmljax.data.occlusion; needs the images and mask_visib PNGs; ours, 0: none).
    augmented_occluded_copies: int = 0

    def __post_init__(self):
        for name in ("plateau_patience", "early_stop_patience", "max_epochs", "epochs_per_chunk"):
            if getattr(self, name) < 1:
                raise HeadsError(f"HeadsConfig.{name}: expected a positive integer, got {getattr(self, name)}")
        if not 0.0 < self.plateau_factor < 1.0:
            raise HeadsError(f"HeadsConfig.plateau_factor: expected 0 < factor < 1, got {self.plateau_factor}")
        if self.augmented_copies < 0:
            raise HeadsError(f"HeadsConfig.augmented_copies: expected an integer >= 0, got {self.augmented_copies}")
        if not 0.0 <= self.augmented_background_prob <= 1.0:
            raise HeadsError(
                f"HeadsConfig.augmented_background_prob: expected a probability in [0, 1], "
                f"got {self.augmented_background_prob}"
            )
        if self.augmented_occluded_copies < 0:
            raise HeadsError(
                f"HeadsConfig.augmented_occluded_copies: expected an integer >= 0, got {self.augmented_occluded_copies}"
            )
        if self.augmented_background_prob > 0 and self.augmented_copies == 0:
            raise HeadsError("HeadsConfig.augmented_background_prob: needs augmented_copies > 0 (the copies it draws)")
        if self.augmented_translation and self.augmented_copies == 0:
            raise HeadsError(
                "HeadsConfig.augmented_translation: needs augmented_copies > 0 (how many copies to fit on)"
            )
        if self.depth_readout not in DEPTH_READOUTS:
            raise HeadsError(f"HeadsConfig.depth_readout: expected one of {DEPTH_READOUTS}, got {self.depth_readout!r}")
        if not 0.0 < self.lr_floor <= self.learning_rate:
            raise HeadsError(f"HeadsConfig.lr_floor: expected 0 < floor <= learning_rate, got {self.lr_floor}")


def paper() -> HeadsConfig:
    """docs/method.md, Heads and KNN: AdamW 1e-3, plateau 0.5 / 1000 / floor 1e-7, stop 1000, at most 100,000 epochs."""
    return HeadsConfig()


def demo() -> HeadsConfig:
    """The paper's schedule with patience and cap cut 5-16x: a few hundred training latents per
    object converge in a few thousand full-batch epochs (seconds on a CPU)."""
    return HeadsConfig(
        plateau_patience=200, early_stop_patience=300, lr_floor=1e-6, max_epochs=6000, epochs_per_chunk=500
    )


def tiny() -> HeadsConfig:
    """Seconds on a CPU, for tests: short patience, a few thousand epochs at most."""
    return HeadsConfig(
        learning_rate=1e-2,
        plateau_patience=20,
        early_stop_patience=30,
        lr_floor=1e-4,
        max_epochs=3000,
        epochs_per_chunk=500,
    )


def with_overrides(cfg: HeadsConfig, *items: str) -> HeadsConfig:
    """cfg with heads.FIELD=VALUE overrides ("heads.depth_readout=size_ratio"), the grammar of every
    command (cvmljax.core.config.apply_overrides); a bad item is a one-line HeadsError."""
    return apply_overrides({"heads": cfg}, items, error=HeadsError)["heads"]


def config_dict(cfg: HeadsConfig) -> dict:
    """The config as a plain dict (for a head file's meta)."""
    return dataclasses.asdict(cfg)
