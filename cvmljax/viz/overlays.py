"""Pose-overlay PNGs: the model's 3D bounding box projected under GT and estimated poses.

The box is the axis-aligned model box of models_info.json (min, size -> geometry.box_corners),
its 12 edges drawn with OpenCV: the ground truth in green, each estimate in its own colour.
Crop overlays project through the crop-aware intrinsics of the crop window (crop.window_intrinsics),
so they are drawn in the crop's own pixels; image overlays project with the image's K onto the
dataset's RGB image. Every PNG is written under a temporary name and renamed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import atomic, crop, geometry
from cvmljax.core.geometry import BOX_EDGES
from cvmljax.core.heads_config import METHOD_READOUTS
from cvmljax.core.images import ImageError, read_rgb
from cvmljax.data import shards

GT_COLOUR = (0, 200, 0)  # RGB
READOUT_COLOURS = {
    "cvml": (230, 30, 30),
    "codebook": (40, 110, 255),
    "chance": (200, 0, 200),
    "mean_rotation": (230, 160, 0),
}


class OverlayError(ValueError):
    """An overlay that cannot be drawn (no image, bad arrays), in one line."""


def draw_box(image_HxWx3: np.ndarray, corners_uv_8x2: np.ndarray, colour, thickness: int = 1) -> np.ndarray:
    """A copy of an RGB uint8 image with the 12 edges of a projected box (8 corners, px) drawn."""
    out = np.ascontiguousarray(image_HxWx3, dtype=np.uint8).copy()
    uv = np.asarray(corners_uv_8x2, np.float64)
    if uv.shape != (8, 2):
        raise OverlayError(f"draw_box: expected 8x2 corner pixels, got shape {uv.shape}")
    if not np.all(np.isfinite(uv)):
        return out
    # Sub-pixel positions (4 fractional bits): thin boxes on small crops stay where they belong.
    fixed = np.round(uv * 16).astype(np.int64)
    limit = 1 << 20  # keep far-off corners inside OpenCV's coordinate range
    fixed = np.clip(fixed, -limit, limit)
    for a, b in BOX_EDGES:
        cv2.line(
            out,
            tuple(int(v) for v in fixed[a]),
            tuple(int(v) for v in fixed[b]),
            tuple(int(c) for c in colour),
            thickness,
            cv2.LINE_AA,
            shift=4,
        )
    return out


def project_box(info: bop.ModelInfo, R_3x3, t_3, K_3x3) -> np.ndarray | None:
    """The model box's 8 corners (8, 2) px under a pose, or None if a corner is behind the camera."""
    try:
        return geometry.project_points(geometry.box_corners(info.min_xyz, info.size_xyz), R_3x3, t_3, K_3x3)
    except geometry.GeometryError:
        return None


def draw_poses(image, info: bop.ModelInfo, K_3x3, gt, estimates, thickness: int = 1) -> np.ndarray:
    """GT (R, t) in green, then each (R, t, colour) of `estimates` on top."""
    out = np.asarray(image, np.uint8)
    for R, t, colour in [(*gt, GT_COLOUR)] + list(estimates):
        uv = project_box(info, R, t, K_3x3)
        if uv is not None:
            out = draw_box(out, uv, colour, thickness)
    return out


def crop_overlay(crop_SxSx3, window, K_3x3, info: bop.ModelInfo, gt, estimates) -> np.ndarray:
    """Boxes drawn on an input crop: projected with the crop-aware intrinsics of its window."""
    S = int(crop_SxSx3.shape[0])
    x0, y0, side = (float(v) for v in window)
    K_crop = crop.window_intrinsics(K_3x3, x0, y0, side, S)
    return draw_poses(crop_SxSx3, info, K_crop, gt, estimates, thickness=1)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((14, image.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (2, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, image], axis=0)


def grid(images: list[np.ndarray], cols: int, sep: int = 2) -> np.ndarray:
    """Equal-size RGB images in rows of `cols`, white bands of `sep` px between."""
    if not images:
        raise OverlayError("grid: no images")
    h, w = images[0].shape[:2]
    rows = -(-len(images) // cols)
    out = np.full((rows * (h + sep) - sep, cols * (w + sep) - sep, 3), 255, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[r * (h + sep) : r * (h + sep) + h, c * (w + sep) : c * (w + sep) + w] = im
    return out


def legend(readouts, width: int) -> np.ndarray:
    """A white strip naming the colours: GT and each read-out."""
    bar = np.full((16, width, 3), 255, np.uint8)
    x = 3
    for name, colour in [("GT", GT_COLOUR)] + [(r, READOUT_COLOURS[r]) for r in readouts]:
        cv2.line(bar, (x, 8), (x + 12, 8), colour, 2)
        cv2.putText(bar, name, (x + 15, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        x += 20 + 7 * len(name)
    return bar


def sample_rows(n: int, count: int, seed: int = 0) -> np.ndarray:
    """A seeded sorted sample of min(count, n) row indices."""
    return np.sort(np.random.default_rng(seed).permutation(n)[: min(count, n)])


def crop_sheet(
    poses, crops, info: bop.ModelInfo, rows, readouts=METHOD_READOUTS, scale: int | None = None
) -> np.ndarray:
    """A labelled grid of crops (rows of `crops`) with GT and read-out boxes, upscaled `scale` x.

    poses: cvmljax.pose.readout.SplitPoses whose rows match `crops` (latents are in shard row order).
    The crop is upscaled first (default: to about 128 px) and the boxes drawn at that size, so
    thin lines stay legible on small crops.
    """
    tiles = []
    if scale is None:
        scale = max(1, 128 // int(crops.shape[1]))
    m = poses.meta
    for i in rows:
        image = np.asarray(crops[int(i)], np.uint8)
        if scale != 1:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        x0, y0, side = m["crop_window"][i]
        # The upscaled crop is the same window seen at scale x the resolution.
        estimates = [(poses.R[r][i], poses.t[i], READOUT_COLOURS[r]) for r in readouts]
        tile = crop_overlay(image, (x0, y0, side), m["K"][i], info, (m["cam_R_m2c"][i], m["cam_t_m2c"][i]), estimates)
        tiles.append(_label(tile, f"s{int(m['scene_id'][i])} im{int(m['im_id'][i])}"))
    sheet = grid(tiles, cols=min(4, len(tiles)))
    return np.concatenate([legend(readouts, sheet.shape[1]), sheet], axis=0)


def image_overlay(image_rgb, entries, readouts=METHOD_READOUTS) -> np.ndarray:
    """All objects of one image: entries = [(ModelInfo, K, (R_gt, t_gt), {readout: (R, t)})]."""
    out = np.asarray(image_rgb, np.uint8)
    for info, K, gt, est in entries:
        out = draw_poses(out, info, K, gt, [(est[r][0], est[r][1], READOUT_COLOURS[r]) for r in readouts], thickness=2)
    return np.concatenate([legend(readouts, out.shape[1]), out], axis=0)


def showcase_sheet(entries, readouts=METHOD_READOUTS, size: int = 128) -> np.ndarray:
    """One sheet that shows the method working: per entry (label, crop, reconstruction, poses,
    row, info) three tiles, the input crop, the autoencoder's reconstruction of it and the crop
    with the GT and read-out boxes, upscaled to `size` px; entries in rows of up to three."""
    tiles = []
    for label, crop_img, recon, poses, i, info in entries:
        scale = max(1, size // int(crop_img.shape[0]))
        up = lambda a: cv2.resize(np.asarray(a, np.uint8), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)  # noqa: E731
        m = poses.meta
        estimates = [(poses.R[r][i], poses.t[i], READOUT_COLOURS[r]) for r in readouts]
        boxes = crop_overlay(
            up(crop_img), m["crop_window"][i], m["K"][i], info, (m["cam_R_m2c"][i], m["cam_t_m2c"][i]), estimates
        )
        tiles += [_label(up(crop_img), f"{label}: input"), _label(up(recon), "reconstruction"), _label(boxes, "poses")]
    sheet = grid(tiles, cols=3 * min(3, max(1, len(entries))))
    return np.concatenate([legend(readouts, sheet.shape[1]), sheet], axis=0)


def write_split_overlays(
    out_dir,
    poses_list,
    models_info: dict,
    *,
    crops_per_object: int = 8,
    images: int = 4,
    readouts=METHOD_READOUTS,
    seed: int = 0,
) -> list[Path]:
    """Crop sheets (one per object) and full-image overlays (a seeded sample of images) as PNGs.

    poses_list: cvmljax.pose.readout.SplitPoses, one per object of one split; their info names the
    shard folder (crops) and the dataset root and split (images, read with cv2).
    Returns the written paths. Images missing from the dataset are skipped.
    """
    out_dir = Path(out_dir)
    written = []
    for poses in poses_list:
        info = models_info[poses.obj_id]
        crops = shards.open_shards(poses.info["shard_dir"]).crops
        if len(crops) != len(poses):
            raise OverlayError(f"{poses.info['shard_dir']}: {len(crops)} crops, {len(poses)} poses")
        rows = sample_rows(len(poses), crops_per_object, seed)
        sheet = crop_sheet(poses, crops, info, rows, readouts)
        written.append(atomic.write_png(out_dir / f"crops_obj{poses.obj_id:06d}.png", sheet))

    if not poses_list or images <= 0:
        return written
    root, split = poses_list[0].info.get("source_root"), poses_list[0].info.get("source_split")
    if not root or not split:
        return written
    try:
        dataset = bop.load_dataset(root, split)
    except (bop.BopFormatError, FileNotFoundError, OSError):
        return written
    keys = sorted({(int(s), int(i)) for p in poses_list for s, i in zip(p.meta["scene_id"], p.meta["im_id"])})
    pick = [keys[j] for j in sample_rows(len(keys), images, seed)]
    for scene_id, im_id in pick:
        try:
            path = dataset.image_path(scene_id, im_id, "rgb")
        except (bop.BopFormatError, FileNotFoundError, KeyError):
            continue
        try:
            rgb = read_rgb(path)
        except ImageError:
            continue
        entries = []
        for p in poses_list:
            m = p.meta
            for i in np.flatnonzero((m["scene_id"] == scene_id) & (m["im_id"] == im_id)):
                est = {r: (p.R[r][i], p.t[i]) for r in readouts}
                entries.append((models_info[p.obj_id], m["K"][i], (m["cam_R_m2c"][i], m["cam_t_m2c"][i]), est))
        image = image_overlay(rgb, entries, readouts)
        written.append(atomic.write_png(out_dir / f"image_{scene_id:06d}_{im_id:06d}.png", image))
    return written
