"""BOP dataset -> per-object shards of input crops, rendered targets and metadata.

`prep_dataset` plans every sample in the main process (data_prep.plan; cheap: JSON only), then a process pool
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
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import atomic, crop, images
from cvmljax.core.workers import end_with_parent
from cvmljax.data import shards
from data_prep.plan import (
    MAX_EXAMPLES,
    ObjectPlan,
    PrepError,
    PrepOptions,
    mesh_path,
    plan_dataset,
)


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


BACKGROUND_PATCHES = 256  # per object folder: 3 MB at 64 px; flips in the train step double them
BACKGROUND_SEED = 20261216
# with_masks: folders of a prep before masks (no such key) differ from today's training folders.
_COMPARED = ("format_version", "source_fingerprint", "arguments", "samples_digest", "image_size", "with_masks")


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
            differ += [f"arguments.{a}" for a in sorted(args) if old["arguments"].get(a) != record["arguments"].get(a)]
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
        end_with_parent()
        # One process per core already: Mesa's llvmpipe rasterising in the calling thread and
        # single-threaded OpenCV avoid oversubscribing the cores.
        os.environ.setdefault("LP_NUM_THREADS", "0")
        cv2.setNumThreads(1)
    _WORKER.clear()
    _WORKER.update(models_dir=Path(models_dir), obj_ids=obj_ids, render=render, renderer=None, points={})


def _renderer():
    if _WORKER["renderer"] is None:
        from data_prep.render import Renderer

        meshes = {o: bop.load_ply(mesh_path(_WORKER["models_dir"], o)) for o in _WORKER["obj_ids"]}
        _WORKER["points"] = {o: np.asarray(m.vertices, np.float64) for o, m in meshes.items()}
        _WORKER["renderer"] = Renderer(meshes)
    return _WORKER["renderer"]


def _read_rgb_or_none(path) -> np.ndarray | None:
    """The image as uint8 (H, W, 3) RGB, or None where cvmljax.core.images refuses it (a skipped sample)."""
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


def _cut_mask(path: str, window, size: int) -> np.ndarray:
    """A 0/255 mask PNG cut and resized exactly like the crop (soft edges where it is scaled)."""
    try:
        mask = images.read_mask(path)
    except images.ImageError as err:
        raise crop.CropError(f"cannot read or decode mask: {err}") from None
    return crop.cut_mask(mask, window, size)


def _make_shard(task: dict) -> dict:
    """Cut, render and write one shard (in a worker); returns its record."""
    folder, index, S = Path(task["folder"]), task["index"], task["image_size"]
    samples, obj_id = task["samples"], task["obj_id"]
    n = len(samples["obj_id"])
    crops = np.zeros((n, S, S, 3), np.uint8)
    targets = np.zeros((n, S, S, 3), np.uint8) if task["render"] else None
    mask_paths = samples.get("mask_path")
    # A shard gets masks only when every sample has one (BOP test splits and some datasets do not).
    masks = np.zeros((n, S, S), np.uint8) if mask_paths is not None and all(mask_paths) else None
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
            samples["crop_scale"][j] = crop.crop_scale(samples["crop_box"][j], S)[0]
            if targets is not None:
                renderer = _renderer()
                R, t, K = samples["cam_R_m2c"][j], samples["cam_t_m2c"][j], samples["K"][j]
                if task["target_window"] == "points":
                    twin = target_window(_WORKER["points"][obj_id], R, t, K)
                else:
                    twin = crop.square_window(samples["bbox_obj"][j])
                targets[j] = render_window_target(renderer, obj_id, R, t, K, twin, S)
                samples["target_window"][j] = twin
            if masks is not None:
                masks[j] = _cut_mask(mask_paths[j], window, S)
            keep[j] = True
        except crop.CropError as err:
            reason = (
                "unreadable_image"
                if image is None
                else "unreadable_mask"
                if "mask" in str(err)
                else "window_outside_image"
                if "outside" in str(err)
                else "bad_geometry"
            )
            skips[reason] += 1
            kept = examples.setdefault(reason, [])
            if len(kept) < MAX_EXAMPLES:
                kept.append(f"{where}: {err}")
    meta = {k: samples[k][keep] for k in shards.META_FIELDS}
    record = {"skips": dict(skips), "examples": examples}
    shards.write_shard(
        folder,
        index,
        crops[keep],
        None if targets is None else targets[keep],
        meta,
        record,
        masks=None if masks is None else masks[keep],
    )
    return {**record, "folder": str(folder), "index": index, "count": int(keep.sum())}


# ---- main side ------------------------------------------------------------------------------


def _write_manifest_if_complete(plan: ObjectPlan, record: dict, photos) -> dict:
    """Merge finished shard records into manifest.json once all are there; returns a status."""
    folder = plan.folder
    done = [i for i in range(len(plan.shard_counts)) if shards.shard_finished(folder, i, record["has_targets"])]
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
    shard_list, total, all_masked = [], 0, True
    for i in done:
        rec = shards.read_json(folder / f"{shards.shard_stem(i)}.json")
        all_masked &= bool(rec.get("has_masks", False))
        skips.update(rec.get("skips", {}))
        for reason, msgs in rec.get("examples", {}).items():
            kept = examples.setdefault(reason, [])
            kept += msgs[: MAX_EXAMPLES - len(kept)]
        shard_list.append({"index": i, "count": int(rec["count"])})
        total += int(rec["count"])
    status.update(samples=total, skips=dict(skips), examples=examples)
    if status["complete"] and not (folder / shards.MANIFEST).is_file():
        backgrounds = 0
        bank = photos() if all_masked and shard_list else None
        if bank is not None:
            # Written before the manifest, so a finished folder never lists a missing bank.
            shards.write_backgrounds(folder, background_patches(bank, plan.obj_id, record["image_size"]))
            backgrounds = BACKGROUND_PATCHES
        manifest = {
            **{k: v for k, v in record.items() if k != "planned_shards"},
            "num_samples": total,
            "planned_samples": int(sum(plan.shard_counts)),
            "dropped_low_visib": plan.dropped_low_visib,
            "skips": dict(skips),
            "skip_examples": examples,
            "shards": shard_list,
            "has_masks": all_masked and bool(shard_list),
            "backgrounds": backgrounds,
            "backgrounds_source": photos.source if backgrounds else None,
        }
        atomic.write_json(folder / shards.MANIFEST, manifest, tmp_name=shards.tmp_name(folder / shards.MANIFEST))
    return status


class _Photos:
    """The photo bank of a prep run, loaded on first use: `--backgrounds DIR`, or the default bank
    (None where it cannot be built: the shards keep their masks, background replacement is refused)."""

    def __init__(self, folder: str | None):
        self.source = "default" if folder is None else str(Path(folder).resolve())
        self.folder, self.bank, self.loaded = folder, None, False
        if folder is not None:
            self()  # a bad folder is an error before any work, not after it

    def __call__(self):
        from data_prep.photos import PhotoBank, PhotoBankError

        if not self.loaded:
            self.loaded = True
            if self.folder is not None:
                self.bank = PhotoBank.from_dir(self.folder)
            else:
                try:
                    self.bank = PhotoBank.default()
                except PhotoBankError:
                    self.bank = None
        return self.bank


def background_patches(bank, obj_id: int, size: int) -> np.ndarray:
    """BACKGROUND_PATCHES photo patches (uint8 P x S x S x 3) of a photo bank for one object's
    folder, seeded by the object id: what cvmljax.data.background pastes the object over."""
    rng = np.random.default_rng([BACKGROUND_SEED, int(obj_id)])
    return np.stack([bank.patch(rng, size, size) for _ in range(BACKGROUND_PATCHES)])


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
    backgrounds: str | None = None,
) -> PrepReport:
    """Prepare shards of (root, split) for each object id (all objects when empty).

    Writes <out>/<dataset>/<split>/obj_XXXXXX/s<S>/; see cvmljax.data.shards for the format.
    workers: processes (default all cores); num_shards / shard_index: run only the shards
    i with i % num_shards == shard_index (one piece of an array job); backgrounds: a folder of
    photographs for the training folders' background patches (default: the default photo bank;
    not compared on re-runs: a finished folder keeps its patches). Returns a PrepReport.
    """
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise PrepError(f"--shard-index {shard_index} must be in 0..{num_shards - 1}")
    if overwrite and num_shards > 1:
        # Every piece would wipe the shards the others are writing.
        raise PrepError(
            "--overwrite with --num-shards > 1: clear the output once (a run with "
            "--overwrite and no --num-shards, or delete it) before the array job"
        )
    workers = (os.cpu_count() or 1) if workers is None else int(workers)
    if workers < 1:
        raise PrepError(f"--workers {workers}: expected >= 1")
    photos = _Photos(backgrounds)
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
    statuses = [_write_manifest_if_complete(p, r, photos) for p, r in zip(plans, records)]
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
