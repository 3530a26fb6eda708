"""Whole-file writes that never leave a half-written file: a temporary name beside the target,
flushed to disk, then one rename (os.replace is atomic on POSIX and Windows).

The one place the package writes files from: bytes, text, JSON, npz (plain arrays, no pickle),
PNG and matplotlib figures. The temporary is created with mode 0o666 less the umask, as open()
would (tempfile.mkstemp's 0o600 would leave outputs unreadable to the rest of a group).
"""
from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np


def write_with(path, write: Callable[[BinaryIO], Any], *, tmp_name: str | None = None) -> Path:
    """Call write(f) on a new temporary file beside path, then rename it over path.

    Parents are created; the temporary goes on any error. tmp_name names the temporary (callers
    that sweep leftovers of their own pattern pass one, unique per process: a leftover of that
    name is a dead process's and is overwritten); by default a new unique hidden name.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if tmp_name:
        tmp, flags = path.with_name(tmp_name), os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    else:
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL
    fd = os.open(tmp, flags, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_bytes(path, data: bytes, **kwargs) -> Path:
    return write_with(path, lambda f: f.write(data), **kwargs)


def write_text(path, text: str, **kwargs) -> Path:
    """write_bytes of UTF-8 text."""
    return write_bytes(path, text.encode("utf-8"), **kwargs)


def write_json(path, obj, **kwargs) -> Path:
    """obj as JSON (indent 1, sorted keys, a final newline)."""
    return write_text(path, json.dumps(obj, indent=1, sort_keys=True) + "\n", **kwargs)


def write_npz(path, arrays: dict, **kwargs) -> Path:
    """np.savez of plain arrays (converted with np.asarray; an object array refuses to save)."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for name, value in arrays.items():
        if value.dtype == object:
            raise TypeError(f"{path}: array {name!r} has dtype object, which would need pickle")
    return write_with(path, lambda f: np.savez(f, **arrays), **kwargs)


def write_png(path, image_rgb: np.ndarray, **kwargs) -> Path:
    """A uint8 image, H x W x 3 RGB (or H x W grey), as PNG."""
    import cv2  # only the writers of images need OpenCV

    image = np.asarray(image_rgb)
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"{path}: expected a uint8 H x W x 3 RGB or H x W image, got {image.dtype} {image.shape}")
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1] if image.ndim == 3 else image))
    if not ok:
        raise ValueError(f"{path}: OpenCV cannot encode a {image.shape} image as PNG")
    return write_bytes(path, encoded.tobytes(), **kwargs)


def write_figure(path, fig, dpi: int = 100) -> Path:
    """A matplotlib figure as PNG."""
    return write_with(path, lambda f: fig.savefig(f, format="png", dpi=dpi))
