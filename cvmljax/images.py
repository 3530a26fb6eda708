"""The project's one image reader: RGB uint8 HxWx3 out, or a one-line error naming the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


class ImageError(ValueError):
    """An image file that cannot be used: one line naming it and what was expected."""


def _complete(path: Path, data: bytes) -> bool:
    """The file ends as its format says it must (OpenCV decodes truncated files, padded grey)."""
    if data[:3] == b"\xff\xd8\xff":  # JPEG: the end-of-image marker, maybe followed by padding
        return b"\xff\xd9" in data[-64:]
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return b"IEND" in data[-16:]
    return True


def read_rgb(path, *, allow_gray: bool = False) -> np.ndarray:
    """The 8-bit RGB image at path, uint8 HxWx3. RGBA loses its alpha; grey is refused unless
    allow_gray (then repeated into three channels); 16-bit and truncated files are refused."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: no such image file")
    data = path.read_bytes()
    if not _complete(path, data):
        raise ImageError(f"{path}: truncated or corrupt image (no end marker); expected a whole JPEG or PNG")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(f"{path}: cannot decode; expected a JPEG or PNG image")
    if image.dtype != np.uint8:
        raise ImageError(f"{path}: {image.dtype} pixels; expected an 8-bit image")
    if image.ndim == 2 or image.shape[2] == 1:
        if not allow_gray:
            raise ImageError(f"{path}: a single-channel (grey) image; expected RGB")
        return np.ascontiguousarray(np.repeat(image.reshape(image.shape[0], image.shape[1], 1), 3, axis=2))
    if image.shape[2] == 4:
        image = image[..., :3]
    return np.ascontiguousarray(image[..., ::-1])
