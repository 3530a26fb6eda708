"""The one image reader: an image file -> uint8 (H, W, 3) RGB, or ImageError naming the file.

OpenCV decodes what it can of a damaged file and only warns ("Premature end of JPEG file"),
handing back an image whose missing part is grey; so the file's end is checked first: a JPEG
must end with its EOI marker (FF D9), a PNG with its IEND chunk. RGBA drops the alpha channel;
a 16-bit or single-channel image is refused (a grey image is accepted where `allow_gray`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"
_PNG_START = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


class ImageError(ValueError):
    """An image file that is missing, truncated, corrupt, or not 8-bit RGB, in one line."""


def _check_complete(path: Path, data: bytes) -> None:
    # Some writers pad a JPEG after EOI; a few trailing bytes past the marker are allowed.
    if data.startswith(_JPEG_START) and _JPEG_END not in data[-64:]:
        raise ImageError(f"{path}: truncated or corrupt JPEG (no end-of-image marker)")
    if data.startswith(_PNG_START) and not data.rstrip(b"\0").endswith(_PNG_END):
        raise ImageError(f"{path}: truncated or corrupt PNG (no IEND chunk)")


def _decode(path) -> np.ndarray:
    """The image file as OpenCV decodes it (any depth and channel count), or a one-line ImageError."""
    import cv2  # only the readers of images need OpenCV

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: no such image file")
    data = path.read_bytes()
    if not data:  # cv2.imdecode asserts on an empty buffer instead of returning None
        raise ImageError(f"{path}: empty file (0 bytes), not an image")
    _check_complete(path, data)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(f"{path}: not a readable image (OpenCV could not decode it)")
    return image


def read_rgb(path, *, allow_gray: bool = False) -> np.ndarray:
    """An 8-bit image file (PNG, JPEG, ...) as uint8 (H, W, 3) RGB.

    allow_gray: a single-channel 8-bit image is returned with its channel repeated three times
    (previews of grey datasets); otherwise it is refused like any non-RGB image.
    """
    image = _decode(path)
    channels = 1 if image.ndim == 2 else image.shape[2]
    if channels == 1 and allow_gray and image.dtype == np.uint8:
        return np.ascontiguousarray(np.repeat(image.reshape(image.shape[:2] + (1,)), 3, axis=2))
    if image.dtype != np.uint8 or channels not in (3, 4):
        raise ImageError(f"{path}: expected an 8-bit RGB image, got {image.dtype} with {channels} channel(s)")
    return np.ascontiguousarray(image[:, :, 2::-1])


def read_mask(path) -> np.ndarray:
    """A mask PNG (BOP's mask / mask_visib: 0 background, 255 object) as uint8 (H, W); of a
    3- or 4-channel file its first channel. The one reader of masks (prep, the occluded copies)."""
    image = _decode(path)
    if image.dtype != np.uint8:
        raise ImageError(f"{path}: expected an 8-bit mask, got {image.dtype}")
    return np.ascontiguousarray(image if image.ndim == 2 else image[:, :, 0])
