"""Scene layouts of the synthetic generator: where objects, distractors, lights and the camera go.

Pure NumPy (and trimesh for the distractor meshes): no GL context, so layouts are tested without
EGL. Poses are BOP's (OpenCV camera frame, mm). "upright" (the "plane" recipe, generator version
1): objects standing on one support plane, camera above; "uniform": uniform SO(3) rotations
floating in front of the camera. The "room" recipe builds on these in data_prep.rooms.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from data_prep.scene import Extra, Light

WIDTH, HEIGHT = 640, 480
TRAIN_DEPTH_MM = (400.0, 1500.0)  # camera distance of the training objects (their t_z)


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3): a normalised Gaussian quaternion."""
    w, x, y, z = (q := rng.normal(size=4)) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def look_at(cam_pos_w: np.ndarray, target_w: np.ndarray, roll: float) -> np.ndarray:
    """4x4 world-to-camera (OpenCV axes) for a camera at cam_pos_w looking at target_w, world z up."""
    z = target_w - cam_pos_w
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = rot_z(roll) @ np.stack([x, y, z])  # roll turns the camera about its optical axis
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ cam_pos_w
    return T


def direction_pose(direction_c: np.ndarray) -> np.ndarray:
    """4x4 whose +z axis is direction_c (a directional light shining that way)."""
    z = direction_c / np.linalg.norm(direction_c)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return T


def project(K: np.ndarray, p_c: np.ndarray) -> np.ndarray:
    return (K[:2, :2] @ (p_c[:2] / p_c[2])) + K[:2, 2]


def value_noise(rng: np.random.Generator, height: int, width: int, octaves: int = 4) -> np.ndarray:
    """Smooth multi-octave noise in [0, 1], HxW float32."""
    out = np.zeros((height, width), np.float32)
    total = 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells + 1, cells + 1)).astype(np.float32)
        out += cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC) / 2**o
        total += 1.0 / 2**o
    return np.clip(out / total, 0.0, 1.0)


def random_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random procedural image (noise, gradient, stripes, checker, clutter), uint8 HxWx3."""
    kind = rng.integers(5)
    c0, c1 = rng.uniform(0, 255, size=(2, 3)).astype(np.float32)
    if kind == 0:  # coloured noise
        t = value_noise(rng, height, width)[..., None]
    elif kind == 1:  # linear gradient
        a = rng.uniform(0, 2 * np.pi)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        t = np.cos(a) * xx / width + np.sin(a) * yy / height
        t = ((t - t.min()) / (np.ptp(t) + 1e-6))[..., None]
    elif kind == 2:  # stripes
        a = rng.uniform(0, np.pi)
        period = rng.uniform(8, 60)
        yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
        t = (0.5 + 0.5 * np.sin((np.cos(a) * xx + np.sin(a) * yy) * 2 * np.pi / period))[..., None]
    elif kind == 3:  # checker
        cell = int(rng.integers(10, 60))
        yy, xx = np.mgrid[0:height, 0:width]
        t = (((yy // cell) + (xx // cell)) % 2).astype(np.float32)[..., None]
    else:  # clutter of rectangles and circles over noise
        t = value_noise(rng, height, width)[..., None]
    img = c0 * (1 - t) + c1 * t
    if kind == 4:
        img = np.ascontiguousarray(img)
        for _ in range(int(rng.integers(8, 25))):
            colour = tuple(float(c) for c in rng.uniform(0, 255, 3))
            x, y = int(rng.integers(width)), int(rng.integers(height))
            if rng.random() < 0.5:
                w, h = int(rng.integers(10, width // 3)), int(rng.integers(10, height // 3))
                cv2.rectangle(img, (x, y), (x + w, y + h), colour, -1)
            else:
                cv2.circle(img, (x, y), int(rng.integers(5, height // 6)), colour, -1)
    # Fine grain so no background is perfectly flat.
    img = img + rng.normal(0, 4, size=(height, width, 1)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def random_primitive(rng: np.random.Generator):
    """A random primitive (box, sphere, cylinder, cone, capsule, torus), 25-130 mm, centred, uncoloured."""
    import trimesh

    size = rng.uniform(25, 130)
    kind = rng.integers(6)
    if kind == 0:
        mesh = trimesh.creation.box(extents=size * rng.uniform(0.3, 1.0, 3))
    elif kind == 1:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=size / 2)
    elif kind == 2:
        mesh = trimesh.creation.cylinder(radius=size * rng.uniform(0.15, 0.5), height=size, sections=24)
    elif kind == 3:
        mesh = trimesh.creation.cone(radius=size * rng.uniform(0.2, 0.5), height=size, sections=24)
    elif kind == 4:
        mesh = trimesh.creation.capsule(height=size * 0.6, radius=size * rng.uniform(0.1, 0.3))
    else:
        mesh = trimesh.creation.torus(size * 0.35, size * rng.uniform(0.05, 0.15), 24, 12)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def coloured_primitive(rng: np.random.Generator):
    """A random primitive with one random colour, a little varied per vertex."""
    mesh = random_primitive(rng)
    base = rng.uniform(0, 255, 3)
    colours = np.clip(base + rng.normal(0, 20, (len(mesh.vertices), 3)), 0, 255).astype(np.uint8)
    mesh.visual.vertex_colors = np.concatenate([colours, np.full((len(colours), 1), 255, np.uint8)], axis=1)
    return mesh


def support_plane(rng: np.random.Generator, half_size_mm: float):
    """A textured square in the world z = 0 plane, facing +z."""
    import trimesh
    from PIL import Image

    h = half_size_mm
    vertices = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    image = Image.fromarray(random_texture(rng, 256, 256))
    visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    return trimesh.Trimesh(vertices, faces, visual=visual, process=False)


def plane_lights(rng: np.random.Generator, R_w2c: np.ndarray | None, n_range=(1, 3), intensity=(1.5, 6.0)):
    """Random directional lights from above the support (or from the camera side when floating)."""
    lights = []
    for _ in range(int(rng.integers(n_range[0], n_range[1] + 1))):
        if R_w2c is not None:
            elev, azim = rng.uniform(np.deg2rad(20), np.deg2rad(90)), rng.uniform(0, 2 * np.pi)
            towards_w = -np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
            direction_c = R_w2c @ towards_w
        else:
            direction_c = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), 1.0])
        colour = tuple(float(c) for c in rng.uniform(0.7, 1.0, 3))
        lights.append(Light("directional", colour, float(rng.uniform(*intensity)), direction_pose(direction_c)))
    return lights


@dataclass(frozen=True)
class Layout:
    """Posed objects and extras of one image, all in the camera frame."""

    objects: list  # [(obj_id, cam_R_m2c, cam_t_m2c)]
    extras: list  # [render.Extra]
    R_w2c: np.ndarray | None  # world-to-camera rotation (upright scenes), for the lights


class ObjectGeometry:
    """Per-object numbers the layouts need (mm): footprint radius, base height, bounding radius."""

    def __init__(self, vertices_Nx3: np.ndarray):
        self.radius_xy = float(np.linalg.norm(vertices_Nx3[:, :2], axis=1).max())
        self.min_z = float(vertices_Nx3[:, 2].min())
        self.radius = float(np.linalg.norm(vertices_Nx3, axis=1).max())


def scatter(rng, radii: Sequence[float], spread: float, gap: float) -> list:
    """Non-overlapping disc centres (mm) for discs of these radii, packed around the origin.

    Each disc tries 30 spots within `spread`; where none is free the square grows by 20 %, so
    every disc gets a spot and small spreads give tight, mutually occluding clusters."""
    placed: list = []
    for r in radii:
        s = spread
        while True:
            spots = rng.uniform(-s, s, (30, 2))
            free = [p for p in spots if all(np.linalg.norm(p - q) >= r + rq + gap for q, rq in placed)]
            if free:
                placed.append((free[0], r))
                break
            s *= 1.2
    return [p for p, _ in placed]


def in_view(K: np.ndarray, p_c: np.ndarray, margin_px: float, depth_mm) -> bool:
    """The centre projects inside the image (margin kept) and its depth t_z lies in depth_mm."""
    if not depth_mm[0] <= p_c[2] <= depth_mm[1]:
        return False
    u, v = project(K, p_c)
    return margin_px <= u <= WIDTH - margin_px and margin_px <= v <= HEIGHT - margin_px


def upright_layout(
    rng,
    geo: dict,
    obj_ids,
    K,
    *,
    distance,
    elevation_deg,
    n_distractors,
    spread_factor,
    gap_mm,
    occluders_in_front: bool,
    distractors_behind: bool,
    margin_px,
    object_depth=TRAIN_DEPTH_MM,
) -> Layout:
    """Objects standing on a support plane (model z up), seen by a look-at camera `distance` mm
    from the cluster's centre; objects out of view or with t_z outside object_depth are left out."""
    d = rng.uniform(*distance)
    spread = spread_factor * d * HEIGHT / (2 * K[1, 1])
    radii = [geo[o].radius_xy for o in obj_ids]
    spots = scatter(rng, radii, spread, gap_mm)
    yaws = rng.uniform(0, 2 * np.pi, len(obj_ids))
    if rng.random() < 0.07:  # a few views from below the support, as in LineMod
        elev = np.deg2rad(rng.uniform(-15, 0))
    else:  # u^1.3: somewhat more low views, where objects hide each other
        lo, hi = elevation_deg
        elev = np.deg2rad(lo + (hi - lo) * rng.random() ** 1.3)
    azim = rng.uniform(0, 2 * np.pi)
    roll = np.deg2rad(np.clip(rng.normal(0, 4), -12, 12))
    target = np.array([*rng.normal(0, 0.1 * spread, 2), rng.uniform(0, 60)])
    view = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    T_w2c = look_at(target + d * view, target, roll)

    objects = []
    for obj_id, spot, yaw in zip(obj_ids, spots, yaws):
        T_m2w = np.eye(4)
        T_m2w[:3, :3] = rot_z(yaw)
        T_m2w[:3, 3] = [spot[0], spot[1], -geo[obj_id].min_z + 0.5]
        T_m2c = T_w2c @ T_m2w
        centre_c = T_m2c[:3, 3]
        if in_view(K, centre_c, margin_px, object_depth):
            objects.append((obj_id, T_m2c[:3, :3].copy(), T_m2c[:3, 3].copy()))

    extras = [Extra(support_plane(rng, 1200.0), T_w2c)]

    def make():
        return coloured_primitive(rng)

    for mesh, pose_w in place_distractors(
        rng, [make] * n_distractors, spots, radii, view, in_front=occluders_in_front, behind=distractors_behind
    ):
        extras.append(Extra(mesh, T_w2c @ pose_w))
    return Layout(objects, extras, T_w2c[:3, :3])


def uniform_layout(rng, geo: dict, obj_ids, K, *, distance, n_distractors, margin_px) -> Layout:
    """Uniform SO(3) rotations floating in the view, no support; bounding spheres kept apart."""

    def sample_position(radius):
        z = rng.uniform(*distance)
        u = rng.uniform(margin_px, WIDTH - margin_px)
        v = rng.uniform(margin_px, HEIGHT - margin_px)
        return np.array([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])

    placed: list = []
    objects = []
    for obj_id in obj_ids:
        r = geo[obj_id].radius
        for _ in range(100):
            p = sample_position(r)
            if all(np.linalg.norm(p - q) >= r + rq for q, rq in placed):
                placed.append((p, r))
                objects.append((obj_id, random_rotation(rng), p))
                break
    extras = []
    for _ in range(n_distractors):
        mesh = coloured_primitive(rng)
        r = float(np.linalg.norm(mesh.vertices, axis=1).max())
        p = sample_position(r)
        if all(np.linalg.norm(p - q) >= r + rq for q, rq in placed):
            placed.append((p, r))
            T = np.eye(4)
            T[:3, :3] = random_rotation(rng)
            T[:3, 3] = p
            extras.append(Extra(mesh, T))
    return Layout(objects, extras, None)


def place_distractors(
    rng, makers: Sequence[Callable], spots, radii, view: np.ndarray, *, in_front: bool, behind: bool = False
) -> list:
    """[(mesh, 4x4 model-to-world)] of distractors standing on the floor (z = 0), never inside an
    object or each other: in front of the cluster (towards the camera: they occlude), behind it
    (clutter that hides nothing), or around. Each maker builds one mesh; a distractor that finds
    no free spot in 10 tries is left out."""
    towards_cam = view[:2] / (np.linalg.norm(view[:2]) + 1e-9)
    side = np.array([-towards_cam[1], towards_cam[0]])
    cluster = max(np.linalg.norm(p) + r for p, r in zip(spots, radii)) if spots else 0.0
    footprints = [(p, r) for p, r in zip(spots, radii)]
    placed = []
    for make in makers:
        mesh = make()
        r = float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max())
        for _try in range(10):
            if in_front:
                along, across = rng.uniform(0.3 * cluster, cluster + 150.0), rng.uniform(-cluster, cluster)
            elif behind:
                along, across = -rng.uniform(cluster + r + 20.0, cluster + r + 300.0), rng.uniform(-cluster, cluster)
            else:
                along, across = rng.uniform(-cluster - 200.0, cluster + 200.0, 2)
            p = along * towards_cam + across * side
            if all(np.linalg.norm(p - q) >= r + rq + 2.0 for q, rq in footprints):
                break
        else:
            continue
        footprints.append((p, r))
        T = np.eye(4)
        T[:3, :3] = rot_z(rng.uniform(0, 2 * np.pi))
        T[:3, 3] = [p[0], p[1], -mesh.bounds[0, 2] + 0.5]
        placed.append((mesh, T))
    return placed
