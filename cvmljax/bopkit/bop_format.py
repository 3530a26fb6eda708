"""The BOP format's definitions, for reading and for writing (bop_toolkit
docs/bop_datasets_format.md): the value types (ModelInfo, SceneCamera, GtPose, GtInfo, Scene,
BopDataset), the tolerances, and the parsers that check a file's JSON and raise BopFormatError
with one line naming the file, the scene / image / instance and what was expected. The readers
and the writers are cvmljax.bopkit.bop's."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# Max |R R^T - I| accepted. Not 1e-3: the real LM-O ground truth (scene_gt.json of
# lmo/test/000002) deviates by up to 0.0096; a reflection, a scaled or garbled matrix is far off.
ROTATION_TOLERANCE = 0.02
# visib_fract is a ratio of pixel counts; allow rounding of a stored float.
FRACTION_TOLERANCE = 1e-6
IMAGE_KINDS = ("rgb", "depth", "gray")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
# bop_toolkit marks an instance with no visible pixel by this box (bbox_obj and bbox_visib).
INVISIBLE_BOX = (-1, -1, -1, -1)
# BOP19: a target instance is at least 10 % visible; the default for every "usable instance" rule here.
MIN_VISIB_FRACT = 0.1


class BopFormatError(ValueError):
    """A BOP file is missing or malformed; the message names the file, the item and the rule."""


# --------------------------------------------------------------------------------------------
# Records


@dataclass(frozen=True, eq=False)
class ModelInfo:
    """One entry of models_info.json; lengths in mm."""

    obj_id: int
    diameter: float  # largest distance between two model vertices, mm
    min_xyz: np.ndarray  # (3,) corner of the axis-aligned model box, mm
    size_xyz: np.ndarray  # (3,) extent of that box, mm
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    # (n, 4, 4) model-frame transforms, translation in mm
    symmetries_continuous: tuple = ()  # of (axis (3,), offset (3,) mm)


@dataclass(frozen=True, eq=False)
class PlyMesh:
    """A triangle mesh read from a .ply file, in the file's units (mm for BOP models)."""

    vertices: np.ndarray  # (N, 3) float64 mm
    faces: np.ndarray  # (F, 3) int64 vertex indices
    colors: np.ndarray | None  # (N, 3) uint8 RGB per vertex, None if the file has none
    normals: np.ndarray | None  # (N, 3) float64 per vertex, None if the file has none


@dataclass(frozen=True, eq=False)
class SceneCamera:
    """One entry of scene_camera.json."""

    K: np.ndarray  # (3, 3) intrinsics, px
    depth_scale: float  # depth image value * depth_scale = depth in mm


@dataclass(frozen=True, eq=False)
class GtPose:
    """One instance of scene_gt.json: model-to-camera pose, OpenCV camera frame."""

    obj_id: int
    cam_R_m2c: np.ndarray  # (3, 3)
    cam_t_m2c: np.ndarray  # (3,) mm


@dataclass(frozen=True, eq=False)
class GtInfo:
    """One instance of scene_gt_info.json. Boxes [x, y, w, h] px with bop_toolkit's extent
    convention w = x_max - x_min (so a one-pixel-wide box has w = 0); [-1, -1, -1, -1] when
    no pixel of the instance is visible (px_count_visib == 0)."""

    bbox_obj: np.ndarray  # (4,) int64, box of the whole projected silhouette
    bbox_visib: np.ndarray  # (4,) int64, box of the visible part
    px_count_all: int  # pixels of the unoccluded silhouette
    px_count_visib: int  # visible pixels
    px_count_valid: int  # silhouette pixels with a valid depth measurement
    visib_fract: float  # px_count_visib / px_count_all


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene folder of a split, every file read and cross-checked."""

    scene_id: int
    path: Path
    camera: dict  # im_id -> SceneCamera
    gt: Mapping  # im_id -> list[GtPose] (read-only mapping, lists built on first access)
    gt_info: Mapping  # im_id -> list[GtInfo] (likewise)
    instances: dict  # flat arrays, one row per instance sorted by (im_id, inst_idx)


@dataclass(frozen=True, eq=False)
class BopDataset:
    """A split of a BOP dataset: root/models/models_info.json and root/SPLIT/%06d scenes."""

    root: Path
    split: str
    models_info: dict  # obj_id -> ModelInfo
    scenes: dict  # scene_id -> Scene

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    def _scene(self, scene_id: int) -> Scene:
        if scene_id not in self.scenes:
            raise BopFormatError(f"{self.root / self.split}: scene {scene_id} not loaded (have {sorted(self.scenes)})")
        return self.scenes[scene_id]

    def image_path(self, scene_id: int, im_id: int, kind: str = "rgb") -> Path:
        """Path of an image of kind rgb / depth / gray; its extension is found on disk."""
        if kind not in IMAGE_KINDS:
            raise BopFormatError(f"image kind {kind!r}: expected one of {IMAGE_KINDS}")
        scene = self._scene(scene_id)
        if im_id not in scene.camera:
            raise BopFormatError(f"{scene.path / 'scene_camera.json'}: scene {scene_id} has no im_id {im_id}")
        folder = scene.path / kind
        for ext in IMAGE_EXTENSIONS:
            candidate = folder / f"{im_id:06d}{ext}"
            if candidate.is_file():
                return candidate
        present = len(list(folder.iterdir())) if folder.is_dir() else 0
        raise BopFormatError(
            f"{folder / f'{im_id:06d}'}.(png|jpg|tif): {kind} image of scene {scene_id}, "
            f"im_id {im_id} not found ({present} of {len(scene.camera)} images of this scene "
            f"are on disk)"
        )

    def mask_path(self, scene_id: int, im_id: int, inst: int, visib: bool = True) -> Path:
        """Path of the instance mask (mask_visib/ when visib, else mask/), %06d_%06d.png."""
        scene = self._scene(scene_id)
        count = len(scene.gt.get(im_id, ()))
        if not 0 <= inst < count:
            raise BopFormatError(
                f"{scene.path / 'scene_gt.json'}: scene {scene_id}, im_id {im_id} has "
                f"{count} instances, no instance {inst}"
            )
        path = scene.path / ("mask_visib" if visib else "mask") / f"{im_id:06d}_{inst:06d}.png"
        if not path.is_file():
            raise BopFormatError(f"{path}: mask of scene {scene_id}, im_id {im_id}, instance {inst} not found")
        return path


# --------------------------------------------------------------------------------------------
# Low-level checks shared by readers and writers


def fail(source: Any, where: str | None, message: str) -> BopFormatError:
    return BopFormatError(f"{source}: {where}: {message}" if where else f"{source}: {message}")


def _short(value: Any, limit: int = 60) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def require_file(path) -> Path:
    """path as a Path, or a BopFormatError saying whether it is missing or not a regular file."""
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: {'not a regular file' if path.exists() else 'file not found'}")
    return path


def read_json(path: Path) -> Any:
    path = require_file(path)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as err:
        raise BopFormatError(f"{path}: malformed JSON at line {err.lineno} column {err.colno}: {err.msg}") from None
    except UnicodeDecodeError:
        raise BopFormatError(f"{path}: not a UTF-8 JSON text file") from None


def _int_key(key: Any, source: Any, what: str) -> int:
    # JSON object keys are strings; BOP writes ids as decimal strings ("3"; "03" also reads 3).
    if isinstance(key, str) and key.isascii() and key.isdigit():
        return int(key)
    raise fail(source, None, f"key {key!r}: expected {what} as a string of digits")


def _is_int(value: Any) -> bool:
    return type(value) is int  # bool is not an id


def _is_number(value: Any) -> bool:
    return type(value) is int or (type(value) is float and math.isfinite(value))


def number_rows(
    rows: list,
    width: int,
    source: Any,
    name: str,
    locate: Callable[[int], str],
    integer: bool = False,
) -> np.ndarray:
    """rows (list of lists) -> (n, width) array; the slow per-row scan runs only on failure."""
    kind = "integers" if integer else "numbers"
    if not rows:
        return np.zeros((0, width), np.int64 if integer else np.float64)
    try:
        arr = np.array(rows)
    except (ValueError, TypeError, OverflowError):
        arr = None
    if (
        arr is not None
        and arr.shape == (len(rows), width)
        and arr.dtype.kind in ("i" if integer else "if")
        and (integer or np.isfinite(arr).all())
    ):
        return arr.astype(np.int64 if integer else np.float64)
    check = _is_int if integer else _is_number
    for i, row in enumerate(rows):
        if not (isinstance(row, list) and len(row) == width and all(check(v) for v in row)):
            raise fail(source, locate(i), f"{name} must be a list of {width} {kind}, got {_short(row)}")
    raise fail(source, None, f"{name}: expected lists of {width} {kind}")


def scalar_column(values: list, source: Any, name: str, locate: Callable[[int], str], integer: bool) -> np.ndarray:
    types = set(map(type, values))
    if types <= ({int} if integer else {int, float}):
        arr = np.asarray(values, dtype=np.int64 if integer else np.float64).reshape(len(values))
        if integer or np.isfinite(arr).all():
            return arr
    check = _is_int if integer else _is_number
    for i, v in enumerate(values):
        if not check(v):
            kind = "an integer" if integer else "a finite number"
            raise fail(source, locate(i), f"{name} must be {kind}, got {_short(v)}")
    raise fail(source, None, f"{name}: expected {'integers' if integer else 'numbers'}")


def _rotation_errors(R_Nx3x3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    eye = np.eye(3)
    ortho = np.abs(R_Nx3x3 @ np.swapaxes(R_Nx3x3, -1, -2) - eye).max(axis=(-2, -1), initial=0.0)
    return ortho, np.linalg.det(R_Nx3x3) if len(R_Nx3x3) else np.zeros(0)


def check_rotations(R_Nx3x3: np.ndarray, source: Any, name: str, locate: Callable[[int], str]) -> None:
    ortho, det = _rotation_errors(R_Nx3x3)
    bad = np.flatnonzero((ortho > ROTATION_TOLERANCE) | (det <= 0))
    if bad.size:
        i = int(bad[0])
        raise fail(
            source,
            locate(i),
            f"{name} is not a rotation (max |R R^T - I| = {ortho[i]:.2g}, det = {det[i]:.4g}); "
            f"expected orthonormal within {ROTATION_TOLERANCE:g} with det > 0",
        )


def require_keys(record: Any, keys: Sequence[str], source: Any, where: str) -> None:
    if not isinstance(record, dict):
        raise fail(source, where, f"expected a JSON object with keys {list(keys)}, got {_short(record)}")
    missing = [k for k in keys if k not in record]
    if missing:
        raise fail(source, where, f"missing key(s) {missing}")


def _image_instances(
    raw: Any, source: Any, keys: Sequence[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, list], Callable[[int], str]]:
    """{"im_id": [{key: value}, ...]} -> (image_ids, per-row im_id, per-row inst_idx,
    {key: per-row values}, locate(row) for messages), the structure checked."""
    what = "{" + ", ".join(keys) + "}"
    if not isinstance(raw, dict):
        raise fail(source, None, f"expected a JSON object {{im_id: [{what}, ...]}}")
    image_ids = np.array([_int_key(k, source, "im_id") for k in raw], np.int64)
    lists = list(raw.values())
    for im_id, instances in zip(image_ids.tolist(), lists):
        if not isinstance(instances, list):
            raise fail(source, f"im_id {im_id}", f"expected a list of {what}, got {_short(instances)}")
    counts = np.array([len(v) for v in lists], np.int64)
    row_im = np.repeat(image_ids, counts)
    starts = np.cumsum(counts) - counts
    row_inst = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(starts, counts)

    def locate(i: int) -> str:
        return f"im_id {row_im[i]}, instance {row_inst[i]}"

    flat = [inst for instances in lists for inst in instances]
    try:
        # Fast path: plain lookups; any missing key or non-object falls to the checks below.
        columns = {k: [inst[k] for inst in flat] for k in keys}
        if all(type(inst) is dict for inst in flat):
            return image_ids, row_im, row_inst, columns, locate
    except (KeyError, TypeError, IndexError):
        pass
    for i, inst in enumerate(flat):
        require_keys(inst, keys, source, locate(i))
    raise fail(source, None, f"expected lists of {what}")  # unreachable after the checks


def _sorted_by_image(table: dict, image_ids: np.ndarray) -> dict:
    order = np.lexsort((table["inst_idx"], table["im_id"]))
    table = {k: v[order] for k, v in table.items()}
    table["image_ids"] = np.unique(image_ids).astype(np.int64)
    return table


# --------------------------------------------------------------------------------------------
# Parsers of in-memory JSON (shared by the readers and by the writers' self-check)


def parse_scene_camera(raw: Any, source: Any) -> dict[int, SceneCamera]:
    if not isinstance(raw, dict):
        raise fail(source, None, "expected a JSON object {im_id: {cam_K, depth_scale}}")
    im_ids, Ks, scales = [], [], []
    for key, entry in raw.items():
        im_id = _int_key(key, source, "im_id")
        require_keys(entry, ("cam_K", "depth_scale"), source, f"im_id {im_id}")
        im_ids.append(im_id)
        Ks.append(entry["cam_K"])
        scales.append(entry["depth_scale"])

    def locate(i: int) -> str:
        return f"im_id {im_ids[i]}"

    K = number_rows(Ks, 9, source, "cam_K", locate).reshape(-1, 3, 3)
    depth_scale = scalar_column(scales, source, "depth_scale", locate, integer=False)
    bad = np.flatnonzero(
        (np.abs(K[:, 2] - (0.0, 0.0, 1.0)).max(axis=1, initial=0.0) > 1e-9)
        | (K[:, 0, 0] <= 0)
        | (K[:, 1, 1] <= 0)
        | (depth_scale <= 0)
    )
    if bad.size:
        i = int(bad[0])
        raise fail(
            source,
            locate(i),
            f"cam_K {K[i].ravel().tolist()} / depth_scale "
            f"{depth_scale[i]}: expected fx, fy > 0, last row [0, 0, 1], depth_scale > 0",
        )
    return {im: SceneCamera(K=K[i], depth_scale=float(depth_scale[i])) for i, im in enumerate(im_ids)}


def parse_scene_gt(raw: Any, source: Any) -> dict:
    image_ids, row_im, row_inst, cols, locate = _image_instances(raw, source, ("cam_R_m2c", "cam_t_m2c", "obj_id"))
    obj_id = scalar_column(cols["obj_id"], source, "obj_id", locate, True)
    R = number_rows(cols["cam_R_m2c"], 9, source, "cam_R_m2c", locate).reshape(-1, 3, 3)
    t = number_rows(cols["cam_t_m2c"], 3, source, "cam_t_m2c", locate)
    check_rotations(R, source, "cam_R_m2c", locate)
    table = {"im_id": row_im, "inst_idx": row_inst, "obj_id": obj_id, "cam_R_m2c": R, "cam_t_m2c": t}
    return _sorted_by_image(table, image_ids)


GT_INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "px_count_valid", "visib_fract")


def parse_scene_gt_info(raw: Any, source: Any) -> dict:
    image_ids, row_im, row_inst, cols, locate = _image_instances(raw, source, GT_INFO_KEYS)
    table = {"im_id": row_im, "inst_idx": row_inst}
    for name in ("bbox_obj", "bbox_visib"):
        table[name] = number_rows(cols[name], 4, source, name, locate, True)
    for name in ("px_count_all", "px_count_visib", "px_count_valid"):
        table[name] = scalar_column(cols[name], source, name, locate, True)
        bad = np.flatnonzero(table[name] < 0)
        if bad.size:
            raise fail(source, locate(int(bad[0])), f"{name} must be >= 0")
    fract = scalar_column(cols["visib_fract"], source, "visib_fract", locate, False)
    bad = np.flatnonzero((fract < -FRACTION_TOLERANCE) | (fract > 1 + FRACTION_TOLERANCE))
    if bad.size:
        raise fail(source, locate(int(bad[0])), f"visib_fract {fract[bad[0]]} must lie in [0, 1]")
    table["visib_fract"] = fract
    invisible_count = table["px_count_visib"] == 0
    for name in ("bbox_obj", "bbox_visib"):
        box = table[name]
        marker = (box == -1).all(axis=1)
        bad_marker = np.flatnonzero(marker & ~invisible_count)
        if bad_marker.size:
            i = int(bad_marker[0])
            raise fail(
                source,
                locate(i),
                f"{name} [-1, -1, -1, -1] marks an invisible "
                f"instance but px_count_visib is {table['px_count_visib'][i]}",
            )
        bad = np.flatnonzero(~marker & ((box[:, 2] < 0) | (box[:, 3] < 0)))
        if bad.size:
            i = int(bad[0])
            raise fail(
                source,
                locate(i),
                f"{name} {box[i].tolist()}: expected [x, y, w, h] "
                "with w, h >= 0, or [-1, -1, -1, -1] for an invisible instance",
            )
    return _sorted_by_image(table, image_ids)


def parse_models_info(raw: Any, source: Any) -> dict[int, ModelInfo]:
    if not isinstance(raw, dict):
        raise fail(source, None, "expected a JSON object {obj_id: {diameter, min_x, ...}}")
    keys = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
    out = {}
    for key, entry in raw.items():
        obj_id = _int_key(key, source, "obj_id")
        where = f"obj_id {obj_id}"
        require_keys(entry, keys, source, where)
        for k in keys:
            if not _is_number(entry[k]):
                raise fail(source, where, f"{k} must be a finite number, got {_short(entry[k])}")
        if entry["diameter"] <= 0:
            raise fail(source, where, f"diameter {entry['diameter']} must be > 0 (mm)")
        size = np.array([entry["size_x"], entry["size_y"], entry["size_z"]], np.float64)
        if (size < 0).any():
            raise fail(source, where, f"size_x/y/z {size.tolist()} must be >= 0 (mm)")

        def locate(i: int, where: str = where) -> str:
            return f"{where}, symmetry {i}"

        sym_d = entry.get("symmetries_discrete", [])
        if not isinstance(sym_d, list):
            raise fail(source, where, "symmetries_discrete must be a list of 16-number lists")
        sym_d = number_rows(sym_d, 16, source, "symmetries_discrete", locate).reshape(-1, 4, 4)
        bad = np.flatnonzero(np.abs(sym_d[:, 3] - (0, 0, 0, 1)).max(axis=1, initial=0) > 1e-6)
        if bad.size:
            raise fail(source, locate(int(bad[0])), "symmetries_discrete: last row of the 4x4 must be [0, 0, 0, 1]")
        check_rotations(sym_d[:, :3, :3], source, "symmetries_discrete", locate)
        sym_c = entry.get("symmetries_continuous", [])
        if not isinstance(sym_c, list):
            raise fail(source, where, "symmetries_continuous must be a list of {axis, offset}")
        continuous = []
        for i, sym in enumerate(sym_c):
            require_keys(sym, ("axis", "offset"), source, locate(i))
            axis, offset = (
                number_rows([sym[k]], 3, source, f"symmetries_continuous {k}", lambda _, i=i: locate(i))[0]
                for k in ("axis", "offset")
            )
            if np.linalg.norm(axis) == 0:
                raise fail(source, locate(i), "symmetries_continuous axis must be non-zero")
            continuous.append((axis, offset))
        out[obj_id] = ModelInfo(
            obj_id=obj_id,
            diameter=float(entry["diameter"]),
            min_xyz=np.array([entry["min_x"], entry["min_y"], entry["min_z"]], np.float64),
            size_xyz=size,
            symmetries_discrete=sym_d,
            symmetries_continuous=tuple(continuous),
        )
    return out


def parse_test_targets(raw: Any, source: Any) -> dict:
    keys = ("scene_id", "im_id", "obj_id", "inst_count")
    if not isinstance(raw, list):
        raise fail(source, None, f"expected a JSON list of {{{', '.join(keys)}}}")

    def locate(i: int) -> str:
        return f"target {i}"

    for i, entry in enumerate(raw):
        require_keys(entry, keys, source, locate(i))
    cols = {k: scalar_column([e[k] for e in raw], source, k, locate, True) for k in keys}
    bad = np.flatnonzero(cols["inst_count"] < 1)
    if bad.size:
        raise fail(source, locate(int(bad[0])), "inst_count must be >= 1")
    order = np.lexsort((cols["obj_id"], cols["im_id"], cols["scene_id"]))
    cols = {k: v[order] for k, v in cols.items()}
    key = np.stack([cols["scene_id"], cols["im_id"], cols["obj_id"]], axis=1)
    dup = np.flatnonzero((key[1:] == key[:-1]).all(axis=1))
    if dup.size:
        s, im, o = key[dup[0]].tolist()
        raise fail(source, None, f"scene {s}, im_id {im}, obj_id {o} is listed twice")
    return cols
