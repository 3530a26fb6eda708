"""The demo's stages as logged, reusable steps over the library's functions: prep, autoencoder
training, the showcase sheet, the exported predictor on one image, the real test targets on disk."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop, metrics
from cvmljax.core import atomic, images, stages
from cvmljax.data import shards
from cvmljax.run import pipeline, run_layout, tsne
from cvmljax.serve import export
from cvmljax.serve import predictor as pred
from cvmljax.training import checkpoint, encode, train
from cvmljax.viz import overlays


class DemoError(ValueError):
    """A demo that cannot run as asked, in one line."""


SYNTH_DATASET = "dataset"
TWIN_DATASET = "twin_lmo"  # with --real-lmo: the synthetic twin of its test split (data_prep.twin)
SHARDS = "shards"
MULTI_AE = Path("multi") / "ae"
_AE_STAGE = "demo_stage.json"  # in an AE run directory: what it was trained from


@dataclass
class StageLog:
    """Per stage: seconds and whether it was reused; printed as it goes, kept for the report."""

    echo: Callable[[str], None] = print
    rows: list = field(default_factory=list)

    def done(self, stage: str, seconds: float, reused: bool, detail: str = "") -> None:
        self.rows.append({"stage": stage, "seconds": round(seconds, 2), "reused": reused, "detail": detail})
        state = "reused (inputs and config unchanged)" if reused else f"{seconds:.1f} s"
        self.echo(f"[demo] {stage}: {state}" + (f"; {detail}" if detail else ""))


def compilation_cache(folder: Path) -> None:
    """JAX's persistent compilation cache: the per-object autoencoders share one shape, so all
    but the first load their compiled steps (~5 s each on a CPU) instead of compiling again."""
    import jax

    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder.resolve()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def _mtime(path: Path) -> float | None:
    return path.stat().st_mtime_ns if path.exists() else None


def _shard_dir(out: Path, dataset: str, split: str, obj_id: int, size: int) -> Path:
    return shards.shard_dir(out / SHARDS, dataset, split, obj_id, size)


def prep_split(
    log: StageLog,
    root: Path,
    split: str,
    obj_ids,
    out: Path,
    size: int,
    workers: int,
    targets_file: str | None,
    dataset: str,
    progress: bool,
) -> list[Path]:
    from data_prep import prep

    # Absolute paths: a prep re-run compares its arguments, and the demo may run from elsewhere.
    root, targets_file = Path(root).resolve(), None if targets_file is None else str(Path(targets_file).resolve())
    folders = [_shard_dir(out, dataset, split, o, size) for o in obj_ids]
    before = [_mtime(f / shards.MANIFEST) for f in folders]
    start = time.perf_counter()
    options = prep.PrepOptions(image_size=size, targets_file=targets_file)
    try:
        report = prep.prep_dataset(
            root, split, obj_ids, out / SHARDS, options, name=dataset, workers=workers, progress=progress
        )
    except prep.PrepError as err:
        if "made from other inputs" not in str(err):
            raise
        # The demo owns its shard folders: shards of other inputs are redone, not reused.
        log.echo(f"[demo] prep {split}: the source or arguments changed since the shards were made: redoing them")
        report = prep.prep_dataset(
            root,
            split,
            obj_ids,
            out / SHARDS,
            options,
            name=dataset,
            workers=workers,
            progress=progress,
            overwrite=True,
        )
    if not report.complete:
        raise DemoError(f"prep of {root}/{split} did not finish:\n{report.summary()}")
    reused = before == [_mtime(f / shards.MANIFEST) for f in folders]
    total = sum(o["samples"] for o in report.objects)
    log.done(f"prep {split}", time.perf_counter() - start, reused, f"{total} crops of {len(folders)} objects")
    return folders


def _ae_record(cfg, shard_dirs) -> dict:
    return {
        "config": dataclasses.asdict(cfg),
        "shards": [stages.sha256_file(Path(d) / shards.MANIFEST) for d in shard_dirs],
    }


def _ae_stage_change(before: dict | None, record: dict, cfg) -> str:
    """How the run in the folder (its stage record `before`) stands to `record`: "same" (the
    checkpoint cadence, checkpoint.CADENCE_FIELDS, may differ: it does not change the weights);
    "longer" when only a smaller train.max_epochs differs and checkpoint.resumable_changes lets
    the run continue (the resume then ends where a fresh run would); else "other". The recorded
    config is read as a run's config.json is (checkpoint.config_from_dict): fields added since
    take their defaults, which train as before, so older run folders stay current."""
    try:
        old = checkpoint.config_from_dict(before["config"])
        same_data = before["shards"] == record["shards"]
    except (KeyError, TypeError, ValueError):
        return "other"
    diff = [d for d in checkpoint.config_differences(old, cfg) if d not in checkpoint.CADENCE_FIELDS]
    if not same_data:
        return "other"
    if not diff:
        return "same"
    more_epochs = diff == ["train.max_epochs"] and old.train.max_epochs < cfg.train.max_epochs
    return "longer" if more_epochs and "train.max_epochs" in checkpoint.resumable_changes(cfg) else "other"


def train_ae_stage(
    log: StageLog, stage: str, run_dir: Path, cfg, shard_dirs, progress: bool, train_fn: Callable[[], object]
):
    """Run train_fn (which trains or resumes the AE in run_dir), after wiping a run of another config."""
    epochs_before = start_ae_stage(log, stage, run_dir, cfg, shard_dirs)
    start = time.perf_counter()
    result = train_fn()
    end_ae_stage(log, stage, run_dir, epochs_before, result, time.perf_counter() - start)
    return result


def start_ae_stage(log: StageLog, stage: str, run_dir: Path, cfg, shard_dirs) -> int:
    """Before an AE stage trains: wipe a run of another config or data (a longer one continues),
    record what the folder now trains from; returns the epochs already logged, for `end_ae_stage`."""
    record = _ae_record(cfg, shard_dirs)
    marker = run_dir / _AE_STAGE
    if run_dir.exists():
        try:
            before = json.loads(marker.read_text())["inputs"]
        except (OSError, ValueError, KeyError, TypeError):
            before = None
        change = _ae_stage_change(before, record, cfg)
        if change == "longer":
            old = before["config"]["train"]["max_epochs"]
            log.echo(f"[demo] {stage}: train.max_epochs {old} -> {cfg.train.max_epochs}: continuing {run_dir}")
        elif change == "other":
            log.echo(f"[demo] {stage}: config or data changed since {run_dir} was trained: training afresh")
            shutil.rmtree(run_dir)
    # Recorded before training, not after, so a demo stopped mid-training resumes this run's
    # checkpoint next time instead of wiping it for want of a record.
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_json(marker, {"fingerprint": stages.fingerprint(record), "inputs": record})
    return checkpoint.epochs_logged(run_dir)


def end_ae_stage(log: StageLog, stage: str, run_dir: Path, epochs_before: int, result, seconds):
    """After an AE stage trained: its line in the log (`start_ae_stage` wrote the folder's record)."""
    reused = epochs_before == checkpoint.epochs_logged(run_dir) and result.stop_reason in ("early_stop", "max_epochs")
    log.done(
        stage,
        seconds,
        reused,
        f"{result.stop_reason} after {result.epochs_completed} epochs, best val loss "
        f"{result.best_val_loss:.1f} per crop (epoch {result.best_epoch + 1})",
    )


def timed_stage(log: StageLog, stage: str, outputs: list[Path], fn: Callable[[], object], detail: str = ""):
    before = [_mtime(p) for p in outputs]
    start = time.perf_counter()
    value = fn()
    log.done(stage, time.perf_counter() - start, before == [_mtime(p) for p in outputs] and None not in before, detail)
    return value


def showcase(out: Path, obj_ids, split: str, names: dict, seed: int, per_object: int = 3) -> Path:
    """out/showcase.png: for a few test crops per object, the input, its reconstruction and the
    pose boxes of both read-outs (cvmljax.viz.overlays.showcase_sheet)."""
    entries = []
    for obj_id in obj_ids:
        poses = pipeline.predict_split(out, obj_id, split, seed=seed)
        crops = shards.open_shards(poses.info["shard_dir"]).crops
        info = bop.load_models_info(bop.eval_models_dir(poses.info["source_root"]) / "models_info.json")
        rows = overlays.sample_rows(len(poses), per_object, seed)
        model, _ = train.load_autoencoder(run_layout.ae_dir(out, obj_id))
        recon = encode.reconstruct(model, crops[rows])
        label = names.get(int(obj_id)) or f"obj {obj_id}"
        entries += [(label, crops[i], recon[k], poses, int(i), info[obj_id]) for k, i in enumerate(rows)]
    return atomic.write_png(out / "showcase.png", overlays.showcase_sheet(entries))


def export_and_predict(log: StageLog, out: Path, obj_ids, test_sets: dict, seed: int) -> dict:
    """cvml export of the run, then load_predictor + estimate_poses on the first image of the last
    test split with its GT boxes: the API path, with an overlay PNG (GT green, estimate blue)."""
    folder = out / "predictor"
    record = {
        "objects": [int(o) for o in obj_ids],
        "heads": [
            stages.sha256_file(run_layout.heads_dir(out, o) / ("heads_config.json" + stages.STAGE_SUFFIX))
            for o in obj_ids
        ],
        "ae": [stages.sha256_tree(run_layout.ae_dir(out, o) / "checkpoints" / "best") for o in obj_ids],
    }
    start = time.perf_counter()
    reused = stages.stage_is_current(folder, record) and (folder / export.PREDICTOR_JSON).is_file()
    if not reused:
        export.export_predictor(out, folder, overwrite=True)
        stages.write_stage(folder, record)
    log.done("export predictor", time.perf_counter() - start, reused, f"-> {folder}")

    start = time.perf_counter()
    root, split = test_sets["lmo_real" if "lmo_real" in test_sets else list(test_sets)[-1]][:2]
    dataset = bop.load_dataset(root, split)
    table = bop.gt_table(dataset)
    scene_id, im_id = _first_image_on_disk(dataset, table)
    rows = (
        (table["scene_id"] == scene_id)
        & (table["im_id"] == im_id)
        & (table["visib_fract"] >= bop.MIN_VISIB_FRACT)
        & np.isin(table["obj_id"], obj_ids)
    )
    image = images.read_rgb(dataset.image_path(scene_id, im_id))
    K = np.asarray(table["K"][rows][0], np.float64)
    boxes = np.asarray(table["bbox_visib"][rows], np.float64)
    ids = table["obj_id"][rows]
    predictor = pred.load_predictor(folder)
    R, t = pred.estimate_poses(predictor, image, boxes, K, ids)
    picture = image.copy()
    infos = bop.load_models_info(Path(root) / "models" / "models_info.json")
    for i, o in enumerate(ids.tolist()):
        info = infos[int(o)]
        gt = (table["cam_R_m2c"][rows][i], table["cam_t_m2c"][rows][i])
        picture = overlays.draw_poses(picture, info, K, gt, [(R[i], t[i], (40, 110, 255))], thickness=2)
    png = atomic.write_png(out / "predict_overlay.png", picture)
    R_gt = table["cam_R_m2c"][rows]
    rot_err = np.array(
        [metrics.symmetric_rotation_error_deg(R[i], R_gt[i], infos[int(o)])[0] for i, o in enumerate(ids.tolist())]
    )
    t_err = metrics.translation_error_mm(t, table["cam_t_m2c"][rows])
    log.done(
        "predict one image",
        time.perf_counter() - start,
        False,
        f"{split} scene {scene_id} image {im_id}: {len(ids)} objects, median rotation error "
        f"{np.median(rot_err):.1f} deg, median translation error {np.median(t_err):.0f} mm -> {png}",
    )
    return {"scene_id": scene_id, "im_id": im_id, "png": str(png)}


def _first_image_on_disk(dataset, table) -> tuple[int, int]:
    for scene_id, im_id in dict.fromkeys(zip(table["scene_id"].tolist(), table["im_id"].tolist())):
        try:
            dataset.image_path(scene_id, im_id)
            return int(scene_id), int(im_id)
        except bop.BopFormatError:
            continue
    raise DemoError(f"{dataset.root}: no test image with ground truth is on disk")


def present_targets(root, split: str, targets_file, out_path) -> tuple[Path, int, int]:
    """Write the targets of targets_file whose RGB image is on disk (a partial copy of a BOP test
    set, as ../shared/data/lmo) to out_path: (out_path, instances kept, instances listed)."""
    targets = bop.load_test_targets(targets_file)
    dataset = bop.load_dataset(root, split, scene_ids=sorted(set(targets["scene_id"].tolist())))
    keep = []
    for scene_id, im_id in zip(targets["scene_id"].tolist(), targets["im_id"].tolist()):
        try:
            keep.append(dataset.image_path(scene_id, im_id).is_file())
        except bop.BopFormatError:
            keep.append(False)
    keep = np.asarray(keep, bool)
    if not keep.any():
        raise DemoError(f"{targets_file}: none of its images is under {Path(root) / split}")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    bop.write_test_targets(out_path, {k: np.asarray(v)[keep] for k, v in targets.items()})
    return out_path, int(targets["inst_count"][keep].sum()), int(targets["inst_count"].sum())


def object_names(root: Path) -> dict[int, str]:
    """Names of the built-in objects (models/objects_genus.json) or of LineMod's."""
    path = root / "models" / tsne.GENUS_FILE
    if path.is_file():
        return {o: v.get("name", f"obj {o}") for o, v in tsne.read_genus(path).items()}
    return dict(metrics.LINEMOD_NAMES)


def tracked_sequence(log: StageLog, out: Path, synth_objects, frames: int, seed: int, workers: int) -> dict:
    """cvml synth --sequence (out/sequence: `frames` frames of the demo's objects along a camera
    path through a room) and cvml track on it with the exported predictor: each frame's
    ground-truth visible boxes, --smooth, the meshes drawn; out/track/ (poses.csv, boxes.csv,
    summary.json), out/track.mp4, out/track_strip.png. Returns the scores of
    tracking.sequence.track_sequence without its summary."""
    from cvmljax.tracking import sequence as track_seq
    from cvmljax.tracking import smooth
    from data_prep import sequence  # renders: only when the stage runs

    start = time.perf_counter()
    made = sequence.generate_sequence(
        out / "sequence", frames, objects=synth_objects, seed=seed, workers=workers, progress=False
    )
    log.done(
        "sequence", time.perf_counter() - start, not made["rendered"], f"{made['frames']} frames -> {made['scene_dir']}"
    )
    start = time.perf_counter()
    report = track_seq.track_sequence(
        out / "predictor",
        out / "sequence",
        out / "track",
        follow=False,
        smooth=smooth.SmoothConfig(),
        video_path=out / "track.mp4",
        strip_path=out / "track_strip.png",
    )
    report.pop("summary")
    log.done(
        "track",
        time.perf_counter() - start,
        False,
        f"{report['frames']} frames at {report['fps']} frames/s, median rotation error "
        f"{report['rotation_error_deg_median']:.1f} deg -> {report['video']}",
    )
    return report
