"""The photo bank: real photographs and textures for the walls, floors and distractors of scenes.

`PhotoBank.from_dir(DIR)` takes every JPG/PNG under DIR (a user points it at Pascal VOC's
JPEGImages or COCO, as the AAE and CosyPose do); `PhotoBank.default()` is built from the
photographs and textures that ship inside packages from the registry under permissive licences
(`DEFAULT_PHOTOS`: scikit-image's bundled data, public domain / CC0, and scikit-learn's two
sample photos, CC BY 2.0; the README credits each). `patch()` stretches a small bank: random
crops, scales, flips, quarter turns, colour shifts and mirrored tiling, so no two walls look alike.
Nothing is downloaded.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cvmljax.core import images

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
MAX_SIDE = 1024  # larger photos are shrunk on load: walls are drawn at a few hundred pixels at most

# (package, path inside it, licence as its own documentation states it). Grey images are tinted
# by patch(); astronaut, chelsea, coffee, hubble, ihc, retina, rocket are colour photographs.
DEFAULT_PHOTOS = (
    ("skimage", "data/astronaut.png", "public domain (NASA)"),
    ("skimage", "data/brick.png", "CC0 (CC0Textures, Bricks25)"),
    ("skimage", "data/camera.png", "CC0 (Lav Varshney)"),
    ("skimage", "data/chelsea.png", "CC0 (Stefan van der Walt)"),
    ("skimage", "data/clock_motion.png", "public domain (Stefan van der Walt)"),
    ("skimage", "data/coffee.png", "CC0 (Rachel Michetti)"),
    ("skimage", "data/coins.png", "no known copyright restrictions (Brooklyn Museum)"),
    ("skimage", "data/grass.png", "CC0 (CC0Textures)"),
    ("skimage", "data/gravel.png", "CC0 (CC0Textures, Gravel04)"),
    ("skimage", "data/hubble_deep_field.jpg", "public domain (NASA)"),
    ("skimage", "data/ihc.png", "no known copyright restrictions"),
    ("skimage", "data/retina.jpg", "CC0 (Mikael Haggstrom)"),
    ("skimage", "data/rocket.jpg", "public domain (SpaceX)"),
    ("skimage", "data/text.png", "public domain"),
    ("sklearn", "datasets/images/china.jpg", "CC BY 2.0 (scikit-learn sample image)"),
    ("sklearn", "datasets/images/flower.jpg", "CC BY 2.0 (scikit-learn sample image)"),
)


class PhotoBankError(ValueError):
    """A photo bank that cannot be built: one line naming the folder or file."""


def _package_dir(name: str) -> Path | None:
    """A package's folder without importing it (scikit-image's import is slow and not needed)."""
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations)))


def default_photo_paths() -> list[Path]:
    """The files of DEFAULT_PHOTOS that this environment has."""
    paths = []
    for package, relative, _licence in DEFAULT_PHOTOS:
        folder = _package_dir(package)
        if folder is not None and (folder / relative).is_file():
            paths.append(folder / relative)
    return paths


def _load(path: Path) -> np.ndarray:
    rgb = images.read_rgb(path, allow_gray=True)
    scale = MAX_SIDE / max(rgb.shape[:2])
    if scale < 1.0:
        rgb = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return rgb


@dataclass(frozen=True)
class PhotoBank:
    """Decoded photographs, RGB uint8, each at most MAX_SIDE px on its longer side."""

    photos: tuple[np.ndarray, ...]
    names: tuple[str, ...]

    @classmethod
    def from_paths(cls, paths) -> PhotoBank:
        paths = sorted(Path(p) for p in paths)
        return cls(tuple(_load(p) for p in paths), tuple(p.name for p in paths))

    @classmethod
    def from_dir(cls, folder) -> PhotoBank:
        """Every JPG/PNG under folder (recursively); an unreadable one is an error naming it."""
        folder = Path(folder)
        if not folder.is_dir():
            raise PhotoBankError(f"--backgrounds {folder}: not a folder; expected a folder of JPG/PNG photographs")
        paths = [p for p in folder.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file()]
        if not paths:
            raise PhotoBankError(f"--backgrounds {folder}: no .jpg/.jpeg/.png file in it")
        return cls.from_paths(paths)

    @classmethod
    def default(cls) -> PhotoBank:
        paths = default_photo_paths()
        if not paths:
            raise PhotoBankError(
                "the default photo bank needs scikit-image's bundled data (pip install scikit-image) or "
                "--backgrounds DIR"
            )
        return cls.from_paths(paths)

    def patch(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        """A new height x width RGB uint8 image cut from a random photo of the bank."""
        photo = self.photos[int(rng.integers(len(self.photos)))]
        tiles = int(rng.choice([1, 1, 1, 2, 3]))  # mirrored tiling: a floor of repeated planks or stones
        tile = _random_crop(rng, photo, max(8, height // tiles), max(8, width // tiles))
        if tiles > 1:
            row = np.concatenate([tile if i % 2 == 0 else tile[:, ::-1] for i in range(tiles)], axis=1)
            tile = np.concatenate([row if i % 2 == 0 else row[::-1] for i in range(tiles)], axis=0)
            tile = cv2.resize(tile, (width, height), interpolation=cv2.INTER_LINEAR)
        return _colour_shift(rng, tile)


def _random_crop(rng, photo: np.ndarray, height: int, width: int) -> np.ndarray:
    """A crop of 20-100 % of the photo's shorter side, flipped / turned at random, resized."""
    if rng.random() < 0.5:
        photo = photo[:, ::-1]
    if rng.random() < 0.5:
        photo = np.rot90(photo, int(rng.integers(1, 4)))
    h, w = photo.shape[:2]
    side = rng.uniform(0.2, 1.0) * min(h, w)
    aspect = width / height * np.exp(rng.uniform(-0.2, 0.2))
    ch, cw = int(min(h, side / np.sqrt(aspect))), int(min(w, side * np.sqrt(aspect)))
    ch, cw = max(ch, 2), max(cw, 2)
    y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    crop = np.ascontiguousarray(photo[y : y + ch, x : x + cw])
    return cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA if ch > height else cv2.INTER_LINEAR)


def _colour_shift(rng, rgb: np.ndarray) -> np.ndarray:
    """Per-channel gain, gamma and desaturation; grey photos get a random tint."""
    img = rgb.astype(np.float32) / 255.0
    grey = np.ptp(img.reshape(-1, 3).mean(axis=0)) < 1e-3 and np.allclose(img[..., 0], img[..., 1])
    gain = rng.uniform(0.4, 1.2, 3) if grey else rng.uniform(0.75, 1.25, 3)
    img = img ** rng.uniform(0.7, 1.4)
    mean = img.mean(axis=2, keepdims=True)
    img = mean + rng.uniform(0.5, 1.2) * (img - mean)
    img = img * (gain * rng.uniform(0.6, 1.2)).astype(np.float32)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
