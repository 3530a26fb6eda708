"""BOP-format files in and out, validated (bop_toolkit docs/bop_datasets_format.md); no pyrender.

Units: translations in mm, rotations 3x3 (row-major in the files), boxes [x, y, w, h] in px.
Every reader checks what it reads and raises BopFormatError with one line naming the file,
the scene / image / instance and what was expected. Every writer runs the same checks on what
it is about to write and writes atomically (temporary name, then os.replace), so a file on disk
is either complete and valid or absent.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cvmljax.core import atomic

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


def _fail(source: Any, where: str | None, message: str) -> BopFormatError:
    return BopFormatError(f"{source}: {where}: {message}" if where else f"{source}: {message}")


def _short(value: Any, limit: int = 60) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _require_file(path) -> Path:
    """path as a Path, or a BopFormatError saying whether it is missing or not a regular file."""
    path = Path(path)
    if not path.is_file():
        raise BopFormatError(f"{path}: {'not a regular file' if path.exists() else 'file not found'}")
    return path


def _read_json(path: Path) -> Any:
    path = _require_file(path)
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
    raise _fail(source, None, f"key {key!r}: expected {what} as a string of digits")


def _is_int(value: Any) -> bool:
    return type(value) is int  # bool is not an id


def _is_number(value: Any) -> bool:
    return type(value) is int or (type(value) is float and math.isfinite(value))


def _number_rows(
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
            raise _fail(source, locate(i), f"{name} must be a list of {width} {kind}, got {_short(row)}")
    raise _fail(source, None, f"{name}: expected lists of {width} {kind}")


def _scalar_column(values: list, source: Any, name: str, locate: Callable[[int], str], integer: bool) -> np.ndarray:
    types = set(map(type, values))
    if types <= ({int} if integer else {int, float}):
        arr = np.asarray(values, dtype=np.int64 if integer else np.float64).reshape(len(values))
        if integer or np.isfinite(arr).all():
            return arr
    check = _is_int if integer else _is_number
    for i, v in enumerate(values):
        if not check(v):
            kind = "an integer" if integer else "a finite number"
            raise _fail(source, locate(i), f"{name} must be {kind}, got {_short(v)}")
    raise _fail(source, None, f"{name}: expected {'integers' if integer else 'numbers'}")


def _rotation_errors(R_Nx3x3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    eye = np.eye(3)
    ortho = np.abs(R_Nx3x3 @ np.swapaxes(R_Nx3x3, -1, -2) - eye).max(axis=(-2, -1), initial=0.0)
    return ortho, np.linalg.det(R_Nx3x3) if len(R_Nx3x3) else np.zeros(0)


def _check_rotations(R_Nx3x3: np.ndarray, source: Any, name: str, locate: Callable[[int], str]) -> None:
    ortho, det = _rotation_errors(R_Nx3x3)
    bad = np.flatnonzero((ortho > ROTATION_TOLERANCE) | (det <= 0))
    if bad.size:
        i = int(bad[0])
        raise _fail(
            source,
            locate(i),
            f"{name} is not a rotation (max |R R^T - I| = {ortho[i]:.2g}, det = {det[i]:.4g}); "
            f"expected orthonormal within {ROTATION_TOLERANCE:g} with det > 0",
        )


def _require_keys(record: Any, keys: Sequence[str], source: Any, where: str) -> None:
    if not isinstance(record, dict):
        raise _fail(source, where, f"expected a JSON object with keys {list(keys)}, got {_short(record)}")
    missing = [k for k in keys if k not in record]
    if missing:
        raise _fail(source, where, f"missing key(s) {missing}")


def _image_instances(
    raw: Any, source: Any, keys: Sequence[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, list], Callable[[int], str]]:
    """{"im_id": [{key: value}, ...]} -> (image_ids, per-row im_id, per-row inst_idx,
    {key: per-row values}, locate(row) for messages), the structure checked."""
    what = "{" + ", ".join(keys) + "}"
    if not isinstance(raw, dict):
        raise _fail(source, None, f"expected a JSON object {{im_id: [{what}, ...]}}")
    image_ids = np.array([_int_key(k, source, "im_id") for k in raw], np.int64)
    lists = list(raw.values())
    for im_id, instances in zip(image_ids.tolist(), lists):
        if not isinstance(instances, list):
            raise _fail(source, f"im_id {im_id}", f"expected a list of {what}, got {_short(instances)}")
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
        _require_keys(inst, keys, source, locate(i))
    raise _fail(source, None, f"expected lists of {what}")  # unreachable after the checks


def _sorted_by_image(table: dict, image_ids: np.ndarray) -> dict:
    order = np.lexsort((table["inst_idx"], table["im_id"]))
    table = {k: v[order] for k, v in table.items()}
    table["image_ids"] = np.unique(image_ids).astype(np.int64)
    return table


# --------------------------------------------------------------------------------------------
# Parsers of in-memory JSON (shared by the readers and by the writers' self-check)


def _parse_scene_camera(raw: Any, source: Any) -> dict[int, SceneCamera]:
    if not isinstance(raw, dict):
        raise _fail(source, None, "expected a JSON object {im_id: {cam_K, depth_scale}}")
    im_ids, Ks, scales = [], [], []
    for key, entry in raw.items():
        im_id = _int_key(key, source, "im_id")
        _require_keys(entry, ("cam_K", "depth_scale"), source, f"im_id {im_id}")
        im_ids.append(im_id)
        Ks.append(entry["cam_K"])
        scales.append(entry["depth_scale"])

    def locate(i: int) -> str:
        return f"im_id {im_ids[i]}"

    K = _number_rows(Ks, 9, source, "cam_K", locate).reshape(-1, 3, 3)
    depth_scale = _scalar_column(scales, source, "depth_scale", locate, integer=False)
    bad = np.flatnonzero(
        (np.abs(K[:, 2] - (0.0, 0.0, 1.0)).max(axis=1, initial=0.0) > 1e-9)
        | (K[:, 0, 0] <= 0)
        | (K[:, 1, 1] <= 0)
        | (depth_scale <= 0)
    )
    if bad.size:
        i = int(bad[0])
        raise _fail(
            source,
            locate(i),
            f"cam_K {K[i].ravel().tolist()} / depth_scale "
            f"{depth_scale[i]}: expected fx, fy > 0, last row [0, 0, 1], depth_scale > 0",
        )
    return {im: SceneCamera(K=K[i], depth_scale=float(depth_scale[i])) for i, im in enumerate(im_ids)}


def _parse_scene_gt(raw: Any, source: Any) -> dict:
    image_ids, row_im, row_inst, cols, locate = _image_instances(raw, source, ("cam_R_m2c", "cam_t_m2c", "obj_id"))
    obj_id = _scalar_column(cols["obj_id"], source, "obj_id", locate, True)
    R = _number_rows(cols["cam_R_m2c"], 9, source, "cam_R_m2c", locate).reshape(-1, 3, 3)
    t = _number_rows(cols["cam_t_m2c"], 3, source, "cam_t_m2c", locate)
    _check_rotations(R, source, "cam_R_m2c", locate)
    table = {"im_id": row_im, "inst_idx": row_inst, "obj_id": obj_id, "cam_R_m2c": R, "cam_t_m2c": t}
    return _sorted_by_image(table, image_ids)


_GT_INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_visib", "px_count_valid", "visib_fract")


def _parse_scene_gt_info(raw: Any, source: Any) -> dict:
    image_ids, row_im, row_inst, cols, locate = _image_instances(raw, source, _GT_INFO_KEYS)
    table = {"im_id": row_im, "inst_idx": row_inst}
    for name in ("bbox_obj", "bbox_visib"):
        table[name] = _number_rows(cols[name], 4, source, name, locate, True)
    for name in ("px_count_all", "px_count_visib", "px_count_valid"):
        table[name] = _scalar_column(cols[name], source, name, locate, True)
        bad = np.flatnonzero(table[name] < 0)
        if bad.size:
            raise _fail(source, locate(int(bad[0])), f"{name} must be >= 0")
    fract = _scalar_column(cols["visib_fract"], source, "visib_fract", locate, False)
    bad = np.flatnonzero((fract < -FRACTION_TOLERANCE) | (fract > 1 + FRACTION_TOLERANCE))
    if bad.size:
        raise _fail(source, locate(int(bad[0])), f"visib_fract {fract[bad[0]]} must lie in [0, 1]")
    table["visib_fract"] = fract
    invisible_count = table["px_count_visib"] == 0
    for name in ("bbox_obj", "bbox_visib"):
        box = table[name]
        marker = (box == -1).all(axis=1)
        bad_marker = np.flatnonzero(marker & ~invisible_count)
        if bad_marker.size:
            i = int(bad_marker[0])
            raise _fail(
                source,
                locate(i),
                f"{name} [-1, -1, -1, -1] marks an invisible "
                f"instance but px_count_visib is {table['px_count_visib'][i]}",
            )
        bad = np.flatnonzero(~marker & ((box[:, 2] < 0) | (box[:, 3] < 0)))
        if bad.size:
            i = int(bad[0])
            raise _fail(
                source,
                locate(i),
                f"{name} {box[i].tolist()}: expected [x, y, w, h] "
                "with w, h >= 0, or [-1, -1, -1, -1] for an invisible instance",
            )
    return _sorted_by_image(table, image_ids)


def _parse_models_info(raw: Any, source: Any) -> dict[int, ModelInfo]:
    if not isinstance(raw, dict):
        raise _fail(source, None, "expected a JSON object {obj_id: {diameter, min_x, ...}}")
    keys = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
    out = {}
    for key, entry in raw.items():
        obj_id = _int_key(key, source, "obj_id")
        where = f"obj_id {obj_id}"
        _require_keys(entry, keys, source, where)
        for k in keys:
            if not _is_number(entry[k]):
                raise _fail(source, where, f"{k} must be a finite number, got {_short(entry[k])}")
        if entry["diameter"] <= 0:
            raise _fail(source, where, f"diameter {entry['diameter']} must be > 0 (mm)")
        size = np.array([entry["size_x"], entry["size_y"], entry["size_z"]], np.float64)
        if (size < 0).any():
            raise _fail(source, where, f"size_x/y/z {size.tolist()} must be >= 0 (mm)")

        def locate(i: int, where: str = where) -> str:
            return f"{where}, symmetry {i}"

        sym_d = entry.get("symmetries_discrete", [])
        if not isinstance(sym_d, list):
            raise _fail(source, where, "symmetries_discrete must be a list of 16-number lists")
        sym_d = _number_rows(sym_d, 16, source, "symmetries_discrete", locate).reshape(-1, 4, 4)
        bad = np.flatnonzero(np.abs(sym_d[:, 3] - (0, 0, 0, 1)).max(axis=1, initial=0) > 1e-6)
        if bad.size:
            raise _fail(source, locate(int(bad[0])), "symmetries_discrete: last row of the 4x4 must be [0, 0, 0, 1]")
        _check_rotations(sym_d[:, :3, :3], source, "symmetries_discrete", locate)
        sym_c = entry.get("symmetries_continuous", [])
        if not isinstance(sym_c, list):
            raise _fail(source, where, "symmetries_continuous must be a list of {axis, offset}")
        continuous = []
        for i, sym in enumerate(sym_c):
            _require_keys(sym, ("axis", "offset"), source, locate(i))
            axis, offset = (
                _number_rows([sym[k]], 3, source, f"symmetries_continuous {k}", lambda _, i=i: locate(i))[0]
                for k in ("axis", "offset")
            )
            if np.linalg.norm(axis) == 0:
                raise _fail(source, locate(i), "symmetries_continuous axis must be non-zero")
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


def _parse_test_targets(raw: Any, source: Any) -> dict:
    keys = ("scene_id", "im_id", "obj_id", "inst_count")
    if not isinstance(raw, list):
        raise _fail(source, None, f"expected a JSON list of {{{', '.join(keys)}}}")

    def locate(i: int) -> str:
        return f"target {i}"

    for i, entry in enumerate(raw):
        _require_keys(entry, keys, source, locate(i))
    cols = {k: _scalar_column([e[k] for e in raw], source, k, locate, True) for k in keys}
    bad = np.flatnonzero(cols["inst_count"] < 1)
    if bad.size:
        raise _fail(source, locate(int(bad[0])), "inst_count must be >= 1")
    order = np.lexsort((cols["obj_id"], cols["im_id"], cols["scene_id"]))
    cols = {k: v[order] for k, v in cols.items()}
    key = np.stack([cols["scene_id"], cols["im_id"], cols["obj_id"]], axis=1)
    dup = np.flatnonzero((key[1:] == key[:-1]).all(axis=1))
    if dup.size:
        s, im, o = key[dup[0]].tolist()
        raise _fail(source, None, f"scene {s}, im_id {im}, obj_id {o} is listed twice")
    return cols


# --------------------------------------------------------------------------------------------
# Readers


def load_models_info(path: str | os.PathLike) -> dict[int, ModelInfo]:
    """models_info.json -> {obj_id: ModelInfo} (mm)."""
    return _parse_models_info(_read_json(Path(path)), Path(path))


def _ply_vertex_properties(path: Path) -> list[str]:
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise BopFormatError(f"{path}: not a PLY file (first line is not 'ply')")
        props, in_vertex = [], False
        for _ in range(200):
            line = f.readline().decode("ascii", "replace").split()
            if not line:
                continue
            if line[0] == "end_header":
                return props
            if line[0] == "element":
                in_vertex = line[1] == "vertex"
            elif line[0] == "property" and in_vertex:
                props.append(line[-1])
    raise BopFormatError(f"{path}: PLY header without end_header")


def load_ply(path: str | os.PathLike) -> PlyMesh:
    """A .ply mesh (BOP models: mm, per-vertex normals and colours) -> PlyMesh."""
    import trimesh  # heavy; only needed here

    path = _require_file(path)
    props = _ply_vertex_properties(path)
    try:
        # process=False keeps the file's vertex order, count and normals; force="mesh" would
        # drop the stored normals (trimesh 5.2 recomputes them).
        mesh = trimesh.load(path, file_type="ply", process=False)
    except Exception as err:  # trimesh raises many types for bad files
        raise BopFormatError(f"{path}: cannot read PLY mesh ({type(err).__name__}: {err})") from None
    if not isinstance(mesh, trimesh.Trimesh):
        raise BopFormatError(f"{path}: expected a triangle mesh, got {type(mesh).__name__}")
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise BopFormatError(f"{path}: expected vertices with x, y, z, got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise BopFormatError(f"{path}: expected triangle faces, got {faces.shape}")
    colors = None
    if "red" in props and getattr(mesh.visual, "kind", None) == "vertex":
        colors = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.uint8)
    normals = np.asarray(mesh.vertex_normals, np.float64) if "nx" in props else None
    return PlyMesh(vertices=vertices, faces=faces, colors=colors, normals=normals)


def load_model_points(models_dir: str | os.PathLike, obj_id: int) -> np.ndarray:
    """Vertices (N, 3) mm of models_dir/obj_%06d.ply."""
    return load_ply(Path(models_dir) / f"obj_{obj_id:06d}.ply").vertices


def load_scene_camera(path: str | os.PathLike) -> dict[int, SceneCamera]:
    """scene_camera.json -> {im_id: SceneCamera}."""
    return _parse_scene_camera(_read_json(Path(path)), Path(path))


def load_scene_gt(path: str | os.PathLike) -> dict[int, list[GtPose]]:
    """scene_gt.json -> {im_id: [GtPose, ...]} in file instance order."""
    return dict(_gt_from_table(_parse_scene_gt(_read_json(Path(path)), Path(path))))


def load_scene_gt_info(path: str | os.PathLike) -> dict[int, list[GtInfo]]:
    """scene_gt_info.json -> {im_id: [GtInfo, ...]} in file instance order."""
    return dict(_gt_info_from_table(_parse_scene_gt_info(_read_json(Path(path)), Path(path))))


def _group_rows(table: dict) -> dict[int, range]:
    im = table["im_id"]
    starts = np.searchsorted(im, table["image_ids"], side="left")
    ends = np.searchsorted(im, table["image_ids"], side="right")
    return {int(i): range(int(s), int(e)) for i, s, e in zip(table["image_ids"], starts, ends)}


class _ImageRecords(Mapping):
    """Read-only {im_id: [record, ...]} whose lists are built on first access from the flat
    table: a PBR split has millions of instances, most code reads only gt_table."""

    def __init__(self, rows: dict[int, range], build: Callable[[int], Any]):
        self._rows, self._build, self._cache = rows, build, {}

    def __getitem__(self, im_id: int) -> list:
        if im_id not in self._cache:
            self._cache[im_id] = [self._build(r) for r in self._rows[im_id]]
        return self._cache[im_id]

    def __iter__(self):
        return iter(self._rows)

    def __len__(self) -> int:
        return len(self._rows)


def _gt_from_table(table: dict) -> _ImageRecords:
    obj, R, t = table["obj_id"], table["cam_R_m2c"], table["cam_t_m2c"]
    return _ImageRecords(_group_rows(table), lambda r: GtPose(obj_id=int(obj[r]), cam_R_m2c=R[r], cam_t_m2c=t[r]))


def _gt_info_from_table(table: dict) -> _ImageRecords:
    return _ImageRecords(
        _group_rows(table),
        lambda r: GtInfo(
            bbox_obj=table["bbox_obj"][r],
            bbox_visib=table["bbox_visib"][r],
            px_count_all=int(table["px_count_all"][r]),
            px_count_visib=int(table["px_count_visib"][r]),
            px_count_valid=int(table["px_count_valid"][r]),
            visib_fract=float(table["visib_fract"][r]),
        ),
    )


def load_test_targets(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """test_targets_bop19.json -> int64 arrays scene_id, im_id, obj_id, inst_count, sorted."""
    return _parse_test_targets(_read_json(Path(path)), Path(path))


def _load_scene(scene_dir: Path, scene_id: int, models_info: Mapping[int, ModelInfo]) -> Scene:
    camera = load_scene_camera(scene_dir / "scene_camera.json")
    gt_path, info_path = scene_dir / "scene_gt.json", scene_dir / "scene_gt_info.json"
    gt = _parse_scene_gt(_read_json(gt_path), gt_path)
    info = _parse_scene_gt_info(_read_json(info_path), info_path)
    if not (np.array_equal(gt["image_ids"], info["image_ids"]) and np.array_equal(gt["im_id"], info["im_id"])):
        gt_rows, info_rows = _group_rows(gt), _group_rows(info)
        for im in sorted(set(gt_rows) | set(info_rows)):
            n_gt, n_info = len(gt_rows.get(im, ())), len(info_rows.get(im, ()))
            if im not in gt_rows or im not in info_rows or n_gt != n_info:
                raise BopFormatError(
                    f"{info_path}: im_id {im}: {n_info if im in info_rows else 'no'} instances "
                    f"but {gt_path.name} has {n_gt if im in gt_rows else 'no entry'}; expected "
                    "one gt_info entry per scene_gt instance"
                )
    missing_cam = np.setdiff1d(gt["image_ids"], np.array(sorted(camera), np.int64))
    if missing_cam.size:
        raise BopFormatError(
            f"{scene_dir / 'scene_camera.json'}: no entry for im_id {int(missing_cam[0])} of {gt_path.name}"
        )
    unknown = np.setdiff1d(gt["obj_id"], np.array(sorted(models_info), np.int64))
    if unknown.size:
        row = int(np.flatnonzero(gt["obj_id"] == unknown[0])[0])
        raise BopFormatError(
            f"{gt_path}: im_id {gt['im_id'][row]}, instance {gt['inst_idx'][row]}: obj_id "
            f"{int(unknown[0])} is not in models_info.json (has {sorted(models_info)})"
        )
    cam_ids = gt["im_id"]
    Ks = np.stack([camera[int(i)].K for i in gt["image_ids"]]) if len(gt["image_ids"]) else np.zeros((0, 3, 3))
    scales = np.array([camera[int(i)].depth_scale for i in gt["image_ids"]], np.float64)
    at = np.searchsorted(gt["image_ids"], cam_ids)
    instances = {
        "scene_id": np.full(len(cam_ids), scene_id, np.int64),
        "im_id": cam_ids,
        "inst_idx": gt["inst_idx"],
        "obj_id": gt["obj_id"],
        "cam_R_m2c": gt["cam_R_m2c"],
        "cam_t_m2c": gt["cam_t_m2c"],
        "K": Ks[at].reshape(len(cam_ids), 3, 3),
        "depth_scale": scales[at].reshape(len(cam_ids)),
        **{k: info[k] for k in _GT_INFO_KEYS},
    }
    return Scene(
        scene_id=scene_id,
        path=scene_dir,
        camera=camera,
        gt=_gt_from_table(gt),
        gt_info=_gt_info_from_table(info),
        instances=instances,
    )


def list_splits(root: str | os.PathLike) -> list[str]:
    """Split folders of a BOP dataset root: those holding at least one %06d scene folder."""
    root = Path(root)
    if not root.is_dir():
        raise BopFormatError(f"{root}: dataset root not found")
    return sorted(
        p.name
        for p in root.iterdir()
        if p.is_dir()
        and p.name != "models"
        and not p.name.startswith("models_")
        and any(s.is_dir() and s.name.isdigit() for s in p.iterdir())
    )


def load_dataset(root: str | os.PathLike, split: str, scene_ids: Iterable[int] | None = None) -> BopDataset:
    """Read and cross-check root/models/models_info.json and every root/SPLIT/%06d scene
    (scene_camera, scene_gt, scene_gt_info). Images are only located, by image_path."""
    root = Path(root)
    if not root.is_dir():
        raise BopFormatError(f"{root}: dataset root not found")
    split_dir = root / split
    if not split_dir.is_dir():
        raise BopFormatError(f"{split_dir}: split folder not found (splits here: {list_splits(root)})")
    models_info = load_models_info(root / "models" / "models_info.json")
    if scene_ids is None:
        ids = sorted(int(p.name) for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
        if not ids:
            raise BopFormatError(f"{split_dir}: no scene folders (%06d) found")
    else:
        ids = sorted(int(s) for s in scene_ids)
    scenes = {}
    for scene_id in ids:
        scene_dir = split_dir / f"{scene_id:06d}"
        if not scene_dir.is_dir():
            raise BopFormatError(f"{scene_dir}: scene {scene_id} folder not found")
        scenes[scene_id] = _load_scene(scene_dir, scene_id, models_info)
    return BopDataset(root=root, split=split, models_info=models_info, scenes=scenes)


GT_TABLE_KEYS = (
    "scene_id",
    "im_id",
    "inst_idx",
    "obj_id",
    "cam_R_m2c",
    "cam_t_m2c",
    "K",
    "depth_scale",
) + _GT_INFO_KEYS


def gt_table(dataset: BopDataset, obj_ids: Iterable[int] | None = None) -> dict[str, np.ndarray]:
    """One row per GT instance, sorted by (scene_id, im_id, inst_idx): ids int64, cam_R_m2c
    (N,3,3), cam_t_m2c (N,3) mm, K (N,3,3), depth_scale, boxes (N,4) px, pixel counts,
    visib_fract. obj_ids keeps only those objects."""
    scenes = [dataset.scenes[s].instances for s in sorted(dataset.scenes)]
    table = {k: np.concatenate([s[k] for s in scenes]) for k in GT_TABLE_KEYS}
    if obj_ids is not None:
        keep = np.isin(table["obj_id"], np.fromiter(obj_ids, np.int64))
        table = {k: v[keep] for k, v in table.items()}
    return table


# --------------------------------------------------------------------------------------------
# Writers (used by the synthetic generator): BOP layout, checked, atomic


def _roundtrip(raw: Any) -> Any:
    # Normalise numpy values to JSON types so the writers check exactly what the readers read.
    return json.loads(atomic.bop_json_text(raw))


def _write_json(path, raw: Any) -> None:
    atomic.write_json(path, raw, layout="bop")


def _flat(values: Any) -> list:
    return np.asarray(values).reshape(-1).tolist()


def write_scene_camera(path: str | os.PathLike, cameras: Mapping[int, SceneCamera]) -> None:
    """{im_id: SceneCamera} -> scene_camera.json (cam_K row-major, depth_scale)."""
    raw = _roundtrip(
        {str(int(im)): {"cam_K": _flat(c.K), "depth_scale": float(c.depth_scale)} for im, c in cameras.items()}
    )
    _parse_scene_camera(raw, Path(path))
    _write_json(path, raw)


def write_scene_gt(path: str | os.PathLike, gt: Mapping[int, Sequence[GtPose]]) -> None:
    """{im_id: [GtPose]} -> scene_gt.json (cam_R_m2c row-major, cam_t_m2c mm, obj_id)."""
    raw = _roundtrip(
        {
            str(int(im)): [
                {"cam_R_m2c": _flat(p.cam_R_m2c), "cam_t_m2c": _flat(p.cam_t_m2c), "obj_id": int(p.obj_id)}
                for p in poses
            ]
            for im, poses in gt.items()
        }
    )
    _parse_scene_gt(raw, Path(path))
    _write_json(path, raw)


def write_scene_gt_info(path: str | os.PathLike, gt_info: Mapping[int, Sequence[GtInfo]]) -> None:
    """{im_id: [GtInfo]} -> scene_gt_info.json."""
    raw = _roundtrip(
        {
            str(int(im)): [
                {
                    "bbox_obj": _flat(g.bbox_obj),
                    "bbox_visib": _flat(g.bbox_visib),
                    "px_count_all": g.px_count_all,
                    "px_count_valid": g.px_count_valid,
                    "px_count_visib": g.px_count_visib,
                    "visib_fract": float(g.visib_fract),
                }
                for g in infos
            ]
            for im, infos in gt_info.items()
        }
    )
    _parse_scene_gt_info(raw, Path(path))
    _write_json(path, raw)


def write_models_info(path: str | os.PathLike, models_info: Mapping[int, ModelInfo]) -> None:
    """{obj_id: ModelInfo} -> models_info.json (symmetry keys only where there are some)."""
    raw = {}
    for obj_id, info in models_info.items():
        entry = {"diameter": float(info.diameter)}
        entry.update({f"min_{a}": float(v) for a, v in zip("xyz", np.ravel(info.min_xyz))})
        entry.update({f"size_{a}": float(v) for a, v in zip("xyz", np.ravel(info.size_xyz))})
        if len(info.symmetries_discrete):
            entry["symmetries_discrete"] = [_flat(s) for s in info.symmetries_discrete]
        if len(info.symmetries_continuous):
            entry["symmetries_continuous"] = [
                {"axis": _flat(a), "offset": _flat(o)} for a, o in info.symmetries_continuous
            ]
        raw[str(int(obj_id))] = entry
    raw = _roundtrip(raw)
    _parse_models_info(raw, Path(path))
    _write_json(path, raw)


def write_test_targets(path: str | os.PathLike, targets: Mapping[str, Any]) -> None:
    """Arrays scene_id, im_id, obj_id, inst_count -> test_targets_bop19.json, sorted."""
    path = Path(path)
    keys = ("im_id", "inst_count", "obj_id", "scene_id")
    missing = [k for k in keys if k not in targets]
    if missing:
        raise _fail(path, None, f"targets miss key(s) {missing}")
    cols = {k: _flat(targets[k]) for k in keys}
    if len({len(v) for v in cols.values()}) != 1:
        raise _fail(path, None, f"targets columns differ in length { {k: len(v) for k, v in cols.items()} }")
    raw = _roundtrip([dict(zip(keys, row)) for row in zip(*(cols[k] for k in keys))])
    parsed = _parse_test_targets(raw, path)
    _write_json(path, [dict(zip(keys, row)) for row in zip(*(parsed[k].tolist() for k in keys))])
