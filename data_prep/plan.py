"""Planning a prep run: which samples each object's shards hold, before anything is cut.

A BOP split's ground truth (or a detector's boxes matched to it), filtered by visibility and the
test targets, becomes one `ObjectPlan` per object: its samples (shard metadata and image
paths), shard sizes and the record that fingerprints its sources. Pure JSON and NumPy, no
rendering; data_prep.prep runs the plans (docs/method.md, Data and crops).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop, bop_results
from cvmljax.core import crop, stages
from cvmljax.data import shards

IMAGE_SIZES = (32, 64, 128, 256)
TARGET_WINDOWS = ("points", "bbox_obj")
MAX_EXAMPLES = 10  # skip messages kept per reason in the manifest


class PrepError(ValueError):
    """A prep run that cannot go on: bad arguments, missing meshes, no samples, a changed source."""


@dataclass(frozen=True)
class PrepOptions:
    """Everything that decides what a shard folder holds (compared on re-runs)."""

    image_size: int = 128  # S: crops and targets are S x S px
    detections: str | None = None  # BOP detections JSON: crop around the best box per object
    targets_file: str | None = None  # BOP test targets JSON (test splits): which GT instances
    min_visib_fract: float = bop.MIN_VISIB_FRACT  # GT instances below this are dropped (no targets file)
    render_targets: bool | None = None  # None: for training splits (name starts with "train")
    target_window: str = "points"  # "points": projected mesh vertices (exact); or "bbox_obj"
    shard_size: int = 1024  # samples per shard file


@dataclass
class ObjectPlan:
    obj_id: int
    folder: Path
    samples: dict[str, np.ndarray]  # META_FIELDS (without the crop/target windows) + image_path (+ mask_path)
    shard_counts: list[int]
    dropped_low_visib: int = 0
    skips: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def skip(self, reason: str, message: str, n: int = 1) -> None:
        self.skips[reason] += n
        kept = self.examples.setdefault(reason, [])
        if len(kept) < MAX_EXAMPLES:
            kept.append(message)


def _is_training_split(split: str) -> bool:
    return split.startswith("train")


def mesh_path(models_dir: Path, obj_id: int) -> Path:
    return models_dir / f"obj_{obj_id:06d}.ply"


def _image_path(dataset, scene_id: int, im_id: int) -> Path | None:
    try:
        path = Path(dataset.image_path(scene_id, im_id, "rgb"))
    except (FileNotFoundError, ValueError):
        return None
    return path if path.is_file() else None


def _empty_samples(n: int) -> dict[str, np.ndarray]:
    out = {}
    for name, (shape, dtype) in shards.META_FIELDS.items():
        fill = -1 if np.dtype(dtype).kind == "i" else np.nan
        out[name] = np.full((n, *shape), fill, dtype)
    return out


def _gt_rows(table, keep: np.ndarray) -> dict[str, np.ndarray]:
    n = int(keep.sum())
    s = _empty_samples(n)
    for name in ("obj_id", "scene_id", "im_id", "inst_idx", "cam_R_m2c", "cam_t_m2c", "K"):
        s[name] = np.asarray(table[name][keep], s[name].dtype)
    for name in ("bbox_visib", "bbox_obj", "visib_fract"):
        s[name] = np.asarray(table[name][keep], np.float64)
    s["crop_box"] = s["bbox_visib"].copy()
    return s


def _select_targets(table, targets, obj_id: int) -> np.ndarray:
    """Rows of the GT table named by a BOP test-targets file: per (scene, image, object) the
    inst_count most visible instances, as the BOP evaluation matches them."""
    keep = np.zeros(len(table["obj_id"]), bool)
    rows_of = {}
    for i in np.nonzero(table["obj_id"] == obj_id)[0]:
        rows_of.setdefault((int(table["scene_id"][i]), int(table["im_id"][i])), []).append(i)
    for scene_id, im_id, o, count in zip(
        targets["scene_id"], targets["im_id"], targets["obj_id"], targets["inst_count"]
    ):
        if int(o) != obj_id:
            continue
        rows = rows_of.get((int(scene_id), int(im_id)), [])
        rows = sorted(rows, key=lambda i: -float(table["visib_fract"][i]))
        keep[rows[: int(count)]] = True
    return keep


def _detection_rows(dataset, table, dets, obj_id: int) -> dict[str, np.ndarray]:
    """Samples from the best detection per (scene, image) of one object, each matched to the
    GT instance of that object with the highest bbox_visib IoU (inst_idx -1 where none)."""
    sel = np.nonzero(dets["obj_id"] == obj_id)[0]
    sel = sel[np.isin(dets["scene_id"][sel], list(dataset.scenes))]
    order = np.lexsort((dets["im_id"][sel], dets["scene_id"][sel]))
    sel = sel[order]
    s = _empty_samples(len(sel))
    is_obj = table["obj_id"] == obj_id
    for j, i in enumerate(sel):
        scene_id, im_id = int(dets["scene_id"][i]), int(dets["im_id"][i])
        box = np.asarray(dets["bbox"][i], np.float64)
        s["obj_id"][j], s["scene_id"][j], s["im_id"][j] = obj_id, scene_id, im_id
        s["crop_box"][j] = box
        s["det_score"][j] = float(dets["score"][i])
        scene = dataset.scenes[scene_id]
        if im_id in scene.camera:
            s["K"][j] = scene.camera[im_id].K
        gt = np.nonzero(is_obj & (table["scene_id"] == scene_id) & (table["im_id"] == im_id))[0]
        if len(gt):
            iou = crop.box_iou(box, table["bbox_visib"][gt])
            if iou.max() > 0:
                g = gt[int(np.argmax(iou))]
                for name in ("inst_idx", "cam_R_m2c", "cam_t_m2c", "K"):
                    s[name][j] = table[name][g]
                for name in ("bbox_visib", "bbox_obj", "visib_fract"):
                    s[name][j] = table[name][g]
    return s


def _mask_paths(dataset, samples) -> np.ndarray:
    """Each training sample's mask_visib PNG ("" where the dataset has none: that shard gets no masks)."""
    paths = []
    for scene_id, im_id, inst in zip(samples["scene_id"], samples["im_id"], samples["inst_idx"]):
        try:
            paths.append(str(dataset.mask_path(int(scene_id), int(im_id), int(inst), visib=True)))
        except bop.BopFormatError:
            paths.append("")
    return np.array(paths, dtype=object).astype(str)


def _take(samples: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in samples.items()}


def plan_dataset(root, split: str, obj_ids, out, options: PrepOptions, name: str | None = None):
    """Plan a prep run without touching the output: per object, its samples and shard sizes.

    Returns (plans: list[ObjectPlan], records: list[dict]), a record being what plan.json and
    the manifest keep (arguments, source fingerprint, planned shards); raises PrepError for
    arguments no run can satisfy (unknown object, missing mesh, an object with no sample).
    """
    root = Path(root)
    if options.image_size not in IMAGE_SIZES:
        raise PrepError(f"image size {options.image_size}: expected one of {IMAGE_SIZES}")
    if options.target_window not in TARGET_WINDOWS:
        raise PrepError(f"target window {options.target_window!r}: expected one of {TARGET_WINDOWS}")
    if options.shard_size < 1:
        raise PrepError(f"shard size {options.shard_size}: expected >= 1")
    dataset = bop.load_dataset(root, split)
    render = _renders_targets(split, options)
    if render and options.detections:
        raise PrepError("targets need GT poses: do not combine --detections with rendered targets")
    obj_ids = sorted(dataset.models_info) if not obj_ids else [int(o) for o in obj_ids]
    models_dir = root / "models"
    for obj_id in obj_ids:
        if obj_id not in dataset.models_info:
            raise PrepError(
                f"object {obj_id} is not in {models_dir / 'models_info.json'} (it lists {sorted(dataset.models_info)})"
            )
        if render and not mesh_path(models_dir, obj_id).is_file():
            raise PrepError(
                f"models folder {models_dir} has no {mesh_path(models_dir, obj_id).name} "
                f"(needed to render the targets of object {obj_id})"
            )
    table_all = bop.gt_table(dataset)
    table = {k: v[np.isin(table_all["obj_id"], obj_ids)] for k, v in table_all.items()}
    targets = None
    targets_file = options.targets_file
    if targets_file == "none" or options.detections:
        targets_file = None
    elif targets_file is None and not _is_training_split(split):
        targets_file = _default_targets_file(root, table_all)
    if targets_file:
        targets = bop.load_test_targets(targets_file)
    dets = bop_results.best_detections(bop_results.load_detections(options.detections)) if options.detections else None

    gt_files = []
    for scene_id in sorted(dataset.scenes):
        scene_path = Path(dataset.scenes[scene_id].path)
        gt_files += [scene_path / n for n in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json")]
    gt_files = [p for p in gt_files if p.is_file()]
    gt_files.append(models_dir / "models_info.json")
    extra = [p for p in (options.detections, targets_file) if p]
    source_fingerprint = stages.sha256_files(gt_files + [Path(p) for p in extra])

    dataset_name = name or root.resolve().name
    split_name = split if not options.detections else f"{split}_det_{Path(options.detections).stem}"
    plans = []
    for obj_id in obj_ids:
        folder = shards.shard_dir(out, dataset_name, split_name, obj_id, options.image_size)
        dropped = 0
        if dets is not None:
            samples = _detection_rows(dataset, table, dets, obj_id)
        else:
            if targets is not None:
                keep = _select_targets(table, targets, obj_id)
            else:
                is_obj = table["obj_id"] == obj_id
                keep = is_obj & (table["visib_fract"] >= options.min_visib_fract)
                dropped = int((is_obj & ~keep).sum())
            samples = _gt_rows(table, keep)
        plan = ObjectPlan(obj_id, folder, {}, [], dropped_low_visib=dropped)
        n = len(samples["obj_id"])
        ok = np.ones(n, bool)
        paths = []
        found: dict[tuple[int, int], Path | None] = {}
        for j in range(n):
            where = f"scene {samples['scene_id'][j]} image {samples['im_id'][j]}"
            if samples["inst_idx"][j] >= 0:
                where += f" instance {samples['inst_idx'][j]}"
            box = samples["crop_box"][j]
            key = (int(samples["scene_id"][j]), int(samples["im_id"][j]))
            if key not in found:
                found[key] = _image_path(dataset, *key)
            path = found[key]
            if path is None:
                ok[j] = False
                rgb_dir = Path(dataset.scenes[key[0]].path) / "rgb"
                plan.skip("missing_image", f"{where}: no {key[1]:06d}.(png|jpg|tif) in {rgb_dir}")
            elif not (np.all(np.isfinite(box)) and box[2] > 0 and box[3] > 0):
                ok[j] = False
                plan.skip("empty_box", f"{where}: box {box.tolist()} has w or h <= 0 ({path})")
            elif not np.all(np.isfinite(samples["K"][j])):
                ok[j] = False
                plan.skip("no_camera", f"{where}: no K in scene_camera.json")
            paths.append(str(path))
        samples = _take(samples, ok)
        samples["image_path"] = np.array(paths, dtype=object)[ok].astype(str)
        if render:
            samples["mask_path"] = _mask_paths(dataset, samples)
        if not len(samples["obj_id"]):
            why = ", ".join(f"{k} {v}" for k, v in sorted(plan.skips.items())) or "none found"
            raise PrepError(
                f"object {obj_id} has no usable instance in {root / split}"
                f" (visib_fract >= {options.min_visib_fract} unless a targets file picks them;"
                f" dropped: low visibility {dropped}, skipped: {why})"
            )
        plan.samples = samples
        n = len(samples["obj_id"])
        plan.shard_counts = [min(options.shard_size, n - i) for i in range(0, n, options.shard_size)]
        plans.append(plan)

    def plan_record(plan: ObjectPlan) -> dict:
        fingerprint = source_fingerprint
        if render:
            fingerprint = stages.sha256_bytes(
                (source_fingerprint + stages.sha256_files([mesh_path(models_dir, plan.obj_id)])).encode()
            )
        return {
            "format_version": shards.FORMAT_VERSION,
            "dataset": dataset_name,
            "split": split_name,
            "obj_id": plan.obj_id,
            "image_size": options.image_size,
            "has_targets": render,
            "with_masks": render,  # training folders cut each crop's mask_visib too (cvmljax.data.background)
            "source_root": str(root.resolve()),
            "source_fingerprint": fingerprint,
            "arguments": {
                **asdict(options),
                "split": split,
                "targets_file": targets_file,
                "render_targets": render,
            },
            "samples_digest": stages.sha256_arrays(
                [plan.samples[k] for k in ("scene_id", "im_id", "inst_idx", "crop_box")]
            ),
            "planned_shards": [{"index": i, "count": c} for i, c in enumerate(plan.shard_counts)],
        }

    return plans, [plan_record(p) for p in plans]


def _default_targets_file(root: Path, table) -> str | None:
    """The root's test_targets*.json made for this split: the one naming exactly the split's
    scenes and only images that have ground truth (None when no file, or several, fit)."""
    have = set(zip(table["scene_id"].tolist(), table["im_id"].tolist()))
    scenes = {s for s, _ in have}
    fits = []
    for path in sorted(root.glob("test_targets*.json")):
        t = bop.load_test_targets(path)
        named = set(zip(t["scene_id"].tolist(), t["im_id"].tolist()))
        if named and {s for s, _ in named} == scenes and named <= have:
            fits.append(str(path))
    return fits[0] if len(fits) == 1 else None


def _renders_targets(split: str, options: PrepOptions) -> bool:
    if options.render_targets is None:
        return _is_training_split(split) and not options.detections
    return bool(options.render_targets)
