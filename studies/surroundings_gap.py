"""Which part of a real crop costs the rotation: the object's own look or its surroundings?

    .venv/bin/python studies/surroundings_gap.py runs/lmo --real-lmo ../shared/data/lmo

For a `cvml demo --real-lmo` run: every real test crop (the run's `shards/lmo/test` folders),
and the same window cut from the run's synthetic twin of that image (`twin_lmo`: the same GT
poses rendered in a room of the recipe), are mixed with the twin's visible mask m of the
instance (our meshes at the GT pose, occluded by the other annotated objects):

  real               the real crop as the predictor sees it;
  twin               the twin's crop;
  real_obj_twin_bg   m real + (1 - m) twin: the real object in rendered surroundings;
  twin_obj_real_bg   m twin + (1 - m) real: the rendered object in the real surroundings;
  real_obj_black     m real: the real object alone, on black.

The real images have no masks; the twin's is what our meshes give, so a real occluder that is
not one of the annotated objects stays inside m. Each variant goes through the run's predictor
(cvml and codebook read-outs, GT boxes); prints the median rotation error up to symmetry and the
share under 15 degrees. Then the surroundings' grey level (mean over the pixels outside the
visible mask, 0-255) and its spread (their standard deviation within a crop), for the real
crops, the twin's and the run's training crops (their own masks; shards prepared with masks).
A diagnosis of where the domain gap sits, on test images: it selects nothing and trains nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop, metrics
from cvmljax.core import crop, images
from cvmljax.data import shards
from cvmljax.demo.steps import TWIN_DATASET
from cvmljax.serve import predictor as predictor_lib

VARIANTS = ("real", "twin", "real_obj_twin_bg", "twin_obj_real_bg", "real_obj_black")
READOUTS = ("cvml", "codebook")


def variants(real_rgb, twin_rgb, mask_visib, window, size: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The five uint8 crops of one instance (VARIANTS) and the mask cut like them (uint8 S x S)."""
    r = crop.crop_and_resize(real_rgb, window, size).astype(np.float32)
    t = crop.crop_and_resize(twin_rgb, window, size).astype(np.float32)
    mask = crop.cut_mask(mask_visib, window, size)
    m = mask[..., None].astype(np.float32) / 255.0
    mixed = {
        "real": r,
        "twin": t,
        "real_obj_twin_bg": m * r + (1.0 - m) * t,
        "twin_obj_real_bg": m * t + (1.0 - m) * r,
        "real_obj_black": m * r,
    }
    return {k: np.clip(np.round(v), 0, 255).astype(np.uint8) for k, v in mixed.items()}, mask


def surroundings(crops_NxSxSx3, masks_NxSxS) -> tuple[float, float]:
    """(mean grey level, mean within-crop spread) of the pixels outside the masks (0-255 masks)."""
    grey = np.asarray(crops_NxSxSx3, np.float32).mean(axis=-1)
    outside = np.asarray(masks_NxSxS) < 128
    levels = [g[o].mean() for g, o in zip(grey, outside) if o.sum() > 1]
    spreads = [g[o].std() for g, o in zip(grey, outside) if o.sum() > 1]
    return float(np.mean(levels)), float(np.mean(spreads))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a `cvml demo --real-lmo` run folder")
    p.add_argument("--real-lmo", type=Path, required=True, help="the BOP LM-O root the run was scored on")
    a = p.parse_args(argv)

    predictor = predictor_lib.load_predictor(a.run)
    real = bop.load_dataset(a.real_lmo, "test")
    twin = bop.load_dataset(a.run / TWIN_DATASET, "test")
    errors = {(v, r): [] for v in VARIANTS for r in READOUTS}
    stats = {"real": [], "twin": [], "training": []}
    for obj_id in sorted(predictor.objects):
        size = predictor.objects[obj_id].image_size
        data = shards.open_shards(shards.shard_dir(a.run / "shards", "lmo", "test", obj_id, size))
        meta = data.meta
        crops = {v: [] for v in VARIANTS}
        masks = []
        for i in range(len(data.crops)):
            scene, im_id, inst = (int(meta[k][i]) for k in ("scene_id", "im_id", "inst_idx"))
            mask_path = twin.mask_path(scene, im_id, inst)
            mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
            if mask is None:
                raise SystemExit(f"{mask_path}: unreadable; expected the twin's visible mask of this instance")
            cut, cut_mask = variants(
                images.read_rgb(real.image_path(scene, im_id)),
                images.read_rgb(twin.image_path(scene, im_id)),
                mask,
                meta["crop_window"][i],
                size,
            )
            for v in VARIANTS:
                crops[v].append(cut[v])
            masks.append(cut_mask)
        for v in ("real", "twin"):
            stats[v].append(surroundings(crops[v], masks))
        train = shards.open_shards(shards.shard_dir(a.run / "shards", "synth", "train_pbr", obj_id, size))
        if train.masks is not None:
            rows = np.linspace(0, len(train.crops) - 1, min(500, len(train.crops))).astype(int)
            stats["training"].append(surroundings(train.crops[rows], train.masks[rows]))
        for v in VARIANTS:
            for r in READOUTS:
                R, _ = predictor_lib.estimate_from_crops(
                    predictor, np.stack(crops[v]), meta["crop_box"], meta["K"][0], obj_id, readout=r
                )
                err = metrics.symmetric_rotation_error_deg(R, meta["cam_R_m2c"], real.models_info[obj_id])
                errors[(v, r)].append(err)
    print(f"{a.run}: rotation error up to symmetry over {sum(len(e) for e in errors[VARIANTS[0], 'cvml'])} instances")
    print(f"{'variant':<18}" + "".join(f"{r + ' median':>18}{r + ' <15 deg':>18}" for r in READOUTS))
    for v in VARIANTS:
        cells = []
        for r in READOUTS:
            e = np.concatenate(errors[(v, r)])
            cells.append(f"{np.median(e):>18.1f}{100 * np.mean(e < 15):>17.1f}%")
        print(f"{v:<18}" + "".join(cells))
    print("surroundings of the object (outside its visible mask), grey level 0-255, mean over objects:")
    for name, values in stats.items():
        if values:
            level, spread = np.mean(values, axis=0)
            print(f"  {name:<9} crops: level {level:5.1f}, spread within a crop {spread:5.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
