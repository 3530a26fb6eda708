"""The square-crop rule shared by data preparation and inference (docs/method.md, Data and crops).

Coordinates follow OpenCV: pixel (i, j) has its centre at (i, j). A window (x0, y0, side)
covers the pixels x0 .. x0 + side - 1, the continuous span [x0 - 0.5, x0 + side - 0.5], exactly
the reference's slice image[y0 : y0 + side, x0 : x0 + side] for integer windows; it may be
fractional and may reach outside the image (the outside reads as zeros: we pad, the
reference clipped and stretched).
"""

from __future__ import annotations

import cv2
import numpy as np


class CropError(ValueError):
    """A box or window that cannot give a crop (zero size, not finite, entirely outside)."""


def crop_scale(boxes_Nx4, crop_size: int, *, dtype=np.float64, xp=np):
    """s = S / max(w, h) (N,): crop side S px over the side of each box's square window; the one
    definition for the KNN's and the centre head's features, in NumPy or (xp=jax.numpy) jitted."""
    boxes = xp.asarray(boxes_Nx4, dtype).reshape(-1, 4)
    return dtype(crop_size) / xp.maximum(boxes[:, 2], boxes[:, 3])


def square_window(bbox_xywh) -> tuple[float, float, float]:
    """The square window (x0, y0, side) in px centred on a box [x, y, w, h] px, side = max(w, h)."""
    x, y, w, h = (float(v) for v in np.asarray(bbox_xywh, dtype=np.float64).reshape(4))
    if not all(np.isfinite(v) for v in (x, y, w, h)):
        raise CropError(f"bbox {[x, y, w, h]} is not finite")
    if w <= 0 or h <= 0:
        raise CropError(f"bbox {[x, y, w, h]} has w or h <= 0 (expected a positive size)")
    side = max(w, h)
    # As the reference: the window starts at the box centre x + w / 2 minus side / 2. (BOP's
    # boxes have w = x_max - x_min, so the visible pixels' centre is x + w / 2 and the window's
    # x0 + side / 2 - 0.5: the reference's crops sit half a pixel off, and so do ours.)
    return x + 0.5 * (w - side), y + 0.5 * (h - side), side


def bbox_from_points(uv_Nx2) -> np.ndarray:
    """The box [x, y, w, h] px whose square window is tight around projected points uv (N, 2).

    Points are continuous image coordinates (pixel centres at integers); the span
    [u_min, u_max] becomes x = u_min + 0.5, w = u_max - u_min, so that the window's span
    [x0 - 0.5, x0 + side - 0.5] is exactly [u_min, u_max] along the longer side.
    """
    uv = np.asarray(uv_Nx2, dtype=np.float64).reshape(-1, 2)
    if len(uv) == 0 or not np.all(np.isfinite(uv)):
        raise CropError("cannot bound an empty or non-finite set of projected points")
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return np.array([lo[0] + 0.5, lo[1] + 0.5, hi[0] - lo[0], hi[1] - lo[1]])


def box_iou(a_4, b_Nx4) -> np.ndarray:
    """(N,) intersection over union of box a [x, y, w, h] with each of boxes b (N, 4); 0 where both are empty."""
    b = np.asarray(b_Nx4, np.float64).reshape(-1, 4)
    x1 = np.maximum(a_4[0], b[:, 0])
    y1 = np.maximum(a_4[1], b[:, 1])
    x2 = np.minimum(a_4[0] + a_4[2], b[:, 0] + b[:, 2])
    y2 = np.minimum(a_4[1] + a_4[3], b[:, 1] + b[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    union = a_4[2] * a_4[3] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def window_overlaps_image(window, width: int, height: int) -> bool:
    """True when the window (x0, y0, side) px covers at least part of a width x height image."""
    x0, y0, side = (float(v) for v in window)
    # Continuous spans: window [x0 - 0.5, x0 + side - 0.5], image [-0.5, width - 0.5].
    return x0 - 0.5 < width - 0.5 and x0 + side - 0.5 > -0.5 and y0 - 0.5 < height - 0.5 and (y0 + side - 0.5 > -0.5)


def _window_affine(window, size: int) -> np.ndarray:
    """The 2x3 map from image px to output px for a window, cv2.resize's pixel-centre rule."""
    x0, y0, side = (float(v) for v in window)
    k = size / side
    return np.array([[k, 0.0, k * (0.5 - x0) - 0.5], [0.0, k, k * (0.5 - y0) - 0.5]])


def crop_and_resize(image_HxWx3: np.ndarray, window, size: int) -> np.ndarray:
    """Cut the square window (x0, y0, side) px from an image and resize it to size x size.

    Bicubic (OpenCV INTER_CUBIC, what the reference used for its resize); outside the image
    reads as zeros. Equal to zero-padding the image, cutting an integer window and
    cv2.resize-ing it (within 1-2 grey levels of OpenCV's fixed-point rounding), and also
    exact for fractional windows. Returns uint8 (size, size, C).
    """
    image = np.asarray(image_HxWx3)
    if image.ndim != 3 or image.dtype != np.uint8:
        raise CropError(f"expected a uint8 HxWxC image, got {image.dtype} of shape {image.shape}")
    x0, y0, side = (float(v) for v in window)
    if not (np.isfinite([x0, y0, side]).all() and side > 0):
        raise CropError(f"window {(x0, y0, side)} must be finite with side > 0")
    height, width = image.shape[:2]
    if not window_overlaps_image((x0, y0, side), width, height):
        raise CropError(f"window {(x0, y0, side)} lies entirely outside the {width}x{height} image")
    out = cv2.warpAffine(
        image,
        _window_affine((x0, y0, side), size),
        (size, size),
        flags=cv2.INTER_CUBIC,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0, 0, 0, 0),
    )
    return out.reshape(size, size, image.shape[2])


def cut_mask(mask_HxW: np.ndarray, window, size: int) -> np.ndarray:
    """A uint8 0/255 mask (H x W) cut and resized exactly like the crop of the same window:
    uint8 (size, size), soft edges where it is scaled (prep's shard masks, the benchmarks' mixes)."""
    mask = np.asarray(mask_HxW)
    if mask.ndim != 2:
        raise CropError(f"expected an HxW mask, got shape {mask.shape}")
    return crop_and_resize(mask[:, :, None], window, size)[:, :, 0]


def window_intrinsics(K, x0: float, y0: float, side: float, size: int) -> np.ndarray:
    """Intrinsics K' (3, 3) of a size x size camera seeing exactly the window (x0, y0, side) px.

    k = size / side; fx' = k fx, fy' = k fy, cx' = k (cx - x0 + 0.5) - 0.5,
    cy' = k (cy - y0 + 0.5) - 0.5: the half pixels match cv2.resize's pixel-centre convention,
    so a render through K' equals the window cut from a full-frame render and resized.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if not side > 0:
        raise CropError(f"window side {side} must be > 0")
    k = size / float(side)
    A = np.array([[k, 0.0, k * (0.5 - x0) - 0.5], [0.0, k, k * (0.5 - y0) - 0.5], [0.0, 0.0, 1.0]])
    return A @ K
