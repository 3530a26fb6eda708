"""BOP-format files in and out, validated (bop_toolkit docs/bop_datasets_format.md); no pyrender.

Units: translations in mm, rotations 3x3 (row-major in the files), boxes [x, y, w, h] in px.
Every reader checks what it reads and raises BopFormatError with one line naming the file,
the scene / image / instance and what was expected. Every writer runs the same checks on what
it is about to write and writes atomically (temporary name, then os.replace), so a file on disk
is either complete and valid or absent. The format's types, tolerances and parsers are
cvmljax.bopkit.bop_format's (its types and the visibility rule are re-exported here).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cvmljax.bopkit.bop_format import (
    GT_INFO_KEYS,
    BopDataset,
    BopFormatError,
    GtInfo,
    GtPose,
    ModelInfo,
    PlyMesh,
    Scene,
    SceneCamera,
    fail,
    parse_models_info,
    parse_scene_camera,
    parse_scene_gt,
    parse_scene_gt_info,
    parse_test_targets,
    read_json,
    require_file,
)

# Re-exported beside the types above: callers name them bop.IMAGE_EXTENSIONS, bop.MIN_VISIB_FRACT.
from cvmljax.bopkit.bop_format import IMAGE_EXTENSIONS as IMAGE_EXTENSIONS
from cvmljax.bopkit.bop_format import MIN_VISIB_FRACT as MIN_VISIB_FRACT
from cvmljax.core import atomic

# --------------------------------------------------------------------------------------------
# Readers


def load_models_info(path: str | os.PathLike) -> dict[int, ModelInfo]:
    """models_info.json -> {obj_id: ModelInfo} (mm)."""
    return parse_models_info(read_json(Path(path)), Path(path))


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

    path = require_file(path)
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


def eval_models_dir(root: str | os.PathLike) -> Path:
    """A dataset's models_eval/ (what BOP's metrics use) where it holds a models_info.json, else its
    models/ (synthetic datasets, whose meshes are already small; docs/method.md, Metrics and BOP19)."""
    root = Path(root)
    return root / "models_eval" if (root / "models_eval" / "models_info.json").is_file() else root / "models"


def load_eval_models(root: str | os.PathLike, obj_ids: Iterable[int]) -> tuple[dict[int, ModelInfo], dict]:
    """(models_info, {obj_id: points (P, 3) mm}) of eval_models_dir(root): what the pose errors of
    those objects are computed with."""
    models_dir = eval_models_dir(root)
    return load_models_info(models_dir / "models_info.json"), {o: load_model_points(models_dir, o) for o in obj_ids}


def load_scene_camera(path: str | os.PathLike) -> dict[int, SceneCamera]:
    """scene_camera.json -> {im_id: SceneCamera}."""
    return parse_scene_camera(read_json(Path(path)), Path(path))


def load_scene_gt(path: str | os.PathLike) -> dict[int, list[GtPose]]:
    """scene_gt.json -> {im_id: [GtPose, ...]} in file instance order."""
    return dict(_gt_from_table(parse_scene_gt(read_json(Path(path)), Path(path))))


def load_scene_gt_info(path: str | os.PathLike) -> dict[int, list[GtInfo]]:
    """scene_gt_info.json -> {im_id: [GtInfo, ...]} in file instance order."""
    return dict(_gt_info_from_table(parse_scene_gt_info(read_json(Path(path)), Path(path))))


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
    return parse_test_targets(read_json(Path(path)), Path(path))


def _load_scene(scene_dir: Path, scene_id: int, models_info: Mapping[int, ModelInfo]) -> Scene:
    camera = load_scene_camera(scene_dir / "scene_camera.json")
    gt_path, info_path = scene_dir / "scene_gt.json", scene_dir / "scene_gt_info.json"
    gt = parse_scene_gt(read_json(gt_path), gt_path)
    info = parse_scene_gt_info(read_json(info_path), info_path)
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
        **{k: info[k] for k in GT_INFO_KEYS},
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
) + GT_INFO_KEYS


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
    parse_scene_camera(raw, Path(path))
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
    parse_scene_gt(raw, Path(path))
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
    parse_scene_gt_info(raw, Path(path))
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
    parse_models_info(raw, Path(path))
    _write_json(path, raw)


def write_test_targets(path: str | os.PathLike, targets: Mapping[str, Any]) -> None:
    """Arrays scene_id, im_id, obj_id, inst_count -> test_targets_bop19.json, sorted."""
    path = Path(path)
    keys = ("im_id", "inst_count", "obj_id", "scene_id")
    missing = [k for k in keys if k not in targets]
    if missing:
        raise fail(path, None, f"targets miss key(s) {missing}")
    cols = {k: _flat(targets[k]) for k in keys}
    if len({len(v) for v in cols.values()}) != 1:
        raise fail(path, None, f"targets columns differ in length { {k: len(v) for k, v in cols.items()} }")
    raw = _roundtrip([dict(zip(keys, row)) for row in zip(*(cols[k] for k in keys))])
    parsed = parse_test_targets(raw, path)
    _write_json(path, [dict(zip(keys, row)) for row in zip(*(parsed[k].tolist() for k in keys))])
