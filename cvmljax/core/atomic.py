"""Whole-file writes that never leave a half-written file: a temporary name beside the target,
flushed to disk, then one rename (os.replace is atomic on POSIX and Windows).

The one place the package writes files from: bytes, text, JSON, npz (plain arrays, no pickle),
PNG and matplotlib figures, and (`temporary_path`) files that a library writes by path itself, as
OpenCV's video writer. The temporary is created with mode 0o666 less the umask, as open() would
(tempfile.mkstemp's 0o600 would leave outputs unreadable to the rest of a group).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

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


@contextlib.contextmanager
def temporary_path(path, *, keep_on_error: bool = False) -> Iterator[Path]:
    """A temporary path beside path (same suffix: writers such as OpenCV's VideoWriter pick the
    format by it) for a library that writes by path itself; on leaving, the file is flushed to
    disk and renamed over path. On an error it is deleted, unless keep_on_error: a file that is
    whole at every point the writer is closed (a video up to its last frame) is worth keeping."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}")

    def finish() -> None:
        if tmp.is_file():
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(tmp, path)

    try:
        yield tmp
    except BaseException:
        if keep_on_error:
            finish()
        else:
            tmp.unlink(missing_ok=True)
        raise
    finish()


def write_bytes(path, data: bytes, **kwargs) -> Path:
    return write_with(path, lambda f: f.write(data), **kwargs)


def write_text(path, text: str, **kwargs) -> Path:
    """write_bytes of UTF-8 text."""
    return write_bytes(path, text.encode("utf-8"), **kwargs)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def _json_line(value: Any) -> str:
    return json.dumps(value, default=_json_default, allow_nan=False)


def _numeric_key(key: Any) -> tuple:
    text = str(key)
    return (0, int(text), text) if text.isascii() and text.isdigit() else (1, 0, text)


def bop_json_text(obj: Any) -> str:
    """bop_toolkit's layout: one top-level entry per line (diff-friendly, still plain JSON), keys
    in numeric order; numpy values and Paths allowed, NaN refused."""
    if isinstance(obj, dict):
        if not obj:
            return "{}\n"
        items = sorted(obj.items(), key=lambda kv: _numeric_key(kv[0]))
        body = ",\n".join(
            f"  {json.dumps(str(k.item() if isinstance(k, np.generic) else k))}: {_json_line(v)}" for k, v in items
        )
        return "{\n" + body + "\n}\n"
    if isinstance(obj, (list, tuple)):
        if not obj:
            return "[]\n"
        return "[\n" + ",\n".join(f"  {_json_line(v)}" for v in obj) + "\n]\n"
    return _json_line(obj) + "\n"


def write_json(path, obj, *, layout: str = "indent", **kwargs) -> Path:
    """obj as JSON: layout "indent" (indent 1, sorted keys, a final newline) or "bop"
    (`bop_json_text`: BOP files, and any JSON holding numpy values)."""
    if layout == "bop":
        try:
            text = bop_json_text(obj)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}: cannot write as JSON ({err})") from None
    elif layout == "indent":
        text = json.dumps(obj, indent=1, sort_keys=True) + "\n"
    else:
        raise ValueError(f"write_json: layout {layout!r}, expected 'indent' or 'bop'")
    return write_text(path, text, **kwargs)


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
