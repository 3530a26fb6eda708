"""BOP dataset -> per-object shards of input crops, rendered targets and metadata (SPEC section 2).

`prep_dataset` plans every sample in the main process (cheap: JSON only), then a process pool
cuts crops and renders targets shard by shard; each worker owns one Renderer and writes its
shards itself (atomic renames), so an interrupted run keeps finished shards and a re-run
redoes only the rest. `--num-shards N --shard-index I` runs one piece of the same plan, for an
array job across machines; whichever piece finds every shard finished writes the manifest.
"""
from __future__ import annotations

import os
import sys
from collections import Counter
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from cvmljax import atomic, bop, bop_results, crop, images, readout, shards, stages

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
    min_visib_fract: float = 0.1  # GT instances below this are dropped (no targets file)
    render_targets: bool | None = None  # None: for training splits (name starts with "train")
    target_window: str = "points"  # "points": projected mesh vertices (exact); or "bbox_obj"
    shard_size: int = 1024  # samples per shard file


@dataclass
class ObjectPlan:
    obj_id: int
    folder: Path
    samples: dict[str, np.ndarray]  # META_FIELDS (without the crop/target windows) + image_path
    shard_counts: list[int]
    dropped_low_visib: int = 0
    skips: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def skip(self, reason: str, message: str, n: int = 1) -> None:
        self.skips[reason] += n
        kept = self.examples.setdefault(reason, [])
        if len(kept) < MAX_EXAMPLES:
            kept.append(message)


@dataclass
class PrepReport:
    """What a run did, per object: folder, written samples, skips, finished or not."""

    objects: list[dict]
    complete: bool

    def summary(self) -> str:
        lines = []
        for o in self.objects:
            state = "complete" if o["complete"] else f"{o['shards_finished']}/{o['shards']} shards"
            skips = ", ".join(f"{k} {v}" for k, v in sorted(o["skips"].items())) or "none"
            lines.append(
                f"obj {o['obj_id']:>3}: {o['samples']} samples in {o['folder']} ({state}); "
                f"dropped visib_fract<{o['min_visib_fract']}: {o['dropped_low_visib']}; "
                f"skipped: {skips}"
            )
            for reason, examples in sorted(o["examples"].items()):
                lines.append(f"    {reason}: e.g. {examples[0]}")
        total = sum(o["samples"] for o in self.objects)
        skips = Counter()
        for o in self.objects:
            skips.update(o["skips"])
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(skips.items())) or "none"
        lines.append(f"total: {total} samples in {len(self.objects)} objects; skipped: {skipped}")
        return "\n".join(lines)


def _is_training_split(split: str) -> bool:
    return split.startswith("train")


def _mesh_path(models_dir: Path, obj_id: int) -> Path:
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


def _iou_xywh(a, b_Nx4) -> np.ndarray:
    b = np.asarray(b_Nx4, np.float64).reshape(-1, 4)
    x1 = np.maximum(a[0], b[:, 0])
    y1 = np.maximum(a[1], b[:, 1])
    x2 = np.minimum(a[0] + a[2], b[:, 0] + b[:, 2])
    y2 = np.minimum(a[1] + a[3], b[:, 1] + b[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    union = a[2] * a[3] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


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
            iou = _iou_xywh(box, table["bbox_visib"][gt])
            if iou.max() > 0:
                g = gt[int(np.argmax(iou))]
                for name in ("inst_idx", "cam_R_m2c", "cam_t_m2c", "K"):
                    s[name][j] = table[name][g]
                for name in ("bbox_visib", "bbox_obj", "visib_fract"):
                    s[name][j] = table[name][g]
    return s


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
                f"object {obj_id} is not in {models_dir / 'models_info.json'} "
                f"(it lists {sorted(dataset.models_info)})"
            )
        if render and not _mesh_path(models_dir, obj_id).is_file():
            raise PrepError(
                f"models folder {models_dir} has no {_mesh_path(models_dir, obj_id).name} "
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
        if not len(samples["obj_id"]):
            why = ", ".join(f"{k} {v}" for k, v in sorted(plan.skips.items())) or "none found"
            raise PrepError(
                f"object {obj_id} has no usable instance in {root / split}"
                f" (visib_fract >= {options.min_visib_fract} unless a targets file picks them;"
                f" dropped: low visibility {dropped}, skipped: {why})"
            )
        plan.samples = samples
        n = len(samples["obj_id"])
        plan.shard_counts = [
            min(options.shard_size, n - i) for i in range(0, n, options.shard_size)
        ]
        plans.append(plan)

    def plan_record(plan: ObjectPlan) -> dict:
        fingerprint = source_fingerprint
        if render:
            fingerprint = stages.sha256_bytes(
                (source_fingerprint + stages.sha256_files([_mesh_path(models_dir, plan.obj_id)])).encode()
            )
        return {
            "format_version": shards.FORMAT_VERSION,
            "dataset": dataset_name,
            "split": split_name,
            "obj_id": plan.obj_id,
            "image_size": options.image_size,
            "has_targets": render,
            "source_root": str(root.resolve()),
            "source_fingerprint": fingerprint,
            "arguments": {
                **asdict(options),
                "split": split,
                "targets_file": targets_file,
                "render_targets": render,
            },
            "samples_digest": stages.sha256_arrays([plan.samples[k] for k in ("scene_id", "im_id", "inst_idx", "crop_box")]),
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


_COMPARED = ("format_version", "source_fingerprint", "arguments", "samples_digest", "image_size")


def _prepare_folder(plan: ObjectPlan, record: dict, overwrite: bool) -> None:
    """Create or check an object's folder; refuse one made from other inputs unless overwrite."""
    folder = plan.folder
    existing = folder / shards.PLAN
    if existing.is_file() and not overwrite:
        old = shards.read_json(existing)
        differ = [k for k in _COMPARED if old.get(k) != record.get(k)]
        if isinstance(old.get("arguments"), dict) and "arguments" in differ:
            differ.remove("arguments")
            args = set(old["arguments"]) | set(record["arguments"])
            differ += [
                f"arguments.{a}"
                for a in sorted(args)
                if old["arguments"].get(a) != record["arguments"].get(a)
            ]
        if differ:
            raise PrepError(
                f"{folder} holds shards made from other inputs ({', '.join(differ)} differ): "
                "pass --overwrite to replace them"
            )
    elif folder.is_dir() and overwrite:
        for p in folder.iterdir():
            if p.name in (shards.PLAN, shards.MANIFEST) or p.name.startswith(("shard_", shards.TMP_PREFIX)):
                p.unlink()
    elif folder.is_dir() and any(folder.iterdir()) and not existing.is_file():
        raise PrepError(f"{folder} exists and is not a prep output folder: choose another --out")
    folder.mkdir(parents=True, exist_ok=True)
    atomic.write_json(existing, record, tmp_name=shards.tmp_name(existing))


# ---- worker side: one Renderer per process, made on first use --------------------------------

_WORKER: dict = {}


def _worker_init(models_dir: str, obj_ids: list[int], render: bool, pool: bool) -> None:
    if pool:
        # One process per core already: Mesa's llvmpipe rasterising in the calling thread and
        # single-threaded OpenCV avoid oversubscribing the cores.
        os.environ.setdefault("LP_NUM_THREADS", "0")
        cv2.setNumThreads(1)
    _WORKER.clear()
    _WORKER.update(models_dir=Path(models_dir), obj_ids=obj_ids, render=render, renderer=None, points={})


def _renderer():
    if _WORKER["renderer"] is None:
        from data_prep.render import Renderer

        meshes = {o: bop.load_ply(_mesh_path(_WORKER["models_dir"], o)) for o in _WORKER["obj_ids"]}
        _WORKER["points"] = {o: np.asarray(m.vertices, np.float64) for o, m in meshes.items()}
        _WORKER["renderer"] = Renderer(meshes)
    return _WORKER["renderer"]


def _read_rgb_or_none(path) -> np.ndarray | None:
    """The image as uint8 (H, W, 3) RGB, or None where cvmljax.images refuses it (a skipped sample)."""
    try:
        return images.read_rgb(path)
    except images.ImageError:
        return None


def target_window(points_Nx3, cam_R_m2c, cam_t_m2c, K) -> tuple[float, float, float]:
    """The square window (x0, y0, side) px tight around the whole projected object.

    The silhouette of a triangle mesh is bounded exactly by its projected vertices.
    """
    cam = np.asarray(points_Nx3) @ np.asarray(cam_R_m2c).T + np.asarray(cam_t_m2c).reshape(1, 3)
    if np.any(cam[:, 2] <= 0):
        raise crop.CropError("part of the object is behind the camera (z <= 0)")
    uvw = cam @ np.asarray(K).T
    return crop.square_window(crop.bbox_from_points(uvw[:, :2] / uvw[:, 2:]))


def render_window_target(renderer, obj_id, cam_R_m2c, cam_t_m2c, K, window, size) -> np.ndarray:
    """The object alone at its pose, rendered straight into the window (x0, y0, side) at S x S."""
    Kw = crop.window_intrinsics(K, *window, size)
    return renderer.render_target(obj_id, cam_R_m2c, cam_t_m2c, Kw, size, size)


def _make_shard(task: dict) -> dict:
    """Cut, render and write one shard (in a worker); returns its record."""
    folder, index, S = Path(task["folder"]), task["index"], task["image_size"]
    samples, obj_id = task["samples"], task["obj_id"]
    n = len(samples["obj_id"])
    crops = np.zeros((n, S, S, 3), np.uint8)
    targets = np.zeros((n, S, S, 3), np.uint8) if task["render"] else None
    keep = np.zeros(n, bool)
    skips, examples = Counter(), {}
    cached_path, image = None, None
    for j in range(n):
        where = f"scene {samples['scene_id'][j]} image {samples['im_id'][j]}"
        path = samples["image_path"][j]
        if path != cached_path:
            cached_path, image = path, _read_rgb_or_none(path)
        try:
            if image is None:
                raise crop.CropError(f"cannot read or decode image {path}")
            window = crop.square_window(samples["crop_box"][j])
            h, w = image.shape[:2]
            if not crop.window_overlaps_image(window, w, h):
                raise crop.CropError(f"window {window} lies entirely outside the {w}x{h} image {path}")
            crops[j] = crop.crop_and_resize(image, window, S)
            samples["crop_window"][j] = window
            samples["crop_scale"][j] = readout.crop_scale(samples["crop_box"][j], S)[0]
            if targets is not None:
                renderer = _renderer()
                R, t, K = samples["cam_R_m2c"][j], samples["cam_t_m2c"][j], samples["K"][j]
                if task["target_window"] == "points":
                    twin = target_window(_WORKER["points"][obj_id], R, t, K)
                else:
                    twin = crop.square_window(samples["bbox_obj"][j])
                targets[j] = render_window_target(renderer, obj_id, R, t, K, twin, S)
                samples["target_window"][j] = twin
            keep[j] = True
        except crop.CropError as err:
            reason = (
                "unreadable_image" if image is None
                else "window_outside_image" if "outside" in str(err)
                else "bad_geometry"
            )
            skips[reason] += 1
            kept = examples.setdefault(reason, [])
            if len(kept) < MAX_EXAMPLES:
                kept.append(f"{where}: {err}")
    meta = {k: samples[k][keep] for k in shards.META_FIELDS}
    record = {"skips": dict(skips), "examples": examples}
    shards.write_shard(folder, index, crops[keep], None if targets is None else targets[keep], meta, record)
    return {**record, "folder": str(folder), "index": index, "count": int(keep.sum())}


# ---- main side ------------------------------------------------------------------------------


def _write_manifest_if_complete(plan: ObjectPlan, record: dict) -> dict:
    """Merge finished shard records into manifest.json once all are there; returns a status."""
    folder = plan.folder
    done = [
        i for i in range(len(plan.shard_counts)) if shards.shard_finished(folder, i, record["has_targets"])
    ]
    skips, examples = Counter(plan.skips), {k: list(v) for k, v in plan.examples.items()}
    status = {
        "obj_id": plan.obj_id,
        "folder": str(folder),
        "shards": len(plan.shard_counts),
        "shards_finished": len(done),
        "complete": len(done) == len(plan.shard_counts),
        "dropped_low_visib": plan.dropped_low_visib,
        "min_visib_fract": record["arguments"]["min_visib_fract"],
    }
    shard_list, total = [], 0
    for i in done:
        rec = shards.read_json(folder / f"{shards.shard_stem(i)}.json")
        skips.update(rec.get("skips", {}))
        for reason, msgs in rec.get("examples", {}).items():
            kept = examples.setdefault(reason, [])
            kept += msgs[: MAX_EXAMPLES - len(kept)]
        shard_list.append({"index": i, "count": int(rec["count"])})
        total += int(rec["count"])
    status.update(samples=total, skips=dict(skips), examples=examples)
    if status["complete"] and not (folder / shards.MANIFEST).is_file():
        manifest = {
            **{k: v for k, v in record.items() if k != "planned_shards"},
            "num_samples": total,
            "planned_samples": int(sum(plan.shard_counts)),
            "dropped_low_visib": plan.dropped_low_visib,
            "skips": dict(skips),
            "skip_examples": examples,
            "shards": shard_list,
        }
        atomic.write_json(folder / shards.MANIFEST, manifest, tmp_name=shards.tmp_name(folder / shards.MANIFEST))
    return status


def _run_tasks(tasks: list[dict], workers: int, init_args: tuple, progress: bool) -> None:
    if workers <= 1:
        _worker_init(*init_args, False)
        for task in _progress(tasks, progress):
            _make_shard(task)
        return
    # spawn: a forked child would inherit the parent's state (a GL context, JAX threads).
    ctx = get_context("spawn")
    bar = _progress(None, progress, total=len(tasks))
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=(*init_args, True)) as ex:
        pending = {ex.submit(_make_shard, t) for t in tasks}
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    fut.result()
                    if bar is not None:
                        bar.update(1)
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
        finally:
            if bar is not None:
                bar.close()


def _progress(items, enabled: bool, total: int | None = None):
    if not enabled:
        return items
    from tqdm import tqdm

    if items is None:
        return tqdm(total=total, unit="shard", file=sys.stderr)
    return tqdm(items, unit="shard", file=sys.stderr)


def prep_dataset(
    root,
    split: str,
    obj_ids,
    out,
    options: PrepOptions = PrepOptions(),
    *,
    name: str | None = None,
    workers: int | None = None,
    num_shards: int = 1,
    shard_index: int = 0,
    overwrite: bool = False,
    preview: str | None = None,
    progress: bool = False,
) -> PrepReport:
    """Prepare shards of (root, split) for each object id (all objects when empty).

    Writes <out>/<dataset>/<split>/obj_XXXXXX/s<S>/; see cvmljax.shards for the format.
    workers: processes (default all cores); num_shards / shard_index: run only the shards
    i with i % num_shards == shard_index (one piece of an array job). Returns a PrepReport.
    """
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise PrepError(f"--shard-index {shard_index} must be in 0..{num_shards - 1}")
    if overwrite and num_shards > 1:
        # Every piece would wipe the shards the others are writing.
        raise PrepError("--overwrite with --num-shards > 1: clear the output once (a run with "
                        "--overwrite and no --num-shards, or delete it) before the array job")
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise PrepError(f"--workers {workers}: expected >= 1")
    plans, records = plan_dataset(root, split, obj_ids, out, options, name)
    for plan, record in zip(plans, records):
        _prepare_folder(plan, record, overwrite)

    tasks = []
    for plan, record in zip(plans, records):
        start = 0
        mine = []
        for i, count in enumerate(plan.shard_counts):
            rows = slice(start, start + count)
            start += count
            if i % num_shards != shard_index or shards.shard_finished(plan.folder, i, record["has_targets"]):
                continue
            mine.append(shards.shard_stem(i))
            tasks.append(
                {
                    "folder": str(plan.folder),
                    "index": i,
                    "obj_id": plan.obj_id,
                    "image_size": options.image_size,
                    "render": record["has_targets"],
                    "target_window": options.target_window,
                    "samples": {k: v[rows].copy() for k, v in plan.samples.items()},
                }
            )
        # Leftovers of an interrupted earlier run of these very shards.
        shards.remove_temporaries(plan.folder, mine)
    workers = max(1, min(workers, len(tasks)))
    render = any(r["has_targets"] for r in records)
    init_args = (str(Path(root) / "models"), [p.obj_id for p in plans] if render else [], render)
    try:
        _run_tasks(tasks, workers, init_args, progress)
    except BrokenProcessPool:
        raise PrepError(
            "a worker process died (killed or out of memory); finished shards are kept: "
            "re-run the same command to finish the rest"
        ) from None
    finally:
        # A killed worker leaves its temporary files; nothing half-written may remain.
        for plan in plans:
            stems = [shards.shard_stem(t["index"]) for t in tasks if t["folder"] == str(plan.folder)]
            shards.remove_temporaries(plan.folder, stems)
    statuses = [_write_manifest_if_complete(p, r) for p, r in zip(plans, records)]
    report = PrepReport(statuses, all(s["complete"] for s in statuses))
    if preview and report.complete:
        write_preview(preview, [shards.open_shards(p.folder) for p in plans])
    return report


def _join(images, axis: int, sep: int) -> np.ndarray:
    """Images side by side (axis 1) or stacked (axis 0) with white bands of `sep` px between."""
    shape = list(images[0].shape)
    shape[axis] = sep
    band = np.full(shape, 255, np.uint8)
    parts = [p for img in images for p in (img, band)][:-1]
    return np.concatenate(parts, axis=axis)


def contact_sheet(sets, per_object: int = 8, pairs_per_row: int = 4) -> np.ndarray:
    """uint8 (H, W, 3) grid of crops, each next to its target (crops alone without targets):
    `per_object` evenly spaced samples of each set, one block of rows per set."""
    S = sets[0].image_size
    gap = max(2, S // 16)
    with_targets = sets[0].targets is not None
    blank = np.full((S, 2 * S + gap if with_targets else S, 3), 40, np.uint8)
    rows = []
    for s in sets:
        idx = np.unique(np.linspace(0, len(s) - 1, min(per_object, len(s))).round().astype(int))
        cells = []
        for i in idx:
            cell = blank.copy()
            cell[:, :S] = s.crops[int(i)]
            if with_targets:
                cell[:, S + gap :] = s.targets[int(i)]
            cells.append(cell)
        cells += [blank] * (-len(cells) % pairs_per_row)
        rows += [_join(cells[r : r + pairs_per_row], 1, 3 * gap) for r in range(0, len(cells), pairs_per_row)]
    return _join(rows, 0, gap)


def write_preview(path, sets) -> None:
    """Write the contact sheet of `sets` to a PNG, atomically."""
    atomic.write_png(path, contact_sheet(sets), tmp_name=shards.tmp_name(path))
