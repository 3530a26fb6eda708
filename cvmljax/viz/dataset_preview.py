"""Looking at a BOP dataset: per-split, per-object statistics and a preview grid of images with
their ground-truth visible boxes and projected model bounding boxes."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import atomic, images
from cvmljax.core.geometry import BOX_EDGES, GeometryError, box_corners, project_points

# docs/method.md, Data and crops: instances below this visible fraction are not used for training.
MIN_VISIB_FRACT = bop.MIN_VISIB_FRACT
# The distance reported per object: the camera-frame depth of the model origin.
DISTANCE = "t_z (cam_t_m2c z, mm)"
TABLE_COLUMNS = (
    "split",
    "obj_id",
    "instances",
    f"visib>={MIN_VISIB_FRACT:g}",
    "t_z min",
    "t_z max",
    "visib min",
    "visib max",
)


def _images_on_disk(dataset: bop.BopDataset, kind: str = "rgb") -> list[tuple[int, int]]:
    """(scene_id, im_id) with ground truth whose image file exists (one listdir per scene)."""
    found = []
    for scene_id, scene in sorted(dataset.scenes.items()):
        folder = scene.path / kind
        if not folder.is_dir():
            continue
        stems = {
            int(name.split(".")[0])
            for name in os.listdir(folder)
            if name.split(".")[0].isdigit() and os.path.splitext(name)[1].lower() in bop.IMAGE_EXTENSIONS
        }
        found += [(scene_id, im) for im in sorted(scene.gt) if im in stems]
    return found


def _range(values: np.ndarray) -> tuple[float | None, float | None]:
    return (float(values.min()), float(values.max())) if len(values) else (None, None)


def summarize_split(dataset: bop.BopDataset) -> dict[str, Any]:
    """Counts and ranges of one split: per object the number of GT instances, how many have
    visib_fract >= MIN_VISIB_FRACT, the t_z range (mm) and the visib_fract range."""
    table = bop.gt_table(dataset)
    objects = {}
    for obj_id in sorted(set(table["obj_id"].tolist()) | set(dataset.models_info)):
        rows = table["obj_id"] == obj_id
        t_z = table["cam_t_m2c"][rows, 2]
        visib = table["visib_fract"][rows]
        objects[obj_id] = {
            "instances": int(rows.sum()),
            "usable": int((visib >= MIN_VISIB_FRACT).sum()),
            "t_z_mm": _range(t_z),
            "visib_fract": _range(visib),
        }
    return {
        "scenes": len(dataset.scenes),
        "images": sum(len(s.gt) for s in dataset.scenes.values()),
        "rgb_on_disk": len(_images_on_disk(dataset)),
        "instances": int(len(table["obj_id"])),
        "usable": int((table["visib_fract"] >= MIN_VISIB_FRACT).sum()),
        "objects": objects,
    }


def summarize_dataset(root: str | os.PathLike, splits: Sequence[str] | None = None) -> dict:
    """summarize_split for each split folder of root (all present unless splits is given)."""
    root = Path(root)
    splits = list(splits) if splits else bop.list_splits(root)
    if not splits:
        raise bop.BopFormatError(f"{root}: no split folder with %06d scenes found")
    return {
        "root": str(root),
        "distance": DISTANCE,
        "min_visib_fract": MIN_VISIB_FRACT,
        "splits": {split: summarize_split(bop.load_dataset(root, split)) for split in splits},
    }


def format_summary(summary: dict) -> str:
    """The summary as an aligned text table, one row per split and object."""

    def num(v: float | None, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    rows = [TABLE_COLUMNS]
    notes = []
    for split, s in summary["splits"].items():
        notes.append(
            f"{split}: {s['scenes']} scene(s), {s['images']} images with ground truth "
            f"({s['rgb_on_disk']} rgb on disk), {s['instances']} instances, "
            f"{s['usable']} with visib_fract >= {summary['min_visib_fract']:g}"
        )
        for obj_id, o in s["objects"].items():
            rows.append(
                (
                    split,
                    str(obj_id),
                    str(o["instances"]),
                    str(o["usable"]),
                    num(o["t_z_mm"][0], ".1f"),
                    num(o["t_z_mm"][1], ".1f"),
                    num(o["visib_fract"][0], ".3f"),
                    num(o["visib_fract"][1], ".3f"),
                )
            )
    widths = [max(len(r[i]) for r in rows) for i in range(len(TABLE_COLUMNS))]
    lines = [
        "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip() for r in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join([f"dataset {summary['root']}; distance = {summary['distance']}", *notes, "", *lines])


def _colour(obj_id: int) -> tuple[int, int, int]:
    # A fixed, well-separated hue per object (BGR for OpenCV).
    import colorsys

    r, g, b = colorsys.hsv_to_rgb((obj_id * 0.618034) % 1.0, 0.9, 1.0)
    return int(255 * b), int(255 * g), int(255 * r)


def draw_ground_truth(image_bgr: np.ndarray, dataset: bop.BopDataset, scene_id: int, im_id: int) -> np.ndarray:
    """A copy of the image with each instance's bbox_visib (thin rectangle) and its model
    bounding box projected with the GT pose (12 edges), labelled with obj_id."""
    import cv2

    out = image_bgr.copy()
    scene = dataset.scenes[scene_id]
    K = scene.camera[im_id].K
    for pose, info in zip(scene.gt[im_id], scene.gt_info[im_id]):
        colour = _colour(pose.obj_id)
        model = dataset.models_info[pose.obj_id]
        try:
            uv = project_points(box_corners(model.min_xyz, model.size_xyz), pose.cam_R_m2c, pose.cam_t_m2c, K)
        except GeometryError:
            uv = None  # a corner behind the camera has no image: draw the 2D box only
        if uv is not None:
            pts = np.round(uv).astype(np.int32)
            for a, b in BOX_EDGES:
                cv2.line(out, tuple(pts[a].tolist()), tuple(pts[b].tolist()), colour, 1, cv2.LINE_AA)
        if info.px_count_visib > 0:
            x, y, w, h = (int(v) for v in info.bbox_visib)
            cv2.rectangle(out, (x, y), (x + w, y + h), colour, 2)
            cv2.putText(
                out, str(pose.obj_id), (x + 2, max(y - 4, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA
            )
    return out


def _read_image(path: Path) -> np.ndarray:
    """The image as OpenCV's BGR (the drawing is in BGR); grey datasets become three channels."""
    try:
        return np.ascontiguousarray(images.read_rgb(path, allow_gray=True)[:, :, ::-1])
    except images.ImageError as err:
        raise bop.BopFormatError(str(err)) from None


def write_preview(
    dataset: bop.BopDataset, out_path: str | os.PathLike, count: int = 6, columns: int = 3
) -> list[tuple[int, int]]:
    """Draw up to count images of the split that exist on disk (evenly spread over them) with
    draw_ground_truth, tile them at most columns wide into one PNG (atomic write); returns the
    (scene_id, im_id) drawn."""
    import cv2

    out_path = Path(out_path)
    available = _images_on_disk(dataset, "rgb") or _images_on_disk(dataset, "gray")
    if not available:
        raise bop.BopFormatError(
            f"{dataset.root / dataset.split}: no rgb or gray image of an "
            "image with ground truth is on disk; nothing to preview"
        )
    picks = sorted({int(i) for i in np.linspace(0, len(available) - 1, min(count, len(available)))})
    chosen = [available[i] for i in picks]
    tiles = []
    for scene_id, im_id in chosen:
        kind = "rgb" if (dataset.scenes[scene_id].path / "rgb").is_dir() else "gray"
        tile = draw_ground_truth(_read_image(dataset.image_path(scene_id, im_id, kind)), dataset, scene_id, im_id)
        cv2.putText(
            tile,
            f"{dataset.split} scene {scene_id} im {im_id}",
            (8, 22),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6,
            (255, 255, 255),
            2,
            cv2.LINE_AA,
        )
        tiles.append(tile)
    h = max(t.shape[0] for t in tiles)
    w = max(t.shape[1] for t in tiles)
    columns = min(columns, int(np.ceil(np.sqrt(len(tiles)))))  # 4 images: 2x2, not 3+1
    rows = -(-len(tiles) // columns)
    grid = np.zeros((rows * h, columns * w, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        grid[r * h : r * h + tile.shape[0], c * w : c * w + tile.shape[1]] = tile
    atomic.write_png(out_path, grid[:, :, ::-1])  # tiles are OpenCV's BGR
    return chosen
