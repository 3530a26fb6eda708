"""The main job end to end on the built-in synthetic dataset: `cvml demo` (and `bin/demo`).

    synth -> prep (train_pbr, test, test_lmo) -> per object: autoencoder -> latents -> heads
    -> evaluation on both test splits (CVML and codebook read-outs side by side)
    -> one multi-object autoencoder -> t-SNE of its test latents
    -> a short synthetic video tracked (demo preset) -> OUT/report.md

Everything lands under one folder (default runs/demo/):

    dataset/          the synthetic BOP dataset (data_prep.synth)
    shards/           the prepared crops and targets (data_prep.prep, cvmljax.data.shards)
    obj_%06d/, eval/  the pose run (cvmljax.run.pipeline layout) and its reports (cvmljax.run.evaluate)
    multi/ae/         the multi-object autoencoder; tsne.png its latent study (cvmljax.run.tsne)
    sequence/, track/ the synthetic video (data_prep.sequence) and its tracked poses
                      (cvmljax.tracking); track.mp4, track_strip.png
    report.md, summary.json

Each stage is one of the library's functions and keeps their reuse rules: synth and prep skip
finished scenes and shards, the pose stages skip outputs whose input fingerprints match, and
an autoencoder run is reused when its config and shard manifest are unchanged (else redone).
A re-run therefore reuses what is finished and says so per stage.

The package: `steps` (the logged, reusable stages),
`report` (tables, the summary line, report.md) and `run_demo` here, which strings them together;
how big each stage is comes from the preset's row of cvmljax.core.presets.

Real data: `run_demo(..., real_lmo=ROOT)` renders the training set from ROOT's meshes
(`cvml synth --models ROOT/models`) and evaluates on ROOT's real test images (GT boxes).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

from cvmljax.core import atomic, heads_config, presets
from cvmljax.core import config as ae_config
from cvmljax.data import batches, shards
from cvmljax.demo.report import report_md, summarise, summary_line, table
from cvmljax.demo.steps import (
    MULTI_AE,
    SYNTH_DATASET,
    TWIN_DATASET,
    DemoError,
    StageLog,
    compilation_cache,
    end_ae_stage,
    export_and_predict,
    object_names,
    prep_split,
    present_targets,
    showcase,
    start_ae_stage,
    timed_stage,
    tracked_sequence,
    train_ae_stage,
)
from cvmljax.run import ae_latents, ae_pool, evaluate, learning_curve, pipeline, refine_run, run_layout, tsne
from cvmljax.training import train

__all__ = ["DemoError", "present_targets", "run_demo", "summary_line", "table"]


def run_demo(
    out="runs/demo",
    *,
    preset: str = "demo",
    seed: int = 0,
    workers: int | None = None,
    real_lmo=None,
    scene_recipe: str | None = None,
    overrides: tuple[str, ...] = (),
    refine: bool = False,
    progress: bool = True,
    echo: Callable[[str], None] = print,
) -> dict:
    """Run (or finish, or reuse) the whole demo under `out`; returns the summary dict.

    real_lmo: a BOP LM-O root (e.g. ../shared/data/lmo): train on synthetic renders of its meshes
    and evaluate on its real test images with GT boxes, instead of the synthetic test splits.
    scene_recipe: the synthetic training scenes (None: the preset's); overrides: config overrides
    on top of the preset's, SECTION.FIELD=VALUE of the autoencoder's sections model and train
    ("train.augment_preset=real") and the read-outs' heads ("heads.depth_readout=size_ratio").
    refine: also refine every test pose with the object's mesh (cvmljax.run.refine_run; the meshes
    of real_lmo or of the synthetic dataset) and report it beside the model-free poses.
    """
    import os

    from data_prep import synth

    try:
        p = presets.preset(preset, "demo")
    except presets.PresetError as err:
        raise DemoError(str(err)) from None
    base = p.ae()
    try:  # one grammar for the autoencoder's sections and the read-outs': SECTION.FIELD=VALUE
        parts = ae_config.apply_overrides(
            {"model": base.model, "train": base.train, "heads": p.heads()},
            (f"train.seed={seed}", *overrides),
            error=DemoError,
        )
    except heads_config.HeadsError as err:
        raise DemoError(str(err)) from None
    ae_cfg = dataclasses.replace(base, model=parts["model"], train=parts["train"])
    heads_cfg = parts["heads"]
    out = Path(out)
    compilation_cache(out / ".jax_cache")
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    log = StageLog(echo)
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
        preset=p.synth.name,
        seed=seed,
        workers=workers,
        models_dir=models_dir,
        objects=p.demo.synth_objects,
        scene_recipe=scene_recipe or p.demo.scene_recipe,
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
    train_dirs = prep_split(log, data_root, "train_pbr", obj_ids, out, size, workers, None, dataset, progress)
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
        recipe = scene_recipe or p.demo.scene_recipe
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
        folders = prep_split(log, root, split, obj_ids, out, size, workers, targets, ds, progress)
        test_dirs[name] = dict(zip(obj_ids, folders))

    # 2. per object: autoencoder -> latents -> heads
    run_layout.update_run(
        out,
        objects=obj_ids,
        dataset_root=run_layout.recorded_path(out, data_root),
        train_split="train_pbr",
        demo_preset=preset,
    )
    # The autoencoders side by side, one per CPU core (cvmljax.run.ae_pool), then each object's read-out.
    epochs_before = {
        obj_id: start_ae_stage(log, f"obj {obj_id} autoencoder", run_layout.ae_dir(out, obj_id), ae_cfg, [train_dir])
        for obj_id, train_dir in zip(obj_ids, train_dirs)
    }

    def ae_done(obj_id, result, seconds):
        stage, run_dir = f"obj {obj_id} autoencoder", run_layout.ae_dir(out, obj_id)
        end_ae_stage(log, stage, run_dir, epochs_before[obj_id], result, seconds)

    ae_jobs, cpus = list(zip(obj_ids, train_dirs)), ae_pool.available_cpus()[:workers]  # --workers 1: one by one
    ae_pool.train_autoencoders(out, ae_jobs, ae_cfg, progress=progress, on_done=ae_done, cpus=cpus)
    for obj_id, train_dir in zip(obj_ids, train_dirs):
        splits = {"train_pbr": train_dir, **{name: d[obj_id] for name, d in test_dirs.items()}}
        for split, folder in splits.items():
            timed_stage(
                log,
                f"obj {obj_id} encode {split}",
                [run_layout.latents_path(out, obj_id, split)],
                lambda: ae_latents.encode_split(out, obj_id, folder, split),
            )
        timed_stage(
            log,
            f"obj {obj_id} heads",
            [run_layout.heads_dir(out, obj_id) / "heads_config.json"],
            lambda: pipeline.train_heads(out, obj_id, heads_cfg, train_split="train_pbr", seed=seed, progress=progress),
        )

    # 3. evaluation
    names = object_names(real_lmo if real_lmo is not None else data_root)
    reports = {}
    for split in test_dirs:
        start = time.perf_counter()
        reports[split] = evaluate.evaluate_run(out, split, overlays=p.demo.overlays, seed=seed)
        log.done(
            f"evaluate {split}",
            time.perf_counter() - start,
            False,
            f"report {run_layout.eval_dir(out, split) / 'report.md'}",
        )

    refined, refined_sheets = {}, {}
    if refine:
        models = (real_lmo if real_lmo is not None else data_root) / "models"
        for split in test_dirs:
            start = time.perf_counter()
            refined[split] = refine_run.evaluate_refined(out, split, models_dir=models, seed=seed, progress=progress)
            sheet = refine_run.refinement_sheet(out, split, models, out / f"refined_{split}.png", seed=seed)
            refined_sheets[split] = sheet.name
            log.done(
                f"refine {split}",
                time.perf_counter() - start,
                False,
                f"report {run_layout.eval_dir(out, split) / 'refined.md'}, crops {sheet}",
            )

    showcase_split = "lmo_real" if "lmo_real" in test_dirs else "test"
    start = time.perf_counter()  # redrawn each run, as the evaluation: seconds
    sheet = showcase(out, obj_ids, showcase_split, names, seed)
    log.done(
        "showcase",
        time.perf_counter() - start,
        False,
        f"inputs, reconstructions and poses of {showcase_split} crops -> {sheet}",
    )

    curve = None
    if p.demo.learning_curve:
        curve = timed_stage(
            log,
            "learning curve",
            [out / learning_curve.CURVE_JSON],
            lambda: learning_curve.heads_learning_curve(
                out, obj_ids, p.demo.learning_curve, list(test_dirs), heads_cfg, seed=seed, echo=echo
            ),
            f"heads on {', '.join(map(str, p.demo.learning_curve))} and all training crops per object -> "
            f"{out / learning_curve.CURVE_PNG}",
        )

    # 4. the trained predictor as users call it: export, reload, poses in one full test image
    predicted = export_and_predict(log, out, obj_ids, test_sets, seed)

    # 5. latent study: one autoencoder over every object
    multi_dir = out / MULTI_AE
    multi_cfg = ae_config.with_overrides(ae_cfg, f"train.max_epochs={p.demo.multi_max_epochs}")

    def train_multi():
        data = shards.combine([shards.open_shards(d) for d in train_dirs])
        tr, va = batches.ae_split(data, multi_cfg.train)
        return train.train_autoencoder(
            multi_cfg, batches.Subset(data, tr), batches.Subset(data, va), multi_dir, resume=True, progress=progress
        )

    train_ae_stage(log, "multi-object autoencoder", multi_dir, multi_cfg, train_dirs, progress, train_multi)
    start = time.perf_counter()
    study_dirs = [d for split in test_dirs.values() for d in split.values()]
    study = tsne.latent_study(multi_dir, study_dirs, out / "tsne.png", seed=seed, max_per_object=p.demo.tsne_per_object)
    log.done("t-SNE", time.perf_counter() - start, False, f"{study['points']} test latents -> {study['png']}")

    # 6. poses in every frame of a short synthetic video (cvml synth --sequence, cvml track)
    tracked = None
    if p.demo.track_frames and real_lmo is None:
        tracked = tracked_sequence(log, out, p.demo.synth_objects, p.demo.track_frames, seed, workers)

    minutes = (time.perf_counter() - t0) / 60.0
    result = summarise(preset, reports, study, log, minutes, real_lmo, refined)
    result["predict"] = predicted
    if refined:
        result["refined_reports"], result["refined_sheet"] = refined, refined_sheets
    result["learning_curve"] = curve
    result["track"] = tracked
    atomic.write_json(out / "summary.json", result)
    atomic.write_bytes(out / "report.md", report_md(out, p, result, reports, names, study, summary, log).encode())
    for split, report in reports.items():
        echo(
            f"\n{split}: ADD(S) accuracy at 10 % of the diameter, % (GT boxes; all read-outs share one "
            f"translation)\n" + table(report, names)
        )
    for split, rep in refined.items():
        echo(f"\n{split}: the mesh refinement beside the model-free poses\n" + refine_run.table(rep))
    if curve is not None:
        echo(
            "\nlearning curve: AP(ADD(S)) and median rotation error (deg) against the crops per object the "
            "heads were fitted on (one autoencoder)\n" + learning_curve.table(curve)
        )
    echo(
        f"\nt-SNE of the multi-object autoencoder's test latents: {study['png']} (5-NN object agreement "
        f"in the latent space {study['neighbour_agreement_k5']['object_latent']:.2f})"
    )
    if tracked is not None:
        per_object = "; ".join(
            f"{names.get(o) or f'obj {o}'} {v['rotation_error_deg_median']:.1f} deg, "
            f"{v['translation_error_mm_median']:.1f} mm, jitter {v['jitter']['rotation_deg']:.2f} deg"
            for o, v in tracked["per_object"].items()
            if v["rotation_error_deg_median"] is not None
        )
        echo(
            f"\ntracked sequence ({tracked['frames']} frames, ground-truth boxes, --smooth): {tracked['fps']} "
            f"frames/s; median errors {per_object} -> {tracked['video']}"
        )
    echo(f"report: {out / 'report.md'}")
    echo(summary_line(result))
    return result
