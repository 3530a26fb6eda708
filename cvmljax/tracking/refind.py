"""Looking for a lost object again by its colours (`cvml track --follow`, FollowConfig.refind).

A followed box cannot find an object that moved away while it was hidden: the box stays where
the object was. While a track holds (its refined pose fits the image well), the object's colours
are learned: a hue-saturation histogram of the pixels inside its projected outline (the convex
hull of its extent points at the pose) against one of the pixels around it. Once the track is
lost, each frame's pixels are scored by how much likelier their colour is on the object than
around it (histogram back-projection, as in CamShift), the score is averaged over windows of
the last good box's size, and the best few windows, apart from each other, are the candidate
boxes; the loop estimates and refines a pose in each, and the track resumes at the best one
whose fit score is high enough (FollowBoxes.accepted). Colours only propose; the mesh's fit
decides.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cvmljax.core import geometry

BINS = (30, 32)  # hue (OpenCV's 0-180) and saturation (0-256) bins
_RANGES = [0, 180, 0, 256]
_HULL_POINTS = 2000  # extent points used for the outline's hull (an even subset: the hull barely changes)


@dataclass(frozen=True)
class ColourModel:
    """An object's colours and its surroundings': hue-saturation histograms (BINS), each summing
    to 1, and the (w, h) px of the box they were last learned in."""

    object_hist: np.ndarray
    background_hist: np.ndarray
    box_wh: np.ndarray


def outline_mask(points_Px3, R, t, K, image_hw) -> np.ndarray | None:
    """uint8 mask (H, W) of the convex hull of the extent points projected with the pose, or None
    where part of them lies behind the camera or nothing falls inside the image."""
    points = np.asarray(points_Px3, np.float64)
    if len(points) > _HULL_POINTS:
        points = points[np.linspace(0, len(points) - 1, _HULL_POINTS).astype(np.int64)]
    try:
        uv = geometry.project_points(points, R, t, K)
    except geometry.GeometryError:
        return None
    if not np.all(np.isfinite(uv)):
        return None
    mask = np.zeros(image_hw, np.uint8)
    hull = cv2.convexHull(np.round(uv).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1)
    return mask if mask.any() else None


def _histogram(hsv, mask) -> np.ndarray | None:
    hist = cv2.calcHist([hsv], [0, 1], mask, list(BINS), _RANGES).astype(np.float64)
    total = hist.sum()
    return hist / total if total > 0 else None


def learn(model: ColourModel | None, image_rgb, mask, box_4, rate: float = 0.2) -> ColourModel | None:
    """The model updated from one frame: the object's pixels (mask) and the surroundings' (the box
    grown to three times its size, less the mask), blended into the model's histograms at `rate`
    (the first frame sets them). Returns the model unchanged where either region is empty."""
    x, y, w, h = (float(v) for v in box_4)
    height, width = mask.shape
    around = np.zeros_like(mask)
    x0, y0 = int(max(x - w, 0)), int(max(y - h, 0))
    x1, y1 = int(min(x + 2 * w, width)), int(min(y + 2 * h, height))
    around[y0:y1, x0:x1] = 1
    around[mask > 0] = 0
    hsv = cv2.cvtColor(np.ascontiguousarray(image_rgb, np.uint8), cv2.COLOR_RGB2HSV)
    obj, back = _histogram(hsv, mask), _histogram(hsv, around)
    if obj is None or back is None:
        return model
    if model is not None:
        obj = (1 - rate) * model.object_hist + rate * obj
        back = (1 - rate) * model.background_hist + rate * back
    return ColourModel(obj, back, np.array([w, h], np.float64))


SCALES = (0.5, 0.7, 1.0, 1.4)  # box sizes tried, times the last good box's: the object may have moved in depth


def proposals(model: ColourModel, image_rgb, count: int, min_side_px: float = 8.0) -> np.ndarray:
    """Up to `count` boxes (K, 4) [x, y, w, h] px where the image's colours are most like the
    object's: each pixel's P(object | colour) = p_o / (p_o + p_b) from the two histograms; a window's
    score is its mean less the mean of the ring around it out to twice its size (so the score
    peaks at the object's own size), over windows of the model's box size times SCALES; the best
    windows with a positive score, each at least its side from those before it, best first."""
    height, width = image_rgb.shape[:2]
    ratio = (model.object_hist / np.maximum(model.object_hist + model.background_hist, 1e-12)).astype(np.float32)
    hsv = cv2.cvtColor(np.ascontiguousarray(image_rgb, np.uint8), cv2.COLOR_RGB2HSV)
    # The back-projection takes the image's depth (8 bits): the ratio read out in 1/255 steps.
    likely = cv2.calcBackProject([hsv], [0, 1], 255.0 * ratio, _RANGES, 1).astype(np.float32) / 255.0
    best, best_wh = np.full((height, width), -1.0, np.float32), np.zeros((height, width, 2), np.float32)
    for scale in SCALES:
        w, h = (float(min(scale * v, side / 2)) for v, side in zip(model.box_wh, (width, height)))
        if min(w, h) < min_side_px:
            continue
        size = (max(int(round(w)), 1), max(int(round(h)), 1))
        inside = cv2.boxFilter(likely, -1, size, normalize=True, borderType=cv2.BORDER_CONSTANT)
        outer = cv2.boxFilter(likely, -1, (2 * size[0], 2 * size[1]), normalize=True, borderType=cv2.BORDER_CONSTANT)
        score = inside - (4.0 * outer - inside) / 3.0  # the window's mean less its ring's
        # Only centres whose window lies inside the image.
        score[: size[1] // 2] = score[height - size[1] // 2 :] = -1.0
        score[:, : size[0] // 2] = score[:, width - size[0] // 2 :] = -1.0
        better = score > best
        best[better], best_wh[better] = score[better], (w, h)
    boxes = []
    for _ in range(count):
        v, u = np.unravel_index(int(np.argmax(best)), best.shape)
        if not best[v, u] > 0:
            break
        w, h = (float(x) for x in best_wh[v, u])
        boxes.append([min(max(u - w / 2, 0.0), width - w), min(max(v - h / 2, 0.0), height - h), w, h])
        best[max(int(v - h), 0) : int(v + h) + 1, max(int(u - w), 0) : int(u + w) + 1] = -1.0
    return np.array(boxes, np.float64).reshape(-1, 4)
