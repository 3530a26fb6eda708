"""A synthetic video: N frames along a smooth camera path through one room-recipe scene.

`generate_sequence(OUT, frames=N)` writes a BOP dataset root whose `test` split holds one scene
(SCENE_ID) of N frames, im_id = frame index:

    camera.json, models/, models_eval/   as data_prep.synth writes them
    test/000001/                         rgb/ (jpg), depth/, mask/, mask_visib/, scene_gt.json,
                                         scene_gt_info.json, scene_camera.json (K per frame)
    test_targets_bop19.json              the instances >= 10 % visible, so `cvml evaluate`
                                         scores a `cvml track` poses.csv of the frames
    gt_detections.json                   the ground-truth boxes (bbox_visib) as BOP detections
    sequence_config.json                 the settings; a re-run must use the same

The scene is the room recipe's (data_prep.rooms: photo-textured floor and walls, its lights,
materials and distractors), fixed in the world for the whole sequence: the objects stand apart
on the floor, distractors stand around them, and posts stand between the camera's
path and the objects, so that the objects pass behind them and come out again as the camera
moves. The camera orbits the objects at PATH's speeds (per frame, so a longer sequence travels
further at the same speed), its distance, elevation and aim swaying slowly (the objects move
across the image and change scale). Lights stay fixed in the world (a weak one rides on the
camera); the camera effects (exposure, white balance, defocus, JPEG quality) are drawn once,
the sensor noise anew in every frame.

Everything is drawn from SeedSequence([seed, SEQUENCE_SPLIT_INDEX, ...]): the world from one
stream (every worker draws the same world), each frame's noise from its own, so a frame is the
same whoever renders it. The scene is rendered into a temporary folder (frames split between
workers) and renamed when complete; a finished scene is left as it is.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop, bop_results
from cvmljax.core import atomic
from data_prep import layouts, rooms, scene_job, synth
from data_prep import objects as objects_lib
from data_prep.photos import PhotoBank
from data_prep.scene import Extra

SEQUENCE_VERSION = 1
SEQUENCE_SPLIT_INDEX = 8  # seeds sequences apart from synth's splits (0, 1, 2) and the twin's (7)
SPLIT = "test"
SCENE_ID = 1
TARGETS_FILE = "test_targets_bop19.json"
DETECTIONS_FILE = "gt_detections.json"
DEFAULT_OBJECTS = ("figure", "mug")  # the demo's objects
OCCLUDER_FIRST, OCCLUDER_EVERY = 30, 60  # the frames at which the camera passes behind a post


@dataclass(frozen=True)
class CameraPath:
    """The camera's smooth path around the objects; speeds per frame (a 30 fps video: 1.2 deg per
    frame is 36 deg/s), periods in frames."""

    azimuth_deg_per_frame: float = 1.2
    distance_mm: tuple[float, float] = (650.0, 900.0)  # mean distance to the aim point, drawn once
    distance_sway: float = 0.18  # relative amplitude of the distance's sway
    distance_period: float = 110.0
    elevation_deg: tuple[float, float] = (22.0, 38.0)  # mean elevation, drawn once
    elevation_sway_deg: float = 8.0
    elevation_period: float = 90.0
    aim_sway_mm: float = 110.0  # the aim point circles the objects' centre this far (they move in the image)
    aim_period: float = 80.0
    roll_deg: float = 5.0
    roll_period: float = 140.0


PATH = CameraPath()


@dataclass(frozen=True)
class SequenceJob:
    """Frames [start, stop) of a sequence, rendered into the scene's temporary folder (plain values)."""

    root: str
    tmp_scene: str
    start: int
    stop: int
    frames: int
    seed: int
    obj_ids: tuple[int, ...]
    backgrounds: str | None
    distractor_models: tuple[str, ...]
    builtin: bool
    width: int
    height: int


@dataclass(frozen=True)
class _World:
    """What stays fixed for a whole sequence, drawn from the world stream."""

    objects_w: list  # [(obj_id, 4x4 model-to-world)]
    extras_w: list  # [(trimesh, 4x4 model-to-world)]
    centre_w: np.ndarray  # the objects' centre on the floor (3,) mm
    phases: np.ndarray  # (6,) phases of the path's sways, rad
    azimuth0: float  # rad
    distance: float  # mm
    elevation: float  # rad
    light_seed: int
    materials: dict
    gain: np.ndarray  # (3,) exposure times white balance
    blur_sigma: float  # 0: no defocus
    noise_sigma: float
    quality: int
    background: np.ndarray  # where nothing is drawn (above the walls)


def camera_K(width: int, height: int) -> np.ndarray:
    """The test camera of data_prep.synth (K_TEST, 640 x 480), scaled to width x height."""
    K = scene_job.K_TEST.copy()
    K[0] *= width / layouts.WIDTH
    K[1] *= height / layouts.HEIGHT
    K[2] = [0.0, 0.0, 1.0]
    return K


def camera_pose(world: _World, frame: int, path: CameraPath = PATH) -> np.ndarray:
    """4x4 world-to-camera of a frame on the path."""
    p = world.phases
    azimuth = world.azimuth0 + np.deg2rad(path.azimuth_deg_per_frame) * frame
    elevation = world.elevation + np.deg2rad(path.elevation_sway_deg) * np.sin(
        2 * np.pi * frame / path.elevation_period + p[0]
    )
    distance = world.distance * (1.0 + path.distance_sway * np.sin(2 * np.pi * frame / path.distance_period + p[1]))
    aim = world.centre_w + np.array(
        [
            path.aim_sway_mm * np.sin(2 * np.pi * frame / path.aim_period + p[2]),
            path.aim_sway_mm * np.sin(2 * np.pi * frame / (1.3 * path.aim_period) + p[3]),
            40.0 + 20.0 * np.sin(2 * np.pi * frame / path.aim_period + p[4]),
        ]
    )
    roll = np.deg2rad(path.roll_deg) * np.sin(2 * np.pi * frame / path.roll_period + p[5])
    view = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return layouts.look_at(aim + distance * view, aim, roll)


def _occluder(rng, height_mm: float):
    """A post (a box or a cylinder, 40-60 mm thick) of one random colour."""
    import trimesh

    thick = float(rng.uniform(40.0, 60.0))
    if rng.random() < 0.5:
        mesh = trimesh.creation.box(extents=[thick, thick * rng.uniform(0.6, 1.0), height_mm])
    else:
        mesh = trimesh.creation.cylinder(radius=thick / 2, height=height_mm, sections=24)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    base = rng.uniform(30, 230, 3)
    colours = np.clip(base + rng.normal(0, 12, (len(mesh.vertices), 3)), 0, 255).astype(np.uint8)
    mesh.visual.vertex_colors = np.concatenate([colours, np.full((len(colours), 1), 255, np.uint8)], axis=1)
    return mesh


def _standing(mesh, x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = layouts.rot_z(yaw)
    T[:3, 3] = [x, y, -float(mesh.bounds[0, 2]) + 0.5]
    return T


def plan_world(
    rng,
    geo: dict,
    obj_ids,
    frames: int,
    bank: PhotoBank | None,
    pool: list,
    size: tuple[int, int] = (layouts.WIDTH, layouts.HEIGHT),
    path: CameraPath = PATH,
) -> _World:
    """The sequence's world: objects apart on the floor, the room, distractors around, OCCLUDERS
    posts where the camera's line of sight to the objects crosses them, lights, materials, effects."""
    radii = [geo[o].radius_xy for o in obj_ids]
    spots = layouts.scatter(rng, radii, 90.0, gap=40.0)
    yaws = rng.uniform(0, 2 * np.pi, len(obj_ids))
    objects_w = []
    for obj_id, spot, yaw in zip(obj_ids, spots, yaws):
        T = np.eye(4)
        T[:3, :3] = layouts.rot_z(yaw)
        T[:3, 3] = [spot[0], spot[1], -geo[obj_id].min_z + 0.5]
        objects_w.append((int(obj_id), T))
    centre = np.array([*np.mean(spots, axis=0), 0.0])
    azimuth0 = float(rng.uniform(0, 2 * np.pi))
    distance = float(rng.uniform(*path.distance_mm))
    elevation = float(np.deg2rad(rng.uniform(*path.elevation_deg)))
    phases = rng.uniform(0, 2 * np.pi, 6)
    extras_w = [(mesh, np.eye(4)) for mesh in rooms.room_meshes(rng, bank)]
    # Posts where the camera passes at frames OCCLUDER_FIRST, + OCCLUDER_EVERY, ...: at a third of
    # the way to the camera, as tall as the line of sight there, they hide the objects one after
    # the other for ~20 frames each (sequences shorter than ~15 frames see none pass).
    for frame in range(OCCLUDER_FIRST, frames + OCCLUDER_EVERY // 2, OCCLUDER_EVERY):
        a = azimuth0 + np.deg2rad(path.azimuth_deg_per_frame) * frame + rng.normal(0, 0.05)
        r = float(rng.uniform(0.3, 0.4)) * distance * np.cos(elevation)
        sight = 60.0 + r * np.tan(elevation)  # height of the line of sight above the floor there
        mesh = _occluder(rng, float(rng.uniform(0.9, 1.3)) * sight)
        x, y = centre[:2] + r * np.array([np.cos(a), np.sin(a)])
        extras_w.append((mesh, _standing(mesh, x, y, float(rng.uniform(0, 2 * np.pi)))))
    sweep = np.deg2rad(path.azimuth_deg_per_frame) * max(frames - 1, 1)
    view = np.array([np.cos(azimuth0 + sweep / 2), np.sin(azimuth0 + sweep / 2), 0.0])
    makers = [lambda: rooms.distractor(rng, bank, pool)] * int(rng.integers(3, 7))
    shifted = [np.asarray(s) - centre[:2] for s in spots]
    for mesh, pose_w in layouts.place_distractors(rng, makers, shifted, radii, view, in_front=False, behind=True):
        pose_w = pose_w.copy()
        pose_w[:2, 3] += centre[:2]
        extras_w.append((mesh, pose_w))
    materials = rooms.random_materials(rng, obj_ids)
    gain = (rng.uniform(0.85, 1.15) * rng.uniform(0.92, 1.08, 3)).astype(np.float32)
    blur = float(rng.uniform(0.4, 1.0)) if rng.random() < 0.5 else 0.0
    return _World(
        objects_w=objects_w,
        extras_w=extras_w,
        centre_w=centre,
        phases=phases,
        azimuth0=azimuth0,
        distance=distance,
        elevation=elevation,
        light_seed=int(rng.integers(2**31)),
        materials=materials,
        gain=gain,
        blur_sigma=blur,
        noise_sigma=float(rng.uniform(1.0, 4.0)),
        quality=int(rng.integers(85, 96)),
        background=rooms.background(rng, bank, size[1], size[0]),
    )


def _effects(world: _World, rng, rgb: np.ndarray) -> np.ndarray:
    """rooms.camera_effects' model with the camera's settings fixed for the sequence and fresh
    sensor noise per frame (an exposure redrawn every frame would flicker)."""
    img = rgb.astype(np.float32) * world.gain
    if world.blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=world.blur_sigma)
    noise = rng.normal(0, 1, img.shape).astype(np.float32) * np.float32(world.noise_sigma)
    img += noise * np.sqrt(np.clip(img, 0, 255) / 128.0 + 0.25)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _job_world(job: SequenceJob, renderer) -> _World:
    bank, pool = scene_job.worker_scenery(job.backgrounds, job.distractor_models, job.obj_ids if job.builtin else ())
    geo = {o: layouts.ObjectGeometry(renderer.vertices(o)) for o in job.obj_ids}
    rng = np.random.default_rng(np.random.SeedSequence([job.seed, SEQUENCE_SPLIT_INDEX, 0]))
    return plan_world(rng, geo, list(job.obj_ids), job.frames, bank, pool, (job.width, job.height))


def render_frames(job: SequenceJob) -> dict:
    """Render frames [start, stop) into job.tmp_scene; returns {"gt": {im_id: [GtPose]},
    "info": {im_id: [GtInfo]}} of those frames."""
    renderer = scene_job.worker_renderer(Path(job.root) / "models")
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # bit-identical images, as synth
    try:
        world = _job_world(job, renderer)
        K = camera_K(job.width, job.height)
        gts, infos = {}, {}
        for frame in range(job.start, job.stop):
            T_w2c = camera_pose(world, frame)
            objects = [(o, (T_w2c @ T)[:3, :3].copy(), (T_w2c @ T)[:3, 3].copy()) for o, T in world.objects_w]
            extras = [Extra(mesh, T_w2c @ pose_w) for mesh, pose_w in world.extras_w]
            ambient, lights = rooms.room_lights(np.random.default_rng(world.light_seed), T_w2c[:3, :3])
            rendered = renderer.render_scene(
                objects,
                K,
                job.width,
                job.height,
                lights=lights,
                ambient=ambient,
                extras=extras,
                materials=world.materials,
                srgb_colours=True,
            )
            rgb = np.where((rendered.depth > 0)[..., None], rendered.rgb, world.background)
            rng = np.random.default_rng(np.random.SeedSequence([job.seed, SEQUENCE_SPLIT_INDEX, 1, frame]))
            rgb = _effects(world, rng, rgb)
            gts[frame], infos[frame] = scene_job.write_image(
                Path(job.tmp_scene), frame, rgb, rendered.depth, world.quality, objects, rendered
            )
        return {"gt": gts, "info": infos}
    finally:
        cv2.setNumThreads(cv_threads)


def _resolve(objects: Sequence[str] | None, models_dir) -> tuple[list | None, tuple[int, ...], tuple[str, ...]]:
    """(built-in ProceduralObjects or None, obj_ids, distractor .ply files) of the request."""
    if objects is not None:
        objects = [part for item in objects for part in str(item).split(",") if part]
    if models_dir is None:
        built = objects_lib.builtin_objects(objects or DEFAULT_OBJECTS)
        return built, tuple(o.obj_id for o in built), ()
    info_path = Path(models_dir) / "models_info.json"
    if not info_path.is_file():
        raise scene_job.SynthError(f"--models {models_dir}: no models_info.json there; expected a BOP models folder")
    available = sorted(bop.load_models_info(info_path))
    try:
        wanted = available if objects is None else sorted({int(o) for o in objects})
    except ValueError:
        raise scene_job.SynthError(
            f"--objects {list(objects)}: with --models expected obj_ids among {available}"
        ) from None
    missing = sorted(set(wanted) - set(available))
    if missing:
        raise scene_job.SynthError(f"--objects: {missing} not in {info_path} (has {available})")
    others = sorted(set(available) - set(wanted))
    return None, tuple(wanted), tuple(str((Path(models_dir) / f"obj_{o:06d}.ply").resolve()) for o in others)


def generate_sequence(
    out_root,
    frames: int,
    *,
    seed: int = 0,
    workers: int = 1,
    models_dir=None,
    objects: Sequence[str] | None = None,
    backgrounds=None,
    width: int = layouts.WIDTH,
    height: int = layouts.HEIGHT,
    progress: bool = True,
) -> dict:
    """Generate (or find finished) the sequence at out_root; returns {"root", "scene_dir",
    "frames", "obj_ids", "visible": {obj_id: frames >= 10 % visible}, "rendered", "seconds"}."""
    start = time.perf_counter()
    if not isinstance(frames, (int, np.integer)) or frames < 2:
        raise scene_job.SynthError(f"--sequence {frames}: expected a number of frames >= 2")
    if workers < 1:
        raise scene_job.SynthError(f"--workers {workers}: expected >= 1")
    if width < 64 or height < 64:
        raise scene_job.SynthError(f"sequence size {width}x{height}: expected at least 64x64 px")
    root = Path(out_root)
    built, obj_ids, distractors = _resolve(objects, models_dir)
    backgrounds = None if backgrounds is None else str(Path(backgrounds).resolve())
    PhotoBank.default() if backgrounds is None else PhotoBank.from_dir(backgrounds)  # fail early, in one line
    config = {
        "sequence_version": SEQUENCE_VERSION,
        "frames": int(frames),
        "seed": int(seed),
        "obj_ids": list(obj_ids),
        "models": "built-in" if models_dir is None else str(Path(models_dir).resolve()),
        "backgrounds": backgrounds or "default",
        "width": int(width),
        "height": int(height),
    }
    root.mkdir(parents=True, exist_ok=True)
    config_path = root / "sequence_config.json"
    if config_path.is_file() and json.loads(config_path.read_text()) != config:
        old = json.loads(config_path.read_text())
        diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
        raise scene_job.SynthError(
            f"{root}: holds a sequence made with other settings ({', '.join(diff)} differ, see "
            f"{config_path.name}); use another OUT_ROOT or delete it"
        )
    atomic.write_json(config_path, config)
    if built is not None:
        objects_lib.write_models(root, built)
    else:
        objects_lib.copy_models(models_dir, root, obj_ids)
    K = camera_K(width, height)
    camera = {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": scene_job.DEPTH_SCALE, "fx": K[0, 0], "fy": K[1, 1]}
    atomic.write_json(root / "camera.json", {**camera, "height": int(height), "width": int(width)}, layout="bop")
    final = root / SPLIT / f"{SCENE_ID:06d}"
    rendered = not final.is_dir()
    if rendered:
        job = SequenceJob(
            root=str(root),
            tmp_scene="",
            start=0,
            stop=int(frames),
            frames=int(frames),
            seed=int(seed),
            obj_ids=tuple(obj_ids),
            backgrounds=backgrounds,
            distractor_models=distractors,
            builtin=built is not None,
            width=int(width),
            height=int(height),
        )
        _render_scene(job, final, workers, progress)
    gt = bop.load_scene_gt(final / "scene_gt.json")
    info = bop.load_scene_gt_info(final / "scene_gt_info.json")
    rows = [
        (SCENE_ID, im_id, p.obj_id, 1)
        for im_id in sorted(gt)
        for p, i in zip(gt[im_id], info[im_id])
        if i.visib_fract >= scene_job.VISIB_MIN
    ]
    table = {
        k: np.array([r[j] for r in rows], np.int64) for j, k in enumerate(("scene_id", "im_id", "obj_id", "inst_count"))
    }
    bop.write_test_targets(root / TARGETS_FILE, table)
    atomic.write_json(root / DETECTIONS_FILE, bop_results.gt_detections(SCENE_ID, gt, info), layout="bop")
    visible = {int(o): int(sum(1 for r in rows if r[2] == o)) for o in obj_ids}
    return {
        "root": str(root),
        "scene_dir": str(final),
        "frames": len(gt),
        "obj_ids": list(obj_ids),
        "visible": visible,
        "rendered": rendered,
        "seconds": time.perf_counter() - start,
    }


def _render_scene(job: SequenceJob, final: Path, workers: int, progress: bool) -> None:
    """All frames of job into a temporary folder beside final, in chunks over workers; renamed when complete."""
    import dataclasses

    final.parent.mkdir(parents=True, exist_ok=True)
    for stale in final.parent.glob(f".tmp_{final.name}_*"):
        shutil.rmtree(stale)
    tmp = final.parent / f".tmp_{final.name}_{os.getpid()}"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (tmp / sub).mkdir(parents=True)
    # Contiguous runs of frames, a few per worker (the bar moves; each job draws the world anew).
    frames = job.frames
    bounds = np.linspace(0, frames, max(1, min(frames, workers * 4)) + 1).round().astype(int)
    jobs = [
        dataclasses.replace(job, tmp_scene=str(tmp), start=int(a), stop=int(b))
        for a, b in zip(bounds[:-1], bounds[1:])
        if b > a
    ]
    results = synth.run_jobs(render_frames, jobs, workers, progress, "sequence chunks")
    gts, infos = {}, {}
    for r in results:
        gts.update(r["gt"])
        infos.update(r["info"])
    K = camera_K(job.width, job.height)
    cameras = {i: bop.SceneCamera(K=K, depth_scale=scene_job.DEPTH_SCALE) for i in range(frames)}
    bop.write_scene_camera(tmp / "scene_camera.json", cameras)
    bop.write_scene_gt(tmp / "scene_gt.json", {i: gts[i] for i in range(frames)})
    bop.write_scene_gt_info(tmp / "scene_gt_info.json", {i: infos[i] for i in range(frames)})
    os.rename(tmp, final)
