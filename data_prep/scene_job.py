"""One synthetic scene, rendered in a worker: its layout, images, masks and BOP annotations.

`render_scene_job(SceneJob)` draws the scene's images from SeedSequence([seed, split index,
scene_id]) (data_prep.layouts for the poses, data_prep.rooms for the room recipes), renders
them (data_prep.render), writes rgb/, depth/, mask/, mask_visib/ and the scene's JSON files into
a temporary folder and renames it when complete. data_prep.synth plans the jobs and runs them;
data_prep.twin renders with the same functions. The camera and file-format constants of the
generated datasets live here too.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop
from data_prep import layouts, rooms
from data_prep import objects as objects_lib
from data_prep.layouts import HEIGHT, TRAIN_DEPTH_MM, WIDTH
from data_prep.photos import PhotoBank
from data_prep.render import Renderer, as_trimesh, mask_bbox, srgb_vertex_colours
from data_prep.scene import Light

JPEG_QUALITY = 95
DEPTH_SCALE = 0.1  # mm per depth unit, as BOP's PBR renders: 0.1 mm steps, up to 6.5 m
K_LINEMOD = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
# The test camera differs slightly (focal +2 %, principal point moved): part of the domain gap.
K_TEST = np.array([[583.9, 0.0, 319.4], [0.0, 585.0, 245.3], [0.0, 0.0, 1.0]])
VISIB_MIN = bop.MIN_VISIB_FRACT  # BOP19: a target instance is at least 10 % visible
SPLITS = ("train_pbr", "test", "test_lmo")


class SynthError(ValueError):
    """A generator request that cannot be served: one line naming the setting and what was expected."""


@dataclass(frozen=True)
class SceneJob:
    """One scene to render: everything a worker needs, plain values only."""

    root: str
    split: str
    scene_id: int
    n_images: int
    seed: int
    pose_distribution: str
    objects_per_image: tuple[int, int]
    obj_ids: tuple[int, ...]
    instances_per_object: int = 1
    scene_recipe: str = "plane"  # training scenes: "plane" (generator version 1) or a rooms.RECIPES name
    backgrounds: str | None = None  # photo bank folder of the room recipes (None: the default bank)
    distractor_models: tuple[str, ...] = ()  # .ply files of other objects, shown unannotated in rooms

    @property
    def room(self) -> rooms.RoomRecipe | None:
        """The room recipe of this scene's images, None where the plane recipe draws them."""
        if self.split != "train_pbr" or self.pose_distribution != "upright":
            return None
        return rooms.RECIPES.get(self.scene_recipe)


# ----------------------------------------------------------------------------- one scene


def _sensor(rng, rgb: np.ndarray, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Test-camera effects: colour gain, blur, noise on rgb; noise on depth."""
    img = rgb.astype(np.float32) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(rng.uniform(0.6, 1.2)))
    img = img + rng.normal(0, rng.uniform(2.0, 6.0), img.shape).astype(np.float32)
    noisy_depth = np.where(depth_mm > 0, depth_mm + rng.normal(0, 1.5, depth_mm.shape), 0.0)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), noisy_depth.astype(np.float32)


def _image_layout(rng, job: SceneJob, geo: dict, K: np.ndarray, scenery=None) -> layouts.Layout:
    """One image's layout; test images hold all their objects (redrawn, up to 20 times, until none
    falls out of view), training images keep the objects that landed in view."""
    for _ in range(20):
        layout, wanted = _draw_layout(rng, job, geo, K, scenery)
        if job.split == "train_pbr" or len(layout.objects) == wanted:
            return layout
    raise SynthError(f"{job.split} scene {job.scene_id}: could not fit {wanted} objects in view in 20 tries")


def _draw_layout(rng, job: SceneJob, geo: dict, K: np.ndarray, scenery=None) -> tuple[layouts.Layout, int]:
    ids = np.array(job.obj_ids)
    if job.split == "train_pbr":
        lo, hi = job.objects_per_image
        n = int(rng.integers(min(lo, len(ids)), min(hi, len(ids)) + 1))
        chosen = [int(i) for i in rng.choice(ids, n, replace=False) for _ in range(job.instances_per_object)]
        n = len(chosen)
        if job.room is not None:
            bank, pool = scenery if scenery is not None else (None, [])
            return rooms.room_layout(rng, geo, chosen, K, bank=bank if job.room.photos else None, pool=pool), n
        n_distractors = int(rng.integers(0, 5))
        if job.pose_distribution == "uniform":
            return layouts.uniform_layout(
                rng, geo, chosen, K, distance=TRAIN_DEPTH_MM, n_distractors=n_distractors, margin_px=20
            ), n
        return layouts.upright_layout(
            rng,
            geo,
            chosen,
            K,
            distance=TRAIN_DEPTH_MM,
            elevation_deg=(0, 89),
            n_distractors=n_distractors,
            spread_factor=0.15,
            gap_mm=2.0,
            occluders_in_front=rng.random() < 0.6,
            distractors_behind=False,
            margin_px=20,
        ), n
    if job.split == "test":  # LineMod-like: the target (obj_id = scene_id) alone near the centre
        if job.pose_distribution == "uniform":
            return layouts.uniform_layout(
                rng, geo, [job.scene_id], K, distance=(500, 1200), n_distractors=int(rng.integers(1, 4)), margin_px=120
            ), 1
        return layouts.upright_layout(
            rng,
            geo,
            [job.scene_id],
            K,
            distance=(500, 1200),
            elevation_deg=(5, 85),
            n_distractors=int(rng.integers(2, 6)),
            spread_factor=0.05,
            gap_mm=0.0,
            occluders_in_front=False,
            distractors_behind=True,
            margin_px=100,
        ), 1
    # LM-O-like: every object, a tight cluster, occluders in front
    chosen = [int(i) for i in rng.permutation(ids)]
    if job.pose_distribution == "uniform":
        return layouts.uniform_layout(rng, geo, chosen, K, distance=(600, 1100), n_distractors=6, margin_px=40), len(
            chosen
        )
    return layouts.upright_layout(
        rng,
        geo,
        chosen,
        K,
        distance=(750, 1150),
        elevation_deg=(10, 45),
        n_distractors=int(rng.integers(5, 9)),
        spread_factor=0.1,
        gap_mm=0.0,
        occluders_in_front=True,
        distractors_behind=False,
        margin_px=30,
    ), len(chosen)


def _write_png(path: Path, array: np.ndarray) -> None:
    if not cv2.imwrite(str(path), array):
        raise OSError(f"{path}: cannot write image")


def render_scene_job(job: SceneJob, renderer=None) -> dict:
    """Render and write one scene (atomically: temporary folder, then rename); return its counts.

    A finished scene (its folder exists) is skipped. Counts: {"split", "scene_id", "images",
    "instances": {obj_id: n}, "visible": {obj_id: n with visib_fract >= 0.1}, "skipped"}.
    """
    split_dir = Path(job.root) / job.split
    final = split_dir / f"{job.scene_id:06d}"
    if final.is_dir():
        return _scene_counts(job, final, skipped=True)
    if renderer is None:
        renderer = worker_renderer(Path(job.root) / "models")
    # OpenCV's threaded filters may split rows differently from run to run, and float sums in
    # another order can flip a rounded pixel: one thread keeps the images bit-identical.
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _render_scene(job, renderer, split_dir, final)
    finally:
        cv2.setNumThreads(cv_threads)


def _render_scene(job: SceneJob, renderer, split_dir: Path, final: Path) -> dict:
    for stale in split_dir.glob(f".tmp_{job.scene_id:06d}_*"):
        shutil.rmtree(stale)
    tmp = split_dir / f".tmp_{job.scene_id:06d}_{os.getpid()}"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (tmp / sub).mkdir(parents=True)

    split_index = SPLITS.index(job.split)
    rng = np.random.default_rng(np.random.SeedSequence([job.seed, split_index, job.scene_id]))
    geo = {o: layouts.ObjectGeometry(renderer.vertices(o)) for o in job.obj_ids}
    K = K_LINEMOD if job.split == "train_pbr" else K_TEST
    room = job.room
    scenery = _job_scenery(job) if room is not None else None
    cameras, gts, infos = {}, {}, {}
    for im_id in range(job.n_images):
        layout = _image_layout(rng, job, geo, K, scenery)
        if room is not None:
            rgb, depth, quality, rendered = render_room_image(rng, renderer, layout, K, WIDTH, HEIGHT, room, scenery[0])
        else:
            rgb, depth, rendered = _render_plane_image(rng, renderer, layout, K, job.split)
            quality = JPEG_QUALITY
        gts[im_id], infos[im_id] = write_image(tmp, im_id, rgb, depth, quality, layout.objects, rendered)
        cameras[im_id] = bop.SceneCamera(K=K, depth_scale=DEPTH_SCALE)
    bop.write_scene_camera(tmp / "scene_camera.json", cameras)
    bop.write_scene_gt(tmp / "scene_gt.json", gts)
    bop.write_scene_gt_info(tmp / "scene_gt_info.json", infos)
    os.rename(tmp, final)
    return _scene_counts(job, final, skipped=False)


def _plane_training_lights(rng, R_w2c) -> tuple[tuple, list]:
    """(ambient, lights) of a plane-recipe training image (also the room_plain_light recipe's)."""
    ambient = tuple([float(rng.uniform(0.05, 0.35))] * 3)
    lights = layouts.plane_lights(rng, R_w2c)
    # The camera's own light, weak: keeps objects facing it from being black.
    lights.append(Light("directional", (1.0, 1.0, 1.0), float(rng.uniform(0.5, 2.0)), np.eye(4)))
    return ambient, lights


def _render_plane_image(rng, renderer, layout, K, split: str):
    """Generator version 1: plane-recipe lights, a procedural background, test-camera effects."""
    if split == "test":
        ambient = (0.35, 0.35, 0.35)
        lights = layouts.plane_lights(rng, layout.R_w2c, (1, 1), (2.0, 4.0))
    else:
        ambient, lights = _plane_training_lights(rng, layout.R_w2c)
    rendered = renderer.render_scene(
        layout.objects, K, WIDTH, HEIGHT, lights=lights, ambient=ambient, extras=layout.extras
    )
    background = layouts.random_texture(rng, HEIGHT, WIDTH)
    rgb = np.where((rendered.depth > 0)[..., None], rendered.rgb, background)
    depth = rendered.depth
    if split != "train_pbr":
        rgb, depth = _sensor(rng, rgb, depth)
    return rgb, depth, rendered


def render_room_image(rng, renderer, layout, K, width: int, height: int, room: rooms.RoomRecipe, bank):
    """(rgb, depth mm, JPEG quality, SceneRender) of a room-recipe image: its lights and materials
    (or the plane recipe's lights where room.lighting is off), photo or procedural background,
    camera effects."""
    materials = None
    if room.lighting:
        ambient, lights = rooms.room_lights(rng, layout.R_w2c)
        materials = rooms.random_materials(rng, [o for o, _, _ in layout.objects])
    else:
        ambient, lights = _plane_training_lights(rng, layout.R_w2c)
    rendered = renderer.render_scene(
        layout.objects,
        K,
        width,
        height,
        lights=lights,
        ambient=ambient,
        extras=layout.extras,
        materials=materials,
        srgb_colours=True,
    )
    background = rooms.background(rng, bank if room.photos else None, height, width)
    rgb = np.where((rendered.depth > 0)[..., None], rendered.rgb, background)
    quality = JPEG_QUALITY
    if room.camera_effects:
        rgb, quality = rooms.camera_effects(rng, rgb)
    return rgb, rendered.depth, quality, rendered


def write_image(scene_tmp: Path, im_id: int, rgb, depth_mm, quality: int, objects, rendered) -> tuple[list, list]:
    """Write one image's rgb (JPEG), depth (uint16 PNG), mask and mask_visib PNGs into a scene folder
    being filled; return its scene_gt and scene_gt_info records."""
    depth_units = np.clip(np.round(depth_mm / DEPTH_SCALE), 0, 65535).astype(np.uint16)
    if not cv2.imwrite(
        str(scene_tmp / "rgb" / f"{im_id:06d}.jpg"), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality]
    ):
        raise OSError(f"{scene_tmp}: cannot write rgb image {im_id}")
    _write_png(scene_tmp / "depth" / f"{im_id:06d}.png", depth_units)
    valid = depth_units > 0
    gts, infos = [], []
    for inst, ((obj_id, R, t), alone, visib) in enumerate(zip(objects, rendered.objects, rendered.masks_visib)):
        _write_png(scene_tmp / "mask" / f"{im_id:06d}_{inst:06d}.png", alone.mask.astype(np.uint8) * 255)
        _write_png(scene_tmp / "mask_visib" / f"{im_id:06d}_{inst:06d}.png", visib.astype(np.uint8) * 255)
        px_visib = int(visib.sum())
        gts.append(bop.GtPose(obj_id=int(obj_id), cam_R_m2c=R, cam_t_m2c=t))
        infos.append(
            bop.GtInfo(
                bbox_obj=np.array(alone.bbox_obj, np.int64),
                bbox_visib=np.array(mask_bbox(visib), np.int64),
                px_count_all=alone.px_count_all,
                px_count_visib=px_visib,
                px_count_valid=int((alone.mask & valid).sum()),
                visib_fract=px_visib / alone.px_count_all if alone.px_count_all else 0.0,
            )
        )
    return gts, infos


def _scene_counts(job: SceneJob, scene_dir: Path, skipped: bool) -> dict:
    gt = json.loads((scene_dir / "scene_gt.json").read_text())
    info = json.loads((scene_dir / "scene_gt_info.json").read_text())
    instances, visible = Counter(), Counter()
    for im in gt:
        for pose, inf in zip(gt[im], info[im]):
            instances[pose["obj_id"]] += 1
            visible[pose["obj_id"]] += inf["visib_fract"] >= VISIB_MIN
    return {
        "split": job.split,
        "scene_id": job.scene_id,
        "images": len(gt),
        "instances": dict(instances),
        "visible": dict(visible),
        "skipped": skipped,
    }


_RENDERERS: dict = {}
_SCENERY: dict = {}


def worker_scenery(
    backgrounds: str | None, distractor_models: tuple[str, ...] = (), skip_builtin: tuple[int, ...] = ()
) -> tuple[PhotoBank, list]:
    """This process's (photo bank, distractor meshes) of the room recipes, loaded once per setting.

    Distractors: the .ply files of distractor_models (other meshes of the source models folder)
    and the built-in procedural objects whose obj_id is not in skip_builtin, vertex colours read
    as sRGB like the objects'."""
    key = (backgrounds, tuple(distractor_models), tuple(skip_builtin))
    if key not in _SCENERY:
        _SCENERY.clear()
        bank = PhotoBank.default() if backgrounds is None else PhotoBank.from_dir(backgrounds)
        pool = [as_trimesh(bop.load_ply(Path(p))) for p in distractor_models]
        pool += [o.mesh for o in objects_lib.builtin_objects() if o.obj_id not in skip_builtin]
        _SCENERY[key] = (bank, [srgb_vertex_colours(m) for m in pool])
    return _SCENERY[key]


def _job_scenery(job: SceneJob) -> tuple[PhotoBank, list]:
    """A training job's scenery: built-in objects being trained on are no distractors (all six
    are, for someone else's meshes)."""
    builtin = (Path(job.root) / "models" / objects_lib.GENUS_FILE).is_file()
    return worker_scenery(job.backgrounds, job.distractor_models, job.obj_ids if builtin else ())


def worker_renderer(models_dir: Path) -> Renderer:
    """This process's Renderer for a models folder (one per worker process and folder).

    Keyed by the folder and its files' sizes and times, so a folder rewritten with other meshes
    (another dataset in the same process) gets a fresh Renderer, never stale meshes.
    """
    files = sorted(Path(models_dir).glob("obj_*.ply"))
    key = (str(Path(models_dir).resolve()), tuple((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in files))
    if key not in _RENDERERS:
        _RENDERERS.clear()  # the previous dataset's meshes are not needed any more
        _RENDERERS[key] = Renderer.from_models_dir(models_dir)
    return _RENDERERS[key]
