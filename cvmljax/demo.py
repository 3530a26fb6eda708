"""The main job end to end on the built-in synthetic dataset: `cvml demo` (and `bin/demo`).

    synth -> prep (train_pbr, test, test_lmo) -> per object: autoencoder -> latents -> heads
    -> evaluation on both test splits (CVML and codebook read-outs side by side)
    -> one multi-object autoencoder -> t-SNE of its test latents -> OUT/report.md

Everything lands under one folder (default runs/demo/):

    dataset/          the synthetic BOP dataset (data_prep.synth)
    shards/           the prepared crops and targets (data_prep.prep, cvmljax.shards)
    obj_%06d/, eval/  the pose run (cvmljax.pipeline layout) and its reports (cvmljax.evaluate)
    multi/ae/         the multi-object autoencoder; tsne.png its latent study (cvmljax.tsne)
    report.md, summary.json

Each stage is one of the library's functions and keeps their reuse rules: synth and prep skip
finished scenes and shards, the pose stages skip outputs whose input fingerprints match, and
an autoencoder run is reused when its config and shard manifest are unchanged (else redone).
A re-run therefore reuses what is finished and says so per stage.

Real data: `run_demo(..., real_lmo=ROOT)` renders the training set from ROOT's meshes
(`cvml synth --models ROOT/models`) and evaluates on ROOT's real test images (GT boxes).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cvmljax import (
    atomic,
    batches,
    bop,
    evaluate,
    export,
    images,
    learning_curve,
    metrics,
    overlays,
    pipeline,
    shards,
    stages,
    train,
    tsne,
)
from cvmljax import config as ae_config
from cvmljax import heads as heads_lib
from cvmljax import predictor as pred

SYNTH_DATASET = "dataset"
TWIN_DATASET = "twin_lmo"  # with --real-lmo: the synthetic twin of its test split (data_prep.twin)
SHARDS = "shards"
MULTI_AE = Path("multi") / "ae"
_AE_STAGE = "demo_stage.json"  # in an AE run directory: what it was trained from


class DemoError(ValueError):
    """A demo that cannot run as asked, in one line."""


@dataclass(frozen=True)
class DemoPreset:
    """How big each stage of the demo is."""

    name: str
    synth_preset: str  # data_prep.synth preset
    ae: Callable[[], ae_config.AEConfig]  # per-object autoencoder
    heads: Callable[[], heads_lib.HeadsConfig]
    multi_max_epochs: int  # epochs of the multi-object autoencoder (t-SNE study)
    tsne_per_object: int  # test latents per object in the t-SNE plot, at most
    synth_objects: tuple[str, ...] | None = None  # built-in objects (None: all)
    overlays: bool = True
    notes: tuple[str, ...] = field(default=())
    learning_curve: tuple[int, ...] = ()  # heads refitted on this many crops per object (cvmljax.learning_curve)
    scene_recipe: str = "room"  # data_prep.synth scene recipe of the training images


def _demo_ae() -> ae_config.AEConfig:
    # The demo's ~750 crops per object for 14 epochs cost what ~310 did for 30: in 15 minutes
    # more crops beat more epochs, for the heads and codebook (they read the training latents) most.
    return ae_config.with_overrides(ae_config.demo(), "train.max_epochs=14")


def _tiny_ae() -> ae_config.AEConfig:
    return ae_config.with_overrides(ae_config.tiny(), "train.max_epochs=2", "train.batch_size=2")


PRESETS = {
    # Four objects (genus 0, 1 and 2, and the discretely symmetric crate), as the paper's latent
    # study: within 15 CPU minutes, fewer objects with more crops each (~750) beat six with fewer.
    "demo": DemoPreset(
        "demo",
        synth_preset="demo",
        ae=_demo_ae,
        heads=heads_lib.demo,
        multi_max_epochs=5,
        tsne_per_object=150,
        synth_objects=("figure", "mug", "plate", "crate"),
    ),
    # Three times the data of "demo" on every object: 22 minutes for the 8 LM-O objects on 2 cores.
    "medium": DemoPreset(
        "medium",
        synth_preset="medium",
        ae=ae_config.demo,
        heads=heads_lib.demo,
        multi_max_epochs=3,
        tsne_per_object=150,
    ),
    # 10,000+ crops for each of two objects (figure and mug), the demo's net trained 16 epochs at
    # most: the data the paper's read-out comparison needs, within 90 minutes on 2 CPU cores.
    "bench": DemoPreset(
        "bench",
        synth_preset="bench",
        ae=ae_config.bench,
        heads=heads_lib.demo,
        multi_max_epochs=1,
        tsne_per_object=200,
        synth_objects=("figure", "mug"),
        learning_curve=(100, 300, 1000, 3000),
        notes=(
            "10,000+ crops per object for two objects; the learning curve refits the "
            "heads on subsets of one autoencoder's training latents.",
        ),
    ),
    # Real LM-O (`--real-lmo`): all 8 objects on ~2,000 room-recipe crops each, the real-image
    # augmentation; 110 minutes of running on 2 CPU cores that other runs shared (README: stage times).
    "lmo": DemoPreset(
        "lmo",
        synth_preset="lmo",
        ae=ae_config.lmo,
        heads=heads_lib.demo,
        multi_max_epochs=1,
        tsne_per_object=150,
        notes=(
            "Trained only on renders of the LM-O meshes (room recipe), evaluated on real "
            "LM-O images with ground-truth boxes.",
        ),
    ),
    "tiny": DemoPreset(
        "tiny",
        synth_preset="tiny",
        ae=_tiny_ae,
        heads=heads_lib.tiny,
        multi_max_epochs=1,
        tsne_per_object=20,
        synth_objects=("figure", "mug", "plate", "crate"),  # every object in every room image: >= 4 crops each
        overlays=False,
        learning_curve=(3,),
    ),
}


@dataclass
class StageLog:
    """Per stage: seconds and whether it was reused; printed as it goes, kept for the report."""

    echo: Callable[[str], None] = print
    rows: list = field(default_factory=list)

    def done(self, stage: str, seconds: float, reused: bool, detail: str = "") -> None:
        self.rows.append({"stage": stage, "seconds": round(seconds, 2), "reused": reused, "detail": detail})
        state = "reused (inputs and config unchanged)" if reused else f"{seconds:.1f} s"
        self.echo(f"[demo] {stage}: {state}" + (f"; {detail}" if detail else ""))


def _compilation_cache(folder: Path) -> None:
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


def _prep(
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


def _train_ae(
    log: StageLog, stage: str, run_dir: Path, cfg, shard_dirs, progress: bool, train_fn: Callable[[], object]
):
    """Run train_fn (which trains or resumes the AE in run_dir), after wiping a run of another config."""
    record = _ae_record(cfg, shard_dirs)
    marker = run_dir / _AE_STAGE
    if run_dir.exists():
        try:
            same = json.loads(marker.read_text())["fingerprint"] == stages.fingerprint(record)
        except (OSError, ValueError, KeyError):
            same = False
        if not same:
            log.echo(f"[demo] {stage}: config or data changed since {run_dir} was trained: training afresh")
            shutil.rmtree(run_dir)
    epochs_before = _epochs_logged(run_dir)
    start = time.perf_counter()
    result = train_fn()
    atomic.write_json(marker, {"fingerprint": stages.fingerprint(record), "inputs": record})
    reused = epochs_before == _epochs_logged(run_dir) and result.stop_reason in ("early_stop", "max_epochs")
    log.done(
        stage,
        time.perf_counter() - start,
        reused,
        f"{result.stop_reason} after {result.epochs_completed} epochs, best val loss "
        f"{result.best_val_loss:.1f} per crop (epoch {result.best_epoch + 1})",
    )
    return result


def _epochs_logged(run_dir: Path) -> int:
    path = run_dir / "metrics.jsonl"
    return sum(1 for ln in path.read_text().splitlines() if ln.strip()) if path.is_file() else 0


def _timed_stage(log: StageLog, stage: str, outputs: list[Path], fn: Callable[[], object], detail: str = ""):
    before = [_mtime(p) for p in outputs]
    start = time.perf_counter()
    value = fn()
    log.done(stage, time.perf_counter() - start, before == [_mtime(p) for p in outputs] and None not in before, detail)
    return value


def table(report: dict, names: dict | None = None) -> str:
    """The paper-style per-object table of one split: ADD(S) accuracy (%) of every read-out."""
    lm = report["linemod"]
    readouts = lm["readouts"]
    head = f"{'object':<16}{'metric':<7}{'N':>5}" + "".join(f"{r:>15}" for r in readouts)
    lines = [head, "-" * len(head)]
    for o, e in lm["objects"].items():
        label = (names or {}).get(int(o)) or f"obj {o}"
        lines.append(
            f"{label:<16}{e['metric']:<7}{e['n']:>5}" + "".join(f"{100 * e['accuracy'][r]:>15.2f}" for r in readouts)
        )
    m = lm["mean"]
    lines.append("-" * len(head))
    lines.append(
        f"{'AP(ADD(S))':<16}{'':<7}{m['instances']:>5}" + "".join(f"{100 * m['ap_adds'][r]:>15.2f}" for r in readouts)
    )
    b = report.get("bop19")
    if b:
        lines.append(
            f"{'BOP19 AR_MSSD':<28}"
            + "".join(f"{b['scores'][r]['bop19_average_recall_mssd']:>15.4f}" for r in readouts)
        )
        lines.append(
            f"{'BOP19 AR_MSPD':<28}"
            + "".join(f"{b['scores'][r]['bop19_average_recall_mspd']:>15.4f}" for r in readouts)
        )
    lines.append(
        f"{'rot. err. median (deg, sym)':<28}"
        + "".join(f"{m['rotation_error_deg_median'][r]:>15.1f}" for r in readouts)
    )
    lines.append(
        f"translation error median {m['translation_error_mm_median']:.1f} mm, shared by every read-out "
        f"(ADD(S) needs the whole error under 10 % of the diameter)"
    )
    return "\n".join(lines)


def _showcase(out: Path, obj_ids, split: str, names: dict, seed: int, per_object: int = 3) -> Path:
    """out/showcase.png: for a few test crops per object, the input, its reconstruction and the
    pose boxes of both read-outs (cvmljax.overlays.showcase_sheet)."""
    entries = []
    for obj_id in obj_ids:
        poses = pipeline.predict_split(out, obj_id, split, seed=seed)
        crops = shards.open_shards(poses.info["shard_dir"]).crops
        info = bop.load_models_info(evaluate.models_dir_for(Path(poses.info["source_root"])) / "models_info.json")
        rows = overlays.sample_rows(len(poses), per_object, seed)
        model, _ = train.load_autoencoder(pipeline.ae_dir(out, obj_id))
        recon = model(np.asarray(crops[rows], np.float32) / 255.0, train=False, noise_key=None)[0]
        recon = np.clip(np.round(np.asarray(recon, np.float32) * 255.0), 0, 255).astype(np.uint8)
        label = names.get(int(obj_id)) or f"obj {obj_id}"
        entries += [(label, crops[i], recon[k], poses, int(i), info[obj_id]) for k, i in enumerate(rows)]
    return atomic.write_png(out / "showcase.png", overlays.showcase_sheet(entries))


def _export_and_predict(log: StageLog, out: Path, obj_ids, test_sets: dict, seed: int) -> dict:
    """cvml export of the run, then load_predictor + estimate_poses on the first image of the last
    test split with its GT boxes: the API path, with an overlay PNG (GT green, estimate blue)."""
    folder = out / "predictor"
    record = {
        "objects": [int(o) for o in obj_ids],
        "heads": [
            stages.sha256_file(pipeline.heads_dir(out, o) / ("heads_config.json" + stages.STAGE_SUFFIX))
            for o in obj_ids
        ],
        "ae": [stages.sha256_tree(pipeline.ae_dir(out, o) / "checkpoints" / "best") for o in obj_ids],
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
        & (table["visib_fract"] >= 0.1)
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


def _object_names(root: Path) -> dict[int, str]:
    """Names of the built-in objects (models/objects_genus.json) or of LineMod's."""
    path = root / "models" / tsne.GENUS_FILE
    if path.is_file():
        return {o: v.get("name", f"obj {o}") for o, v in tsne.read_genus(path).items()}
    return dict(metrics.LINEMOD_NAMES)


def run_demo(
    out="runs/demo",
    *,
    preset: str = "demo",
    seed: int = 0,
    workers: int | None = None,
    real_lmo=None,
    scene_recipe: str | None = None,
    overrides: tuple[str, ...] = (),
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> dict:
    """Run (or finish, or reuse) the whole demo under `out`; returns the summary dict.

    real_lmo: a BOP LM-O root (e.g. ../shared/data/lmo): train on synthetic renders of its meshes
    and evaluate on its real test images with GT boxes, instead of the synthetic test splits.
    scene_recipe: the synthetic training scenes (None: the preset's); overrides: config overrides
    on top of the preset's, of the autoencoder ("train.augment_preset=real") or, prefixed
    "heads.", of the read-outs ("heads.depth_readout=size_ratio").
    """
    import os

    from data_prep import synth

    if preset not in PRESETS:
        raise DemoError(f"--preset {preset!r}: expected one of {sorted(PRESETS)}")
    p = PRESETS[preset]
    out = Path(out)
    _compilation_cache(out / ".jax_cache")
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    log = StageLog(echo)
    heads_items = [o.removeprefix("heads.") for o in overrides if o.startswith("heads.")]
    ae_items = [o for o in overrides if not o.startswith("heads.")]
    ae_cfg = ae_config.with_overrides(p.ae(), f"train.seed={seed}", *ae_items)
    try:
        heads_cfg = heads_lib.with_overrides(p.heads(), *heads_items)
    except heads_lib.HeadsError as err:
        raise DemoError(str(err)) from None
    size = ae_cfg.model.image_size

    # 1. data
    data_root = out / SYNTH_DATASET
    models_dir = None
    if real_lmo is not None:
        real_lmo = Path(real_lmo).resolve()
        if not (real_lmo / "models" / "models_info.json").is_file():
            raise DemoError(f"--real-lmo {real_lmo}: no models/models_info.json; expected a BOP LM-O root")
        models_dir = real_lmo / "models"
        data_root = out / "dataset_lmo_meshes"
    start = time.perf_counter()
    summary = synth.generate(
        data_root,
        preset=p.synth_preset,
        seed=seed,
        workers=workers,
        models_dir=models_dir,
        objects=p.synth_objects,
        scene_recipe=scene_recipe or p.scene_recipe,
        progress=progress,
    )
    obj_ids = sorted(int(o) for o in summary["splits"]["train_pbr"]["instances"])
    log.done(
        "synth",
        time.perf_counter() - start,
        summary["rendered"] == 0,
        f"{summary['splits']['train_pbr']['images']} train_pbr images, objects {obj_ids}",
    )
    echo(synth.format_summary(summary))

    dataset = "synth"
    train_dirs = _prep(log, data_root, "train_pbr", obj_ids, out, size, workers, None, dataset, progress)
    if real_lmo is None:
        test_sets = {
            "test": (data_root, "test", str(data_root / synth.TARGETS_FILES["test"]), dataset),
            "test_lmo": (data_root, "test_lmo", str(data_root / synth.TARGETS_FILES["test_lmo"]), dataset),
        }
    else:
        targets, kept, listed = present_targets(
            real_lmo, "test", real_lmo / "test_targets_bop19.json", out / "lmo_targets_present.json"
        )
        echo(
            f"[demo] real LM-O: {kept} of the {listed} BOP19 target instances are in images on disk: "
            f"evaluating on those ({targets})"
        )
        # The twin: the same images' ground truth re-rendered by the training recipe, scored on the
        # same targets, separates the domain gap (real vs twin) from the pose and occlusion gap.
        from data_prep import twin

        twin_root = out / TWIN_DATASET
        start = time.perf_counter()
        recipe = scene_recipe or p.scene_recipe
        made = twin.generate_twin(
            twin_root,
            real_lmo,
            split="test",
            seed=seed,
            workers=workers,
            scene_recipe=recipe if recipe != "plane" else synth.DEFAULT_SCENE_RECIPE,
            progress=progress,
        )
        log.done("twin of the real test split", time.perf_counter() - start, made["rendered"] == 0, f"{twin_root}")
        test_sets = {
            "lmo_real": (real_lmo, "test", str(targets), "lmo"),
            "lmo_twin": (twin_root, "test", str(targets), "lmo_twin"),
        }
    test_dirs = {}
    for name, (root, split, targets, ds) in test_sets.items():
        folders = _prep(log, root, split, obj_ids, out, size, workers, targets, ds, progress)
        test_dirs[name] = dict(zip(obj_ids, folders))

    # 2. per object: autoencoder -> latents -> heads
    pipeline.update_run(
        out, objects=obj_ids, dataset_root=str(data_root.resolve()), train_split="train_pbr", demo_preset=preset
    )
    for obj_id, train_dir in zip(obj_ids, train_dirs):
        _train_ae(
            log,
            f"obj {obj_id} autoencoder",
            pipeline.ae_dir(out, obj_id),
            ae_cfg,
            [train_dir],
            progress,
            lambda: pipeline.train_ae(out, obj_id, train_dir, ae_cfg, progress=progress),
        )
        splits = {"train_pbr": train_dir, **{name: d[obj_id] for name, d in test_dirs.items()}}
        for split, folder in splits.items():
            _timed_stage(
                log,
                f"obj {obj_id} encode {split}",
                [pipeline.latents_path(out, obj_id, split)],
                lambda: pipeline.encode_split(out, obj_id, folder, split),
            )
        _timed_stage(
            log,
            f"obj {obj_id} heads",
            [pipeline.heads_dir(out, obj_id) / "heads_config.json"],
            lambda: pipeline.train_heads(out, obj_id, heads_cfg, train_split="train_pbr", seed=seed, progress=progress),
        )

    # 3. evaluation
    names = _object_names(real_lmo if real_lmo is not None else data_root)
    reports = {}
    for split in test_dirs:
        start = time.perf_counter()
        reports[split] = evaluate.evaluate_run(out, split, overlays=p.overlays, seed=seed)
        log.done(
            f"evaluate {split}",
            time.perf_counter() - start,
            False,
            f"report {pipeline.eval_dir(out, split) / 'report.md'}",
        )

    showcase_split = "lmo_real" if "lmo_real" in test_dirs else "test"
    start = time.perf_counter()  # redrawn each run, as the evaluation: seconds
    sheet = _showcase(out, obj_ids, showcase_split, names, seed)
    log.done(
        "showcase",
        time.perf_counter() - start,
        False,
        f"inputs, reconstructions and poses of {showcase_split} crops -> {sheet}",
    )

    curve = None
    if p.learning_curve:
        curve = _timed_stage(
            log,
            "learning curve",
            [out / learning_curve.CURVE_JSON],
            lambda: learning_curve.heads_learning_curve(
                out, obj_ids, p.learning_curve, list(test_dirs), heads_cfg, seed=seed, echo=echo
            ),
            f"heads on {', '.join(map(str, p.learning_curve))} and all training crops per object -> "
            f"{out / learning_curve.CURVE_PNG}",
        )

    # 4. the trained predictor as users call it: export, reload, poses in one full test image
    predicted = _export_and_predict(log, out, obj_ids, test_sets, seed)

    # 5. latent study: one autoencoder over every object
    multi_dir = out / MULTI_AE
    multi_cfg = ae_config.with_overrides(ae_cfg, f"train.max_epochs={p.multi_max_epochs}")

    def train_multi():
        data = shards.combine([shards.open_shards(d) for d in train_dirs])
        tr, va = batches.ae_split(data, multi_cfg.train)
        return train.train_autoencoder(
            multi_cfg, batches.Subset(data, tr), batches.Subset(data, va), multi_dir, resume=True, progress=progress
        )

    _train_ae(log, "multi-object autoencoder", multi_dir, multi_cfg, train_dirs, progress, train_multi)
    start = time.perf_counter()
    study_dirs = [d for split in test_dirs.values() for d in split.values()]
    study = tsne.latent_study(multi_dir, study_dirs, out / "tsne.png", seed=seed, max_per_object=p.tsne_per_object)
    log.done("t-SNE", time.perf_counter() - start, False, f"{study['points']} test latents -> {study['png']}")

    minutes = (time.perf_counter() - t0) / 60.0
    result = _summary(preset, reports, study, log, minutes, real_lmo)
    result["predict"] = predicted
    result["learning_curve"] = curve
    atomic.write_json(out / "summary.json", result)
    atomic.write_bytes(out / "report.md", _report_md(out, p, result, reports, names, study, summary, log).encode())
    for split, report in reports.items():
        echo(
            f"\n{split}: ADD(S) accuracy at 10 % of the diameter, % (GT boxes; all read-outs share one "
            f"translation)\n" + table(report, names)
        )
    if curve is not None:
        echo(
            "\nlearning curve: AP(ADD(S)) and median rotation error (deg) against the crops per object the "
            "heads were fitted on (one autoencoder)\n" + learning_curve.table(curve)
        )
    echo(
        f"\nt-SNE of the multi-object autoencoder's test latents: {study['png']} (5-NN object agreement "
        f"in the latent space {study['neighbour_agreement_k5']['object_latent']:.2f})"
    )
    echo(f"report: {out / 'report.md'}")
    echo(summary_line(result))
    return result


def _summary(preset: str, reports: dict, study: dict, log: StageLog, minutes: float, real_lmo) -> dict:
    ap = {split: r["linemod"]["mean"]["ap_adds"] for split, r in reports.items()}
    rot = {split: r["linemod"]["mean"]["rotation_error_deg_median"] for split, r in reports.items()}
    mspd = {
        split: {k: v["bop19_average_recall_mspd"] for k, v in r["bop19"]["scores"].items()}
        for split, r in reports.items()
        if r.get("bop19")
    }
    out = {
        "preset": preset,
        "minutes": round(minutes, 2),
        "ap_adds": ap,
        "rotation_median_deg": rot,
        "ar_mspd": mspd,
        "stages": log.rows,
        "tsne": study,
        "real_lmo": None if real_lmo is None else str(real_lmo),
    }
    out["bop19"] = {
        split: {
            r: {k: s[k] for k in ("bop19_average_recall_mssd", "bop19_average_recall_mspd")}
            for r, s in rep["bop19"]["scores"].items()
        }
        for split, rep in reports.items()
        if rep.get("bop19")
    }
    return out


def summary_line(result: dict) -> str:
    """The machine-readable last line: mean ADD(S) accuracies (0..1), then the median rotation
    errors (degrees) and BOP19 AR_MSPD of every read-out (CVML, codebook, chance), the wall time."""
    ap, rot, mspd = result["ap_adds"], result.get("rotation_median_deg", {}), result.get("ar_mspd", {})
    if result.get("real_lmo"):
        splits = {"lmo_real": "lmo_real", "lmo_twin": "lmo_twin"}
        head = [f"lmo_real_{r}={ap['lmo_real'][r]:.4f}" for r in ("cvml", "codebook", "chance")]
        if "lmo_twin" in ap:
            head.append(f"lmo_twin_cvml={ap['lmo_twin']['cvml']:.4f}")
    else:
        splits = {"test": "lm", "test_lmo": "lmo"}
        head = [
            f"lm_cvml={ap['test']['cvml']:.4f}",
            f"lm_codebook={ap['test']['codebook']:.4f}",
            f"lmo_cvml={ap['test_lmo']['cvml']:.4f}",
            f"lmo_codebook={ap['test_lmo']['codebook']:.4f}",
            f"lm_chance={ap['test']['chance']:.4f}",
        ]
    tail = []
    for split, key in splits.items():
        for name, values, fmt in (("rot", rot, ".1f"), ("mspd", mspd, ".3f")):
            tail += [
                f"{key}_{name}_{r}={values[split][r]:{fmt}}"
                for r in ("cvml", "codebook", "chance")
                if split in values and values[split].get(r) is not None
            ]
    return "demo summary: " + " ".join(head + tail + [f"minutes={result['minutes']:.1f}"])


def _report_md(
    out: Path, p: DemoPreset, result: dict, reports: dict, names: dict, study: dict, synth_summary: dict, log: StageLog
) -> str:
    lines = [
        f"# cvmljax demo ({p.name} preset)",
        "",
        "![inputs, reconstructions and poses](showcase.png)",
        "",
        "Per object, test crops the autoencoder never saw: the input, its reconstruction (the clean "
        "render it learned to produce) and the input with the GT box (green) and both read-outs' boxes.",
        "",
        f"Wall time {result['minutes']:.1f} min. Dataset {synth_summary['root']} "
        f"(synth preset {synth_summary['preset']}). " + " ".join(p.notes),
        "",
        "## Results (ADD(S) accuracy at 10 % of the diameter, %; GT boxes)",
        "",
    ]
    titles = {
        "test": "LineMod-like synthetic test split (one object per image, clutter behind)",
        "test_lmo": "LM-O-like synthetic test split (every object, tight clusters, occluders)",
        "lmo_real": "real LM-O test images (GT boxes)",
        "lmo_twin": "the synthetic twin of the real LM-O test images (same poses, room recipe)",
    }
    for split, report in reports.items():
        lines += [
            f"### {titles.get(split, split)}",
            "",
            "```",
            table(report, names),
            "```",
            "",
            f"Full report: [eval/{split}/report.md](eval/{split}/report.md)",
            "",
        ]
        if report.get("overlays"):
            lines += [f"![{split} overlay](eval/{split}/{report['overlays'][0]})", ""]
    if result.get("learning_curve"):
        lines += [
            "## Learning curve",
            "",
            "The heads refitted on nested random subsets of each object's training latents (n crops to "
            "train, n / 9 to validate), the autoencoder fixed; the last row is the run's own heads. "
            "AP(ADD(S)) %, then the median rotation error in degrees (CVML / codebook).",
            "",
            "```",
            learning_curve.table(result["learning_curve"]),
            "```",
            "",
            f"![learning curve]({learning_curve.CURVE_PNG})",
            "",
        ]
    agree = study["neighbour_agreement_k5"]
    lines += [
        "## Latent study",
        "",
        f"One autoencoder over objects {sorted(int(o) for o in study['per_object'])}; "
        f"t-SNE of {study['points']} test latents. Share of 5 nearest neighbours of the same object: "
        f"latent space {agree['object_latent']:.2f}, t-SNE plane {agree['object_tsne']:.2f}"
        + (
            f"; of the same genus: {agree['genus_latent']:.2f} / {agree['genus_tsne']:.2f}"
            if "genus_latent" in agree
            else ""
        )
        + ".",
        "",
        "![t-SNE](tsne.png)",
        "",
        "## The exported predictor on one test image",
        "",
        f"`cvml export` of this run, reloaded with `load_predictor` and run with `estimate_poses` on "
        f"scene {result['predict']['scene_id']} image {result['predict']['im_id']} with its GT boxes "
        "(GT green, estimate blue):",
        "",
        "![predict](predict_overlay.png)",
        "",
        "## Stages",
        "",
        "| stage | seconds | reused | detail |",
        "|---|---:|---|---|",
    ]
    for row in log.rows:
        lines.append(
            f"| {row['stage']} | {row['seconds']:.1f} | {'yes' if row['reused'] else 'no'} | {row['detail']} |"
        )
    lines += [
        "",
        "Per-object training curves: `obj_*/ae/curves.png`, reconstructions `obj_*/ae/recon/`, "
        "heads `obj_*/heads/curves.png`.",
        "",
        f"`{summary_line(result)}`",
        "",
    ]
    return "\n".join(lines)
