"""Occluders that cut one side off the object so that its visible box shrinks, cut at full resolution.

Why: on LM-O a fifth to a half of each object's instances are less than 70 % visible, against
about a tenth in our rendered training scenes. An occluder in front of the object does not only
hide pixels: it shrinks the visible box (bbox_visib) that the crop is cut around and that the
depth KNN and the centre MLP read. The `real` augmentation's pasted patches, boxes and dropout
hide pixels inside a box that stays the same, so the read-outs never see a box that an occluder
shrank; on synthetic validation crops given such an occluder the `lmo` preset's translation is
off by 143 mm at the median, against 23 mm on the same crops without (docs/experiments.md, Real LM-O).

Each copy of a training instance gets an occluder over one side of its visible object in the
full training image (left, right, top or bottom, FRACTION of the visible extent across the cut,
over a band as long as the object plus BAND_MARGIN of its longer extent; its pixels those of
another training image at the same place, shifted by up to SHIFT px, so a room's, a desk's or
another object's), the instance's visible mask (BOP's mask_visib) loses those pixels, the new
visible box is the bounding box of what is left (BOP's convention: w = x_max - x_min), and the
crop is cut around that box by the crop rule (cvmljax.core.crop). So a copy and its box agree as a
test crop and its bbox_visib would, at the sharpness of a crop cut from the image. A cut that
would leave less than MIN_VISIBLE of the visible pixels is not made: that copy is the clean crop
with its own box. Arrays and files in, arrays out; the same seed gives the same copies.

Measured on the `lmo` run (docs/experiments.md): the read-outs fitted on these copies read occluded synthetic
crops far better and the twin better, the clean synthetic crops and the photographs' BOP scores
worse, so the `lmo` preset leaves the option off. A first version cut the stored 64 px crops on
the device (bilinear re-cut, photo-patch occluders) and read the photographs worse still, most
likely because a re-cut window 1.5-2.5 times smaller than the stored crop is that much blurrier
than any real crop.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import crop, images

FRACTION = (0.15, 0.60)  # of the visible object's extent across the cut
BAND_MARGIN = 0.3  # the band reaches this fraction of the object's longer extent beyond it
MIN_VISIBLE = 0.2  # a cut leaving less of the visible mask is not made
SHIFT = 80  # px: how far the occluder's source image is shifted
_CACHE = 64  # images kept decoded (the rows come grouped by image)


class OcclusionError(ValueError):
    """Bad input to the occluded copies, in one line."""


def occlude_side(image_HxWx3, visible_HxW, occluder_HxWx3, rng: np.random.Generator):
    """(image with the occluder painted in, new visible box [x, y, w, h] px float64, made).

    visible: the instance's visible mask (bool or 0/255); occluder: an image of the same size
    whose pixels the occluder shows (shifted by up to SHIFT px). made is False where the mask is
    empty or the cut would leave less than MIN_VISIBLE of it: then the image comes back as it was
    and the box is the mask's own.
    """
    visible = np.asarray(visible_HxW) > 0
    if visible.shape != image_HxWx3.shape[:2] or occluder_HxWx3.shape != image_HxWx3.shape:
        raise OcclusionError(
            f"occlude_side: image {image_HxWx3.shape}, mask {visible.shape} and occluder "
            f"{occluder_HxWx3.shape} must be the same size"
        )
    # The draws come first, so that every instance consumes the same number of them.
    side, f = int(rng.integers(4)), float(rng.uniform(*FRACTION))
    dy, dx = (int(v) for v in rng.integers(-SHIFT, SHIFT + 1, size=2))
    ys, xs = np.nonzero(visible)
    if len(xs) == 0:
        return image_HxWx3, np.zeros(4), False
    x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
    box = lambda x_lo, x_hi, y_lo, y_hi: np.array([x_lo, y_lo, x_hi - x_lo, y_hi - y_lo], np.float64)  # noqa: E731
    height, width = visible.shape
    pad = int(BAND_MARGIN * max(x1 - x0, y1 - y0)) + 2
    rows = slice(max(0, y0 - pad), min(height, y1 + pad + 1))
    cols = slice(max(0, x0 - pad), min(width, x1 + pad + 1))
    occluder = np.zeros_like(visible)
    if side == 0:
        occluder[rows, : int(round(x0 + f * (x1 - x0)))] = True
    elif side == 1:
        occluder[rows, int(round(x1 - f * (x1 - x0))) + 1 :] = True
    elif side == 2:
        occluder[: int(round(y0 + f * (y1 - y0))), cols] = True
    else:
        occluder[int(round(y1 - f * (y1 - y0))) + 1 :, cols] = True
    left = visible & ~occluder
    if left.sum() < MIN_VISIBLE * visible.sum():
        return image_HxWx3, box(x0, x1, y0, y1), False
    out = image_HxWx3.copy()
    ys, xs = np.nonzero(occluder)  # the occluder image shifted by (dy, dx), wrapping: np.roll's pixels
    out[ys, xs] = occluder_HxWx3[(ys - dy) % height, (xs - dx) % width]
    ys, xs = np.nonzero(left)
    return out, box(xs.min(), xs.max(), ys.min(), ys.max()), True


class _Images:
    """Decoded images by path, the last _CACHE kept."""

    def __init__(self):
        self._kept: OrderedDict = OrderedDict()

    def __call__(self, path) -> np.ndarray:
        key = str(path)
        if key in self._kept:
            self._kept.move_to_end(key)
        else:
            self._kept[key] = images.read_rgb(path)
            if len(self._kept) > _CACHE:
                self._kept.popitem(last=False)
        return self._kept[key]


def occluded_crops(dataset: bop.BopDataset, meta: dict, copies: int, seed: int, size: int):
    """crops uint8 (copies, N, size, size, 3), boxes float64 (copies, N, 4) px and made (copies, N)
    of `copies` occluded versions of every instance of shard metadata `meta` (scene_id, im_id,
    inst_idx, crop_box), cut from `dataset`'s images and visible masks (the module doc).

    The occluder's source is another image holding the same object (drawn among meta's images).
    Raises OcclusionError for instances without a GT index, bop.BopFormatError (naming the file)
    for a missing image or mask.
    """
    n = len(meta["crop_box"])
    if copies < 1 or n == 0:
        raise OcclusionError(f"occluded_crops: need instances and copies >= 1, got {n} and {copies}")
    inst = np.asarray(meta["inst_idx"], np.int64)
    if (inst < 0).any():
        raise OcclusionError("occluded_crops: instances without a GT index (inst_idx -1) have no visible mask")
    scenes, ims = np.asarray(meta["scene_id"], np.int64), np.asarray(meta["im_id"], np.int64)
    sources = sorted(set(zip(scenes.tolist(), ims.tolist())))
    rng = np.random.default_rng([int(seed), 0x0CC1])
    read = _Images()
    crops = np.empty((copies, n, size, size, 3), np.uint8)
    boxes = np.empty((copies, n, 4), np.float64)
    made = np.zeros((copies, n), bool)
    for i in np.lexsort((inst, ims, scenes)):  # image by image, so each is decoded once
        image = read(dataset.image_path(int(scenes[i]), int(ims[i])))
        mask = images.read_mask(dataset.mask_path(int(scenes[i]), int(ims[i]), int(inst[i])))
        for c in range(copies):
            other = sources[int(rng.integers(len(sources)))]
            painted, box, ok = occlude_side(image, mask, read(dataset.image_path(*other)), rng)
            if not ok:  # the clean crop with its own box
                box = np.asarray(meta["crop_box"][i], np.float64)
            crops[c, i] = crop.crop_and_resize(painted, crop.square_window(box), size)
            boxes[c, i], made[c, i] = box, ok
    return crops, boxes, made
