"""Digests and stage records: what a stage's output was made from, so a re-run can skip it.

A stage writes its outputs, then `<output>.stage.json` holding the fingerprint of its inputs
(file digests, configs); `stage_is_current` compares it. The sha256 helpers here are the only
ones in the project (pipeline stages, prep's source fingerprints, predictor folders' records),
and so is the list of software versions a run or predictor folder records.
"""

from __future__ import annotations

import hashlib
import json
import sys
from importlib import metadata
from pathlib import Path

import numpy as np

from cvmljax.core import atomic

STAGE_SUFFIX = ".stage.json"
# Packages whose versions run.json and predictor.json record (recorded, not enforced).
RECORDED_PACKAGES = (
    "cvmljax", "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "scikit-learn", "flatbuffers",
)  # fmt: skip


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_arrays(arrays) -> str:
    """One digest of several arrays' raw bytes (C order), in the order given."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_files(paths) -> str:
    """One digest of several files: each file's name, then its contents, in the order given."""
    h = hashlib.sha256()
    for p in paths:
        p = Path(p)
        h.update(p.name.encode() + b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def sha256_tree(folder) -> str:
    """Digest of every file under a folder: relative paths and contents, in sorted order."""
    folder = Path(folder)
    h = hashlib.sha256()
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(folder)).encode() + b"\0" + sha256_file(p).encode())
    return h.hexdigest()


def file_records(folder) -> dict:
    """{relative path: {"bytes", "sha256"}} of every file under a folder, sorted."""
    folder = Path(folder)
    return {
        str(p.relative_to(folder)): {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def software_versions() -> dict:
    """{"python": version, package: version or None} for RECORDED_PACKAGES."""
    out = {"python": sys.version.split()[0]}
    for name in RECORDED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def fingerprint(record: dict) -> str:
    """sha256 of a JSON-able record (keys sorted; other values by str)."""
    return sha256_bytes(json.dumps(record, sort_keys=True, default=str).encode())


def stage_path(output) -> Path:
    """Where the stage record of `output` lives: beside it, STAGE_SUFFIX appended."""
    output = Path(output)
    return output.with_name(output.name + STAGE_SUFFIX)


def stage_is_current(output, record: dict) -> bool:
    """True when `output` exists and its stage record holds the fingerprint of `record`."""
    output = Path(output)
    stage = stage_path(output)
    if not output.exists() or not stage.is_file():
        return False
    try:
        return json.loads(stage.read_text()).get("fingerprint") == fingerprint(record)
    except json.JSONDecodeError:
        return False


def write_stage(output, record: dict) -> None:
    """Record `record`'s fingerprint beside output (read by stage_is_current); write it last."""
    atomic.write_json(stage_path(output), {"fingerprint": fingerprint(record), "inputs": record})
