"""Whole-file writes that never leave a half-written file: a temporary name beside the target,
flushed to disk, then one rename (os.replace is atomic on POSIX and Windows)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


def write_bytes(path, data: bytes) -> Path:
    """Write data to path atomically (parents created); the temporary file goes on any error."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path, text: str) -> Path:
    """write_bytes of UTF-8 text."""
    return write_bytes(path, text.encode("utf-8"))
