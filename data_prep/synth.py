"""The synthetic BOP dataset generator, deterministic from a seed.

`generate(out_root, preset=..., seed=...)` writes a BOP dataset root:

    camera.json                the LineMod camera of train_pbr (640 x 480, depth_scale 0.1)
    models/, models_eval/      obj_%06d.ply (mm, normals, vertex colours) + models_info.json;
                               models/objects_genus.json for the built-in objects
    train_pbr/%06d/            training scenes: several objects per image at random poses,
                               random backgrounds, lights and distractors, mutual occlusion
    test/%06d/                 LineMod-like test: one scene per object (scene_id = obj_id), one
                               annotated target per image, little occlusion, a slightly different
                               camera K, other lighting, sensor noise and blur (a domain gap)
    test_lmo/000002/           LM-O-like test: every object in every image, heavy occlusion
    test_targets_bop19.json    BOP19 targets of test_lmo (as the real lmo/test_targets_bop19.json)
    test_targets_lm.json       targets of test (scene_id, im_id, obj_id, inst_count = 1)
    synth_config.json          the settings that made the dataset; a re-run must use the same

Each scene folder holds rgb/ (jpg), depth/ (uint16 png, depth_mm = value * depth_scale),
mask/ and mask_visib/ (%06d_%06d.png, 0/255), scene_gt.json, scene_gt_info.json and
scene_camera.json. mask is the object rendered alone; mask_visib is mask & (the object's depth
equals the scene depth); bbox_obj and px_count_all see the whole silhouette, also outside the
image (as bop_toolkit's calc_gt_info).

Poses (default "upright", like the LineMod test images): objects stand on a support plane with
model +z up, at random positions and yaw; the camera looks at them from elevation -15..89 deg
(mostly above 0), any azimuth, a small roll, from 400-1500 mm away; every training object's
own depth t_z lies in 400-1500 mm (objects of a cluster that land nearer or farther are left out,
as are those out of view). "uniform": uniform SO(3) rotations floating in front of the camera,
no support, t_z in the same range.

Determinism and resumability: scene (split, scene_id) draws everything from
SeedSequence([seed, split_index, scene_id]), so a scene is the same whoever renders it and
in whatever order. A scene is rendered into a temporary folder and renamed when complete;
finished scenes are skipped on a re-run.
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import atomic, presets
from cvmljax.core.presets import SynthPreset
from cvmljax.core.workers import end_with_parent
from data_prep import objects as objects_lib
from data_prep import rooms
from data_prep.layouts import HEIGHT, WIDTH
from data_prep.photos import PhotoBank
from data_prep.scene_job import (
    DEPTH_SCALE,
    K_LINEMOD,
    SPLITS,
    VISIB_MIN,
    SceneJob,
    SynthError,
    render_scene_job,
)

# Version 1 is the "plane" recipe (unchanged since); version 2 made "room" the default for
# upright training scenes. A dataset records its version and recipe in synth_config.json.
GENERATOR_VERSION = 2
PLANE_GENERATOR_VERSION = 1
SCENE_RECIPES = ("plane", *rooms.RECIPES)
DEFAULT_SCENE_RECIPE = "room"
LMO_SCENE_ID = 2  # as the real LM-O test scene
TARGETS_FILES = {"test_lmo": "test_targets_bop19.json", "test": "test_targets_lm.json"}
POSE_DISTRIBUTIONS = ("upright", "uniform")


# ------------------------------------------------------------------------------- the dataset


def _resolve_objects(objects: Sequence[str] | None, models_dir: Path | None) -> tuple:
    """(built-in ProceduralObjects or None, obj_ids) for --objects / --models ("a,b" lists allowed)."""
    if objects is not None:
        objects = [part for item in objects for part in str(item).split(",") if part]
    if models_dir is None:
        built = objects_lib.builtin_objects(objects)
        return built, tuple(o.obj_id for o in built)
    info_path = Path(models_dir) / "models_info.json"
    if not info_path.is_file():
        raise SynthError(f"--models {models_dir}: no models_info.json there; expected a BOP models folder")
    available = sorted(bop.load_models_info(info_path))
    if objects is None:
        return None, tuple(available)
    try:
        wanted = sorted({int(o) for o in objects})
    except ValueError:
        raise SynthError(f"--objects {list(objects)}: with --models expected obj_ids among {available}") from None
    missing = sorted(set(wanted) - set(available))
    if missing:
        raise SynthError(f"--objects: {missing} not in {info_path} (has {available})")
    return None, tuple(wanted)


def plan_jobs(
    root: Path,
    preset: SynthPreset,
    seed: int,
    pose_distribution: str,
    obj_ids: tuple,
    *,
    scene_recipe: str = "plane",
    backgrounds: str | None = None,
    distractor_models: tuple[str, ...] = (),
) -> list[SceneJob]:
    """Every scene of the dataset, in a fixed order."""
    common = dict(
        root=str(root),
        seed=seed,
        pose_distribution=pose_distribution,
        objects_per_image=preset.objects_per_image,
        obj_ids=obj_ids,
        instances_per_object=preset.instances_per_object,
        scene_recipe=scene_recipe,
        backgrounds=backgrounds,
        distractor_models=distractor_models,
    )
    jobs = [
        SceneJob(split="train_pbr", scene_id=s, n_images=preset.images_per_scene, **common)
        for s in range(preset.train_scenes)
    ]
    jobs += [SceneJob(split="test", scene_id=o, n_images=preset.test_images_per_object, **common) for o in obj_ids]
    jobs += [
        SceneJob(split="test_lmo", scene_id=LMO_SCENE_ID + s, n_images=preset.images_per_scene, **common)
        for s in range(preset.test_lmo_scenes)
    ]
    return jobs


def _write_targets(root: Path, split: str) -> None:
    rows = []
    for scene_dir in sorted((root / split).glob("[0-9]" * 6)):
        gt = bop.load_scene_gt(scene_dir / "scene_gt.json")
        info = bop.load_scene_gt_info(scene_dir / "scene_gt_info.json")
        for im_id in sorted(gt):
            counts = Counter(p.obj_id for p, i in zip(gt[im_id], info[im_id]) if i.visib_fract >= VISIB_MIN)
            rows += [(int(scene_dir.name), im_id, obj_id, n) for obj_id, n in sorted(counts.items())]
    table = {
        k: np.array([r[i] for r in rows], np.int64) for i, k in enumerate(("scene_id", "im_id", "obj_id", "inst_count"))
    }
    bop.write_test_targets(root / TARGETS_FILES[split], table)


def _check_config(root: Path, config: dict) -> None:
    path = root / "synth_config.json"
    config = json.loads(json.dumps(config))  # tuples -> lists, as read back
    if path.is_file():
        old = json.loads(path.read_text())
        if old != config:
            diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
            if old.get("generator_version") != config.get("generator_version"):
                raise SynthError(
                    f"{root}: holds a dataset of generator version {old.get('generator_version')} (scene recipe "
                    f"{old.get('scene_recipe', 'plane')!r}), this request is version {config['generator_version']} "
                    f"({config.get('scene_recipe', 'plane')!r}); pass --scene-recipe "
                    f"{old.get('scene_recipe', 'plane')} to complete it, or use another OUT_ROOT"
                )
            raise SynthError(
                f"{root}: holds a dataset generated with other settings ({', '.join(diff)} differ, see "
                f"{path.name}); use another OUT_ROOT or delete it"
            )
    else:
        atomic.write_json(path, config, layout="bop")


def generate(
    out_root: str | Path,
    *,
    preset: str = "demo",
    seed: int = 0,
    workers: int = 1,
    models_dir: str | Path | None = None,
    objects: Sequence[str] | None = None,
    pose_distribution: str = "upright",
    scene_recipe: str = DEFAULT_SCENE_RECIPE,
    backgrounds: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Generate (or complete) the synthetic BOP dataset at out_root; return a summary.

    Summary: {"root", "preset", "seconds", "splits": {split: {"images", "scenes",
    "instances": {obj_id: n}, "visible": {obj_id: n with visib_fract >= 0.1}}}, "rendered", "skipped"}.
    """
    try:
        spec = presets.preset(preset, "synth").synth
    except presets.PresetError as err:
        raise SynthError(str(err)) from None
    if pose_distribution not in POSE_DISTRIBUTIONS:
        raise SynthError(f"--pose-distribution {pose_distribution!r}: expected one of {list(POSE_DISTRIBUTIONS)}")
    if workers < 1:
        raise SynthError(f"--workers {workers}: expected >= 1")
    if scene_recipe not in SCENE_RECIPES:
        raise SynthError(f"--scene-recipe {scene_recipe!r}: expected one of {list(SCENE_RECIPES)}")
    if backgrounds is not None:
        backgrounds = str(Path(backgrounds).resolve())
        if scene_recipe == "plane":
            raise SynthError("--backgrounds: only the room recipes use a photo bank; --scene-recipe is 'plane'")
    if scene_recipe != "plane":  # a bad bank fails here, in one line, not in a worker
        PhotoBank.default() if backgrounds is None else PhotoBank.from_dir(backgrounds)
    start = time.perf_counter()
    root = Path(out_root)
    built, obj_ids = _resolve_objects(objects, None if models_dir is None else Path(models_dir))
    preset_fields = asdict(spec)
    if spec.instances_per_object == 1:  # as before the field existed: earlier datasets still match
        del preset_fields["instances_per_object"]
    config = {
        "generator_version": PLANE_GENERATOR_VERSION if scene_recipe == "plane" else GENERATOR_VERSION,
        "preset": preset_fields,
        "seed": int(seed),
        "pose_distribution": pose_distribution,
        "obj_ids": list(obj_ids),
        "models": "built-in" if models_dir is None else str(Path(models_dir).resolve()),
    }
    distractor_models: tuple[str, ...] = ()
    if scene_recipe != "plane":  # a version 1 dataset has neither key: it still matches "plane"
        config["scene_recipe"] = scene_recipe
        config["backgrounds"] = "default" if backgrounds is None else backgrounds
        if models_dir is not None:
            others = sorted(set(bop.load_models_info(Path(models_dir) / "models_info.json")) - set(obj_ids))
            distractor_models = tuple(str((Path(models_dir) / f"obj_{o:06d}.ply").resolve()) for o in others)
    root.mkdir(parents=True, exist_ok=True)
    _check_config(root, config)
    if built is not None:
        objects_lib.write_models(root, built)
    else:
        objects_lib.copy_models(models_dir, root, obj_ids)
    atomic.write_json(
        root / "camera.json",
        {
            "cx": K_LINEMOD[0, 2],
            "cy": K_LINEMOD[1, 2],
            "depth_scale": DEPTH_SCALE,
            "fx": K_LINEMOD[0, 0],
            "fy": K_LINEMOD[1, 1],
            "height": HEIGHT,
            "width": WIDTH,
        },
        layout="bop",
    )
    for split in SPLITS:
        (root / split).mkdir(exist_ok=True)

    jobs = plan_jobs(
        root,
        spec,
        int(seed),
        pose_distribution,
        obj_ids,
        scene_recipe=scene_recipe,
        backgrounds=backgrounds,
        distractor_models=distractor_models,
    )
    results = run_jobs(render_scene_job, jobs, workers, progress, "synth scenes")
    results.sort(key=lambda r: (SPLITS.index(r["split"]), r["scene_id"]))
    for split in TARGETS_FILES:
        _write_targets(root, split)

    splits = {}
    for split in SPLITS:
        rows = [r for r in results if r["split"] == split]
        inst, vis = Counter(), Counter()
        for r in rows:
            inst.update(r["instances"])
            vis.update(r["visible"])
        splits[split] = {
            "scenes": len(rows),
            "images": sum(r["images"] for r in rows),
            "instances": dict(sorted(inst.items())),
            "visible": dict(sorted(vis.items())),
        }
    return {
        "root": str(root),
        "preset": preset,
        "seconds": time.perf_counter() - start,
        "splits": splits,
        "rendered": sum(not r["skipped"] for r in results),
        "skipped": sum(r["skipped"] for r in results),
    }


def _pool_worker_init() -> None:
    end_with_parent()
    # One process per core already: Mesa's llvmpipe rasterising in the calling thread and
    # single-threaded OpenCV, as prep's workers, instead of two threads each on every core.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    cv2.setNumThreads(1)


def run_jobs(fn, jobs: list, workers: int, progress: bool, desc: str) -> list:
    """fn(job) for every job, in `workers` spawned processes (one job or one worker: here), with
    a progress bar; results in completion order. fn must be a module-level function."""
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc=desc, unit="scene", disable=not progress)
    results = []
    if workers == 1 or len(jobs) == 1:
        for job in jobs:
            results.append(fn(job))
            bar.update()
    else:
        import multiprocessing

        # spawn: a fresh interpreter per worker, so no GL or thread state is inherited by fork.
        with multiprocessing.get_context("spawn").Pool(workers, initializer=_pool_worker_init) as pool:
            for result in pool.imap_unordered(fn, jobs):
                results.append(result)
                bar.update()
    bar.close()
    return results


def format_summary(summary: dict) -> str:
    """A few lines: instances (and visible >= 10 %) per object and split, and the time taken."""
    lines = [
        f"synthetic dataset {summary['root']} (preset {summary['preset']}): "
        f"{summary['rendered']} scenes rendered, {summary['skipped']} already there, "
        f"{summary['seconds']:.1f} s"
    ]
    for split, s in summary["splits"].items():
        per_obj = ", ".join(f"{o}: {n} ({s['visible'].get(o, 0)})" for o, n in s["instances"].items())
        lines.append(
            f"  {split}: {s['scenes']} scenes, {s['images']} images; instances (visible >= 10 %) per obj_id: {per_obj}"
        )
    return "\n".join(lines)
