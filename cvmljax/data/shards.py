"""The shard format: the contract between data preparation and training (no pyrender here).

One folder per (dataset, split, object, image size), `shard_dir(out, dataset, split, obj, S)`:

    plan.json                  what the run will write: arguments, source fingerprint, shard sizes
    shard_00000.crops.npy      uint8 (n, S, S, 3) RGB input crops
    shard_00000.targets.npy    uint8 (n, S, S, 3) clean renders (training splits only)
    shard_00000.masks.npy      uint8 (n, S, S) the object's visible mask cut like the crop, 0-255
                               (training splits; optional: older shards have none)
    shard_00000.meta.npz       per-sample metadata arrays (see META_FIELDS), no pickled objects
    shard_00000.json           written last: the shard is finished (count, skips)
    backgrounds.npy            uint8 (P, S, S, 3) photo patches for background replacement
                               (cvmljax.data.background; written with the manifest when every shard has masks)
    manifest.json              written once every shard is finished: the folder is complete

Every file is written under a temporary name and renamed, so a folder holds finished shards
and nothing half-written; `open_shards` reads only complete folders, memory-mapping the arrays.
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvmljax.core import atomic

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
BACKGROUNDS = "backgrounds.npy"
PLAN = "plan.json"
TMP_PREFIX = ".tmp-"

# name -> (per-sample shape, dtype); units: px for boxes and windows, mm for cam_t_m2c.
META_FIELDS: dict[str, tuple[tuple[int, ...], str]] = {
    "obj_id": ((), "int64"),
    "scene_id": ((), "int64"),
    "im_id": ((), "int64"),
    "inst_idx": ((), "int64"),  # GT instance index in scene_gt.json; -1: detection without GT match
    "cam_R_m2c": ((3, 3), "float64"),
    "cam_t_m2c": ((3,), "float64"),  # mm
    "K": ((3, 3), "float64"),
    "bbox_visib": ((4,), "float64"),  # [x, y, w, h] px, from scene_gt_info.json
    "bbox_obj": ((4,), "float64"),
    "visib_fract": ((), "float64"),
    "crop_box": ((4,), "float64"),  # the box the crop was cut around: bbox_visib or the detection
    "crop_window": ((3,), "float64"),  # (x0, y0, side) px of the input crop
    "crop_scale": ((), "float64"),  # s = S / side of the crop window
    "target_window": ((3,), "float64"),  # (x0, y0, side) px of the target (whole object); nan: none
    "det_score": ((), "float64"),  # detector score; nan where GT boxes were used
}


class ShardFormatError(ValueError):
    """A shard folder that is missing, unfinished, of another format or inconsistent."""


def shard_dir(out_root, dataset: str, split: str, obj_id: int, image_size: int) -> Path:
    """The folder of one (dataset, split, object, image size) under an output root."""
    return Path(out_root) / dataset / split / f"obj_{int(obj_id):06d}" / f"s{int(image_size)}"


def find_shard_dirs(out_root, dataset: str, split: str, image_size: int, obj_ids=None) -> list[Path]:
    """The finished object folders (with manifest.json) of one dataset, split and size, sorted
    by object id; obj_ids: only these (each must exist)."""
    base = Path(out_root) / dataset / split
    if obj_ids is not None:
        dirs = [shard_dir(out_root, dataset, split, o, image_size) for o in obj_ids]
        missing = [d for d in dirs if not (d / MANIFEST).is_file()]
        if missing:
            raise ShardFormatError(f"{missing[0]}: no finished shards (run cvml prep for it first)")
        return dirs
    return sorted(p.parent for p in base.glob(f"obj_*/s{int(image_size)}/{MANIFEST}"))


def shard_stem(index: int) -> str:
    return f"shard_{int(index):05d}"


def tmp_name(path) -> str:
    """The temporary name a write into a shard folder goes through: TMP_PREFIX first, so that
    remove_temporaries finds leftovers; host and pid in it, as pieces of one job on several machines
    may share a folder."""
    host = socket.gethostname().replace("-", "_")
    return f"{TMP_PREFIX}{host}-{os.getpid()}-{Path(path).name}"


def read_json(path) -> dict:
    path = Path(path)
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as err:
        raise ShardFormatError(f"{path}: not valid JSON ({err})") from None


def _write_atomic(path: Path, write) -> None:
    atomic.write_with(path, write, tmp_name=tmp_name(path))


def write_shard(folder, index: int, crops, targets, meta: dict, record: dict, masks=None) -> None:
    """Write one finished shard: arrays first (each atomic), the JSON record last.

    crops, targets: uint8 (n, S, S, 3) (targets may be None); meta: META_FIELDS arrays of
    length n; record: JSON-serialisable facts about the shard (count, skips) to keep;
    masks: uint8 (n, S, S) visible-object masks or None (the record says which: "has_masks").
    """
    folder = Path(folder)
    stem = shard_stem(index)
    n = len(crops)
    missing = set(META_FIELDS) - set(meta)
    if missing:
        raise ShardFormatError(f"shard {stem}: metadata lacks {sorted(missing)}")
    arrays = {}
    for name, (shape, dtype) in META_FIELDS.items():
        arr = np.asarray(meta[name], dtype=dtype).reshape((n, *shape))
        arrays[name] = arr
    _write_atomic(folder / f"{stem}.crops.npy", lambda f: np.save(f, np.asarray(crops, np.uint8)))
    if targets is not None:
        _write_atomic(folder / f"{stem}.targets.npy", lambda f: np.save(f, np.asarray(targets, np.uint8)))
    if masks is not None:
        masks = np.asarray(masks, np.uint8)
        if masks.shape != (n, *np.shape(crops)[1:3]):
            raise ShardFormatError(f"shard {stem}: masks of shape {masks.shape}, expected {(n, *np.shape(crops)[1:3])}")
        _write_atomic(folder / f"{stem}.masks.npy", lambda f: np.save(f, masks))
    _write_atomic(folder / f"{stem}.meta.npz", lambda f: np.savez(f, **arrays))
    path = folder / f"{stem}.json"
    record = {**record, "index": int(index), "count": int(n), "has_masks": masks is not None}
    atomic.write_json(path, record, tmp_name=tmp_name(path))


def write_backgrounds(folder, patches) -> None:
    """The folder's photo patches for background replacement, uint8 (P, S, S, 3), atomically."""
    patches = np.asarray(patches, np.uint8)
    if patches.ndim != 4 or patches.shape[1] != patches.shape[2] or patches.shape[3] != 3 or not len(patches):
        raise ShardFormatError(f"{folder}: background patches must be uint8 (P, S, S, 3), got {patches.shape}")
    _write_atomic(Path(folder) / BACKGROUNDS, lambda f: np.save(f, patches))


def shard_finished(folder, index: int, with_targets: bool) -> bool:
    """True when shard `index` has its record and all its arrays (a finished write)."""
    folder = Path(folder)
    stem = shard_stem(index)
    names = [f"{stem}.json", f"{stem}.crops.npy", f"{stem}.meta.npz"]
    if with_targets:
        names.append(f"{stem}.targets.npy")
    return all((folder / n).is_file() for n in names)


def remove_temporaries(folder, stems=None) -> int:
    """Delete leftovers of interrupted writes (temporary names) in a folder; returns how many.

    stems: only those of these shards (e.g. ["shard_00003"]), so that one piece of a job split
    across machines never deletes another piece's files in flight; None: all of them.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    stale = [p for p in folder.iterdir() if p.name.startswith(TMP_PREFIX)]
    if stems is not None:
        wanted = tuple(f"-{stem}." for stem in stems)
        stale = [p for p in stale if any(w in p.name for w in wanted)]
    for p in stale:
        p.unlink(missing_ok=True)
    return len(stale)


class LazyArray:
    """Rows of several memory-mapped arrays seen as one array; indexing reads only what it needs.

    Supports len(), .shape, .dtype, integer, slice, boolean-mask and integer-array indexing on
    the first axis (optionally followed by more indices), and np.asarray(...) for everything.
    """

    def __init__(self, parts: list[np.ndarray]):
        if not parts:
            raise ShardFormatError("a lazy array needs at least one part")
        tail = parts[0].shape[1:]
        for p in parts:
            if p.shape[1:] != tail or p.dtype != parts[0].dtype:
                raise ShardFormatError(
                    f"cannot join arrays of shapes {p.shape} and {parts[0].shape} ({p.dtype} vs {parts[0].dtype})"
                )
        self.parts = list(parts)
        self.offsets = np.cumsum([0] + [len(p) for p in parts])
        self.dtype = parts[0].dtype
        self.shape = (int(self.offsets[-1]), *tail)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype=None, copy=None):
        out = self[np.arange(len(self))]
        return out if dtype is None else out.astype(dtype)

    def _rows(self, idx: np.ndarray) -> np.ndarray:
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"index out of range for {n} rows")
        idx = np.where(idx < 0, idx + n, idx)
        out = np.empty((len(idx), *self.shape[1:]), self.dtype)
        part_of = np.searchsorted(self.offsets, idx, side="right") - 1
        for p in np.unique(part_of):
            sel = np.nonzero(part_of == p)[0]
            local = idx[sel] - self.offsets[p]
            out[sel] = self.parts[p][local]
        return out

    def __getitem__(self, key):
        rest = ()
        if isinstance(key, tuple):
            key, rest = key[0], key[1:]
        if isinstance(key, (int, np.integer)):
            out = self._rows(np.array([int(key)]))[0]
        elif isinstance(key, slice):
            out = self._rows(np.arange(len(self))[key])
        else:
            key = np.asarray(key)
            if key.dtype == bool:
                if key.shape != (len(self),):
                    raise IndexError(f"boolean index of shape {key.shape} for {len(self)} rows")
                key = np.nonzero(key)[0]
            out = self._rows(key.astype(np.int64).reshape(-1)).reshape((*key.shape, *self.shape[1:]))
        return out[(slice(None),) * (out.ndim - len(self.shape) + 1) + rest] if rest else out


@dataclass
class ShardSet:
    """Memory-mapped samples of one or more shard folders.

    crops: LazyArray uint8 (N, S, S, 3); targets: the same or None (test splits);
    meta: META_FIELDS arrays of length N (loaded); manifest: the folder's manifest.json (for a
    combined set: {"format_version", "image_size", "parts": [manifest, ...]}); masks: LazyArray
    uint8 (N, S, S) or None (test splits, shards made before masks); backgrounds: uint8
    (P, S, S, 3) photo patches (memory-mapped) or None.
    """

    crops: LazyArray
    targets: LazyArray | None
    meta: dict[str, np.ndarray]
    manifest: dict
    masks: LazyArray | None = None
    backgrounds: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.crops)

    @property
    def image_size(self) -> int:
        return int(self.crops.shape[1])

    def split(self, seed: int = 0, val_fraction: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
        """A seeded random train/validation split, per object; sorted row indices (int64).

        Each object draws from its own generator (seed, obj_id), so its split is the same
        whether it is read alone or combined with other objects. An object with at least two
        samples keeps at least one for validation.
        """
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        obj_ids = self.meta["obj_id"]
        train, val = [], []
        for obj in np.unique(obj_ids):
            rows = np.nonzero(obj_ids == obj)[0]
            n_val = int(round(val_fraction * len(rows)))
            if val_fraction > 0 and len(rows) >= 2:
                n_val = min(max(n_val, 1), len(rows) - 1)
            perm = np.random.default_rng([int(seed), int(obj)]).permutation(len(rows))
            val.append(rows[perm[:n_val]])
            train.append(rows[perm[n_val:]])
        return np.sort(np.concatenate(train)), np.sort(np.concatenate(val))


def _check_part(path: Path, arr: np.ndarray, count: int, size: int, channels: int | None = 3) -> None:
    want = (count, size, size) + (() if channels is None else (channels,))
    if arr.shape != want or arr.dtype != np.uint8:
        raise ShardFormatError(f"{path}: expected uint8 {want}, got {arr.dtype} {arr.shape}")


def _load_backgrounds(folder: Path, manifest: dict, size: int) -> np.ndarray | None:
    if not manifest.get("backgrounds"):
        return None
    path = folder / BACKGROUNDS
    if not path.is_file():
        raise ShardFormatError(f"{path}: listed in {MANIFEST} but missing")
    bank = np.load(path, mmap_mode="r", allow_pickle=False)
    _check_part(path, bank, int(manifest["backgrounds"]), size)
    return bank


def open_shards(path) -> ShardSet:
    """Open a finished shard folder (one with manifest.json); arrays are memory-mapped."""
    folder = Path(path)
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        hint = (
            " (a prep run has started here but not finished: re-run it to complete)"
            if (folder / PLAN).is_file()
            else ""
        )
        raise ShardFormatError(f"{folder}: no {MANIFEST}, not a finished shard folder{hint}")
    manifest = read_json(manifest_path)
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ShardFormatError(
            f"{manifest_path}: format_version {manifest.get('format_version')!r}, this reader reads {FORMAT_VERSION}"
        )
    size = int(manifest["image_size"])
    has_targets = bool(manifest["has_targets"])
    has_masks = bool(manifest.get("has_masks", False))  # manifests before masks have no such key
    crops, targets, masks, metas = [], [], [], []
    for shard in manifest["shards"]:
        stem, count = shard_stem(shard["index"]), int(shard["count"])
        if count == 0:
            continue
        p = folder / f"{stem}.crops.npy"
        try:
            crops.append(np.load(p, mmap_mode="r", allow_pickle=False))
            _check_part(p, crops[-1], count, size)
            if has_targets:
                p = folder / f"{stem}.targets.npy"
                targets.append(np.load(p, mmap_mode="r", allow_pickle=False))
                _check_part(p, targets[-1], count, size)
            if has_masks:
                p = folder / f"{stem}.masks.npy"
                masks.append(np.load(p, mmap_mode="r", allow_pickle=False))
                _check_part(p, masks[-1], count, size, channels=None)
            p = folder / f"{stem}.meta.npz"
            with np.load(p, allow_pickle=False) as z:
                metas.append({name: z[name] for name in META_FIELDS})
        except FileNotFoundError:
            raise ShardFormatError(f"{p}: listed in {MANIFEST} but missing") from None
        except KeyError as err:
            raise ShardFormatError(f"{p}: lacks metadata field {err}") from None
        for name, arr in metas[-1].items():
            if len(arr) != count:
                raise ShardFormatError(f"{p}: field {name} has {len(arr)} rows, expected {count}")
    if not crops:
        raise ShardFormatError(f"{folder}: the manifest lists no samples")
    meta = {name: np.concatenate([m[name] for m in metas]) for name in META_FIELDS}
    return ShardSet(
        LazyArray(crops),
        LazyArray(targets) if has_targets else None,
        meta,
        manifest,
        masks=LazyArray(masks) if has_masks else None,
        backgrounds=_load_backgrounds(folder, manifest, size),
    )


def combine(sets: list[ShardSet]) -> ShardSet:
    """Join shard sets of the same image size (e.g. several objects) into one ShardSet."""
    if not sets:
        raise ValueError("combine needs at least one ShardSet")
    sizes = {s.image_size for s in sets}
    if len(sizes) != 1:
        raise ShardFormatError(f"cannot combine shard sets of image sizes {sorted(sizes)}")
    with_targets = {s.targets is not None for s in sets}
    if len(with_targets) != 1:
        raise ShardFormatError("cannot combine shard sets with and without targets")
    crops = LazyArray([p for s in sets for p in s.crops.parts])
    targets = LazyArray([p for s in sets for p in s.targets.parts]) if sets[0].targets is not None else None
    meta = {name: np.concatenate([s.meta[name] for s in sets]) for name in META_FIELDS}
    parts = [m for s in sets for m in (s.manifest.get("parts") or [s.manifest])]
    manifest = {"format_version": FORMAT_VERSION, "image_size": sizes.pop(), "parts": parts}
    # Masks and backgrounds only where every part has them: a set is masked everywhere or nowhere.
    masks = LazyArray([p for s in sets for p in s.masks.parts]) if all(s.masks is not None for s in sets) else None
    banks = [s.backgrounds for s in sets]
    backgrounds = np.concatenate(banks) if all(b is not None for b in banks) else None
    return ShardSet(crops, targets, meta, manifest, masks=masks, backgrounds=backgrounds)
