"""The synthetic twin of a BOP test split: its images re-rendered by the room recipe.

`generate_twin(OUT, SOURCE_ROOT, split="test")` renders, for every image of SOURCE_ROOT/split,
the annotated objects at their ground-truth poses with that image's K and size, in a room of
the training recipe (photo-textured floor and walls, distractors behind the objects, random
lights and materials, camera effects), and writes a BOP split with the same scene, image and
instance ids: the source's scene_gt.json and scene_camera.json (K) unchanged, scene_gt_info.json,
masks and depth from the render. The source's models and test_targets*.json files are copied,
so `cvml prep` and `cvml evaluate` run on the twin as on the source.

Scored side by side, the real split and its twin separate the domain gap (real vs twin: same
poses, same occlusion by the annotated objects) from the pose and occlusion gap (twin vs our own
synthetic test). What a twin cannot reproduce: occluders that are not among the meshes (in
LM-O the bench vise, the cables, the board and the clutter of the desk), the real objects'
texture detail beyond their vertex colours, and the real lighting.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import atomic
from data_prep import layouts, rooms, scene_job, synth
from data_prep import objects as objects_lib
from data_prep.photos import PhotoBank

TWIN_VERSION = 1
TWIN_SPLIT_INDEX = 7  # seeds twin scenes apart from synth's splits (0, 1, 2)


class TwinError(ValueError):
    """A twin that cannot be made: one line naming the file or setting."""


@dataclass(frozen=True)
class TwinJob:
    """One source scene to re-render: plain values only (it crosses process boundaries)."""

    out_root: str
    source_scene: str
    split: str
    seed: int
    width: int
    height: int
    scene_recipe: str
    backgrounds: str | None
    image_ids: tuple[int, ...] | None = None  # a subset of the scene's images (None: all)


def _image_size(source: Path) -> tuple[int, int]:
    camera = source / "camera.json"
    if not camera.is_file():
        raise TwinError(f"{camera}: not found; a twin takes the image size (width, height) from it")
    raw = json.loads(camera.read_text())
    try:
        return int(raw["width"]), int(raw["height"])
    except (KeyError, TypeError, ValueError):
        raise TwinError(f"{camera}: expected integer 'width' and 'height'") from None


def render_twin_scene(job: TwinJob) -> dict:
    """Render one scene of the twin (temporary folder, then rename); a finished one is skipped."""
    source = Path(job.source_scene)
    final = Path(job.out_root) / job.split / source.name
    if final.is_dir():
        return {"scene_id": int(source.name), "images": None, "skipped": True}
    renderer = scene_job.worker_renderer(Path(job.out_root) / "models")
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # bit-identical images, as synth
    try:
        return _render(job, renderer, source, final)
    finally:
        cv2.setNumThreads(cv_threads)


def _render(job: TwinJob, renderer, source: Path, final: Path) -> dict:
    for stale in final.parent.glob(f".tmp_{source.name}_*"):
        shutil.rmtree(stale)
    tmp = final.parent / f".tmp_{source.name}_{os.getpid()}"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (tmp / sub).mkdir(parents=True)
    gt = bop.load_scene_gt(source / "scene_gt.json")
    cameras = bop.load_scene_camera(source / "scene_camera.json")
    missing = sorted(set(gt) - set(cameras))
    if missing:
        raise TwinError(f"{source / 'scene_camera.json'}: no camera for image(s) {missing[:5]}")
    room = rooms.RECIPES[job.scene_recipe]
    bank, pool = scene_job.worker_scenery(job.backgrounds)
    geo = {o: layouts.ObjectGeometry(renderer.vertices(o)) for o in renderer.obj_ids}
    rng = np.random.default_rng(np.random.SeedSequence([job.seed, TWIN_SPLIT_INDEX, int(source.name)]))
    if job.image_ids is not None:
        gt = {i: gt[i] for i in job.image_ids if i in gt}
    infos = {}
    for im_id in sorted(gt):
        poses = [(p.obj_id, np.asarray(p.cam_R_m2c), np.asarray(p.cam_t_m2c)) for p in gt[im_id]]
        layout = rooms.twin_layout(rng, geo, poses, bank=bank if room.photos else None, pool=pool)
        K = np.asarray(cameras[im_id].K)
        rgb, depth, quality, rendered = scene_job.render_room_image(
            rng, renderer, layout, K, job.width, job.height, room, bank
        )
        _, infos[im_id] = scene_job.write_image(tmp, im_id, rgb, depth, quality, layout.objects, rendered)
    if job.image_ids is None:
        shutil.copyfile(source / "scene_gt.json", tmp / "scene_gt.json")  # the source's poses, byte for byte
    else:
        bop.write_scene_gt(tmp / "scene_gt.json", gt)
    bop.write_scene_camera(
        tmp / "scene_camera.json",
        {im_id: bop.SceneCamera(K=np.asarray(cameras[im_id].K), depth_scale=synth.DEPTH_SCALE) for im_id in sorted(gt)},
    )
    bop.write_scene_gt_info(tmp / "scene_gt_info.json", infos)
    os.rename(tmp, final)
    return {"scene_id": int(source.name), "images": len(gt), "skipped": False}


def generate_twin(
    out_root,
    source_root,
    *,
    split: str = "test",
    seed: int = 0,
    workers: int = 1,
    scene_recipe: str = synth.DEFAULT_SCENE_RECIPE,
    backgrounds=None,
    image_ids=None,
    progress: bool = True,
) -> dict:
    """Render (or complete) the twin of source_root/split under out_root; return a summary.
    image_ids: only these images of each scene (tests; None: all)."""
    start = time.perf_counter()
    source, out = Path(source_root).resolve(), Path(out_root)
    if scene_recipe not in rooms.RECIPES:
        raise TwinError(f"--scene-recipe {scene_recipe!r}: a twin takes a room recipe, one of {list(rooms.RECIPES)}")
    models = source / "models"
    if not (models / "models_info.json").is_file():
        raise TwinError(f"--twin {source}: no models/models_info.json; expected a BOP dataset root")
    scenes = sorted(p for p in (source / split).glob("[0-9]" * 6) if (p / "scene_gt.json").is_file())
    if not scenes:
        raise TwinError(f"--twin {source}: no {split}/%06d/scene_gt.json; expected a BOP split {split!r}")
    width, height = _image_size(source)
    backgrounds = None if backgrounds is None else str(Path(backgrounds).resolve())
    PhotoBank.default() if backgrounds is None else PhotoBank.from_dir(backgrounds)  # fail early, in one line
    config = {
        "twin_version": TWIN_VERSION,
        "source": str(source),
        "split": split,
        "seed": int(seed),
        "scene_recipe": scene_recipe,
        "backgrounds": backgrounds or "default",
    }
    if image_ids is not None:
        image_ids = tuple(sorted(int(i) for i in image_ids))
        config["image_ids"] = list(image_ids)
    out.mkdir(parents=True, exist_ok=True)
    config_path = out / "twin_config.json"
    if config_path.is_file() and json.loads(config_path.read_text()) != config:
        raise TwinError(f"{out}: holds a twin made with other settings (see {config_path.name}); use another OUT_ROOT")
    atomic.write_json(config_path, config)
    objects_lib.copy_models(models, out)
    for name in ("camera.json", *sorted(p.name for p in source.glob("test_targets*.json"))):
        shutil.copyfile(source / name, out / name)
    (out / split).mkdir(exist_ok=True)
    jobs = [
        TwinJob(str(out), str(p), split, int(seed), width, height, scene_recipe, backgrounds, image_ids) for p in scenes
    ]
    results = synth.run_jobs(render_twin_scene, jobs, workers, progress, "twin scenes")
    return {
        "root": str(out),
        "source": str(source),
        "split": split,
        "scenes": len(jobs),
        "rendered": sum(not r["skipped"] for r in results),
        "seconds": time.perf_counter() - start,
    }
