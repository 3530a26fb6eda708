"""Frozen dataclass configs for the autoencoder, presets, and "section.field=value" overrides.

The autoencoder's parts of the presets are functions returning configs (big_vision's
`get_config`; the one table of named presets is cvmljax.core.presets): `paper()` is the paper's
setting (docs/method.md, Architectures; Training and augmentation), `demo()` a small net that
trains on a laptop CPU in minutes, `tiny()` the smallest thing that runs every code path (tests).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

ARCHS = ("base", "resnet18", "resnet34", "aae")
AUGMENT_PRESETS = ("paper", "real")  # cvmljax.data.augment (the reference's) and cvmljax.data.augment_real
# cvmljax.training.plateau (the reference's), and ours in cvmljax.training.train (cosine_lr, constant_cosine_lr):
# "cosine" over the whole run, "constant_cosine" constant and then a cosine over the last
# train.decay_fraction of it.
LR_SCHEDULES = ("plateau", "cosine", "constant_cosine")
DTYPES = ("float32", "bfloat16")
# Fields of earlier versions, dropped when a saved config (a run's config.json, a predictor) holds
# their one remaining value: train.background_kind chose "photos" or "clutter" (random shapes over the
# photo patch), measured no better on real images and retired (docs/experiments.md, Clutter backgrounds).
RETIRED_FIELDS = {"train": {"background_kind": "photos"}}


class ConfigError(ValueError):
    """A bad config value or override: one line naming the field and what was expected."""


@dataclass(frozen=True)
class ModelConfig:
    """The autoencoder's architecture (docs/method.md, Architectures)."""

    arch: str = "base"  # "base" (CVML-base), "resnet18" (CVML-18), "resnet34" (CVML-34), "aae"
    image_size: int = 128  # input and output side in px; a multiple of 32 in [32, 256]
    latent_dim: int = 128  # n, the size of mu and logvar
    width: float = 1.0  # channel multiplier: every conv width c becomes max(1, round(c * width))
    fast_decoder: bool = True  # upsample+5x5 conv computed as an exact 3x3 conv + depth-to-space
    dtype: str = "float32"  # compute dtype ("bfloat16" on accelerators); params stay float32

    def __post_init__(self):
        if self.arch not in ARCHS:
            raise ConfigError(f"model.arch: expected one of {ARCHS}, got {self.arch!r}")
        if self.dtype not in DTYPES:
            raise ConfigError(f"model.dtype: expected one of {DTYPES}, got {self.dtype!r}")
        if not (32 <= self.image_size <= 256 and self.image_size % 32 == 0):
            raise ConfigError(f"model.image_size: expected a multiple of 32 in [32, 256], got {self.image_size}")
        if self.latent_dim < 1:
            raise ConfigError(f"model.latent_dim: expected >= 1, got {self.latent_dim}")
        if not self.width > 0:
            raise ConfigError(f"model.width: expected > 0, got {self.width}")


@dataclass(frozen=True)
class TrainConfig:
    """Autoencoder training (docs/method.md, Training and augmentation)."""

    batch_size: int = 128  # images per step (global, over all devices)
    learning_rate: float = 1e-4  # AdamW initial learning rate
    b1: float = 0.9  # AdamW beta1
    b2: float = 0.999  # AdamW beta2
    eps: float = 1e-8  # AdamW epsilon
    weight_decay: float = 1e-2  # AdamW decoupled weight decay (PyTorch's default, not optax's)
    kl_weight: float = 0.1  # alpha of the ELBO; 0 = plain autoencoder, no sampling
    augment: bool = True  # online input augmentation (ColorJitter, blur, affine)
    augment_prob: float = 0.3  # probability of each augmentation, per sample
    random_erasing: bool = False  # RandomErasing after the others (tried and dropped by the paper)
    augment_preset: str = "paper"  # "paper": the reference's three at augment_prob; "real": augment_real's list
    background_prob: float = 0.0  # per sample: object pasted over a photo patch (cvmljax.data.background; ours)
    lr_schedule: str = "plateau"  # "plateau": the reference's; "cosine", "constant_cosine": ours (LR_SCHEDULES)
    decay_fraction: float = 0.2  # constant_cosine: the share of max_epochs (the last ones) that the cosine spans
    plateau_factor: float = 0.5  # lr multiplier when the validation loss plateaus
    plateau_patience: int = 30  # epochs without relative improvement before reducing the lr
    plateau_threshold: float = 1e-4  # relative improvement that counts as better
    lr_floor: float = 1e-6  # the lr never goes below this
    early_stop_patience: int = 30  # epochs without a new best, once at the floor, before stopping
    max_epochs: int = 1000  # hard limit on epochs
    seed: int = 0  # seeds init, shuffling, augmentation and sampling
    val_fraction: float = 0.1  # share of the crops held out for validation
    recon_grid_every: int = 5  # epochs between reconstruction-grid PNGs (0 = never)
    checkpoint_every_steps: int = 500  # steps between mid-epoch 'latest' checkpoints (0 = epoch ends only)
    # An epoch's end is saved once this long passed since the last save (0 = every epoch end);
    # the last epoch always is. A kill loses at most this much work: the resume replays it bitwise.
    checkpoint_every_seconds: float = 30.0

    def __post_init__(self):
        if self.augment_preset not in AUGMENT_PRESETS:
            raise ConfigError(f"train.augment_preset: expected one of {AUGMENT_PRESETS}, got {self.augment_preset!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"train.lr_schedule: expected one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if not 0.0 <= self.background_prob <= 1.0:
            raise ConfigError(f"train.background_prob: expected a probability in [0, 1], got {self.background_prob}")
        if not 0.0 < self.decay_fraction <= 1.0:
            raise ConfigError(f"train.decay_fraction: expected a fraction in (0, 1], got {self.decay_fraction}")
        if not self.checkpoint_every_seconds >= 0:
            raise ConfigError(f"train.checkpoint_every_seconds: expected >= 0, got {self.checkpoint_every_seconds}")


@dataclass(frozen=True)
class AEConfig:
    """Everything that defines one autoencoder training run."""

    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def paper(arch: str = "base") -> AEConfig:
    """The paper's setting: 128x128 input, n = 128, full width, batch 128, alpha 0.1."""
    return AEConfig(model=ModelConfig(arch=arch), train=TrainConfig())


def demo(arch: str = "base") -> AEConfig:
    """A quarter-width net on 64x64 crops: trains on a 2-core CPU in minutes, still learns.

    lr 1e-3 (the paper's 1e-4 is tuned for ~40k crops and 1000 epochs): on the demo's ~200
    crops per object it halves the validation loss reached in 30 epochs."""
    return AEConfig(
        model=ModelConfig(arch=arch, image_size=64, latent_dim=128, width=0.25),
        train=TrainConfig(
            batch_size=64,
            learning_rate=1e-3,
            max_epochs=30,
            plateau_patience=5,
            early_stop_patience=5,
            recon_grid_every=5,
        ),
    )


def bench(arch: str = "base") -> AEConfig:
    """The demo's net on 10,000+ crops per object (the demo's bench preset): with ~140 steps per
    epoch instead of ~5, 16 epochs at most, plateau and early stop sooner."""
    cfg = demo(arch)
    return dataclasses.replace(
        cfg,
        train=dataclasses.replace(
            cfg.train, max_epochs=16, plateau_patience=2, early_stop_patience=4, recon_grid_every=2
        ),
    )


def lmo(arch: str = "base") -> AEConfig:
    """The demo's net for real images (the demo's lmo preset): the "real" augmentation preset,
    trained on ~1,600 room-recipe crops per object for 45 epochs at most.

    45, not the demo's 30: at 30 epochs the synthetic validation loss was still falling (the ape
    214.7 -> 194.4 -> 170.1 per crop at 30 / 45 / 60 epochs). 45 keeps the whole run, synthesis
    included, within its 120 minutes on a 2-core CPU with room for a loaded machine (77 minutes
    idle from a clean clone; 60 epochs ~95). docs/results.md: Real LM-O images."""
    cfg = demo(arch)
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, augment_preset="real", max_epochs=45))


def lmo_gpu(arch: str = "base") -> AEConfig:
    """The paper's net for real images on an accelerator (the demo's lmo-gpu preset): 128 px,
    full width, batch 128, lr 1e-4, the "real" augmentation, 200 epochs at most on ~5,000 crops
    per object (the paper: 1000 on ~40,000). Not run on this project's CPU machines."""
    cfg = paper(arch)
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, augment_preset="real", max_epochs=200))


def tiny(arch: str = "base") -> AEConfig:
    """The smallest config that runs every code path: 32x32, width 1/16, n = 8 (tests)."""
    return AEConfig(
        model=ModelConfig(arch=arch, image_size=32, latent_dim=8, width=1 / 16),
        train=TrainConfig(batch_size=8, max_epochs=2, plateau_patience=1, early_stop_patience=1, recon_grid_every=1),
    )


def parse_value(text: str, kind, where: str):
    """`text` as a value of type `kind` (bool: 1/0, true/false, yes/no, on/off; int, float, str; a
    tuple of floats as a comma list), or a ConfigError naming `where`."""
    if typing.get_origin(kind) is tuple:
        try:
            return tuple(float(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise ConfigError(f"{where}: expected comma-separated numbers, got {text!r}") from None
    if kind is bool:
        lowered = text.strip().lower()
        if lowered in ("1", "true", "yes", "on"):
            return True
        if lowered in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{where}: expected a boolean (true/false), got {text!r}")
    if kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            raise ConfigError(f"{where}: expected {kind.__name__}, got {text!r}") from None
    if kind is str:
        return text
    raise ConfigError(f"{where}: cannot override a field of type {kind}")


def apply_overrides(sections: dict, items, *, error: type[Exception] = ConfigError) -> dict:
    """The one override grammar of every command, SECTION.FIELD=VALUE ("train.batch_size=32",
    "heads.max_epochs=77", "refine.depth_steps=21"), applied to frozen dataclasses by section name:
    returns {section: the dataclass with its fields replaced}. Values are parsed as the field's
    type (parse_value); a missing "=" or ".", an unknown section or field, or a bad value raises
    `error` in one line naming the item and the valid names. A config checked in __post_init__
    raises its own error for a value out of range."""
    changes: dict[str, dict[str, object]] = {name: {} for name in sections}
    example = next(iter(sections)) + "." + dataclasses.fields(next(iter(sections.values())))[0].name + "=..."
    for item in items:
        key, sep, text = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot:
            raise error(f"override {item!r}: expected SECTION.FIELD=VALUE, e.g. {example}")
        if section not in sections:
            raise error(f"override {item!r}: unknown section {section!r} (known: {', '.join(sections)})")
        hints = typing.get_type_hints(type(sections[section]))
        if name not in hints:
            known = ", ".join(f.name for f in dataclasses.fields(sections[section]))
            raise error(f"override {item!r}: unknown field {section}.{name} (known: {known})")
        try:
            changes[section][name] = parse_value(text.strip(), hints[name], f"{section}.{name}")
        except ConfigError as err:
            raise error(f"override {item!r}: {err}") from None
    return {name: dataclasses.replace(sub, **changes[name]) for name, sub in sections.items()}


def with_overrides(cfg: AEConfig, *overrides: str) -> AEConfig:
    """Returns `cfg` with "section.field=value" overrides applied (apply_overrides), e.g.
    "train.batch_size=32"; sections model and train."""
    return dataclasses.replace(
        cfg, **apply_overrides({f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}, overrides)
    )
