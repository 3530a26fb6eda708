"""The "room" scene recipe of training images, after BlenderProc's BOP "lm upright" recipe.

What BOP's physically based LineMod training images do, within a rasteriser's means: the
requested objects stand upright at random spots and yaw on the floor of a room whose floor and
walls carry photographs from the photo bank; distractors (other meshes, photo-textured
primitives) stand around and in front of them; the camera is 400-1500 mm from a point near the
objects, at elevation 5-89 deg and in-plane rotation up to +-45 deg; an ambient term (the
recipe's emissive ceiling), one light of random colour from a random point above (a
directional light from that point: our shader draws directional lights only, 2.6x faster), a
light from the ceiling and a weak one at the camera; every object gets a random tint,
metallic and roughness; the image then gets camera effects (exposure, white balance, defocus,
sensor noise) and is saved as JPEG of quality 70-95.

Everything here is NumPy, trimesh and OpenCV: layouts, lights and effects are tested without a
GL context (tests/test_rooms.py). `data_prep.synth` renders what these functions return.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from data_prep import layouts
from data_prep.layouts import HEIGHT, TRAIN_DEPTH_MM, WIDTH, Layout
from data_prep.photos import PhotoBank
from data_prep.scene import Extra, Light, Material

ELEVATION_DEG = (5.0, 89.0)
ROLL_DEG_SIGMA, ROLL_DEG_MAX = 15.0, 45.0
ROOM_HALF_MM = (1700.0, 2600.0)  # floor half-size and wall distance: the camera (<= 1.5 m away) stays inside
WALL_HEIGHT_MM = 2500.0
JPEG_QUALITY = (70, 95)


@dataclass(frozen=True)
class RoomRecipe:
    """Which parts of the recipe are on; each can be turned off alone to measure its effect."""

    photos: bool = True  # room and distractor textures from the photo bank (else procedural)
    lighting: bool = True  # random-colour light and per-object materials (else the plane recipe's lights)
    camera_effects: bool = True  # exposure, white balance, defocus, noise, JPEG 70-95 (else clean, JPEG 95)


# The names `cvml synth --scene-recipe` takes; "plane" is generator version 1, unchanged.
RECIPES = {
    "room": RoomRecipe(),
    "room_procedural": RoomRecipe(photos=False),
    "room_plain_light": RoomRecipe(lighting=False),
    "room_no_camera_effects": RoomRecipe(camera_effects=False),
}


def _texture(rng, bank: PhotoBank | None, size: int) -> np.ndarray:
    return bank.patch(rng, size, size) if bank is not None else layouts.random_texture(rng, size, size)


def _quad(corners_4x3: np.ndarray, image: np.ndarray, repeats: tuple[float, float]):
    """A textured rectangle (corners counter-clockwise seen from its front), uv tiled `repeats` times."""
    import trimesh
    from PIL import Image

    uv = np.array([[0.0, 0.0], [repeats[0], 0.0], [repeats[0], repeats[1]], [0.0, repeats[1]]])
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    return trimesh.Trimesh(corners_4x3, np.array([[0, 1, 2], [0, 2, 3]]), visual=visual, process=False)


def room_meshes(rng, bank: PhotoBank | None) -> list:
    """Floor (z = 0, facing up) and four walls facing inwards, in world mm."""
    half = rng.uniform(*ROOM_HALF_MM)
    tile_mm = rng.uniform(400.0, 2000.0)  # one texture repeat on the floor
    floor_tex = _texture(rng, bank, 512)
    wall_tex = floor_tex if rng.random() < 0.3 else _texture(rng, bank, 512)
    h, top = half, WALL_HEIGHT_MM
    floor = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    meshes = [_quad(floor, floor_tex, (2 * h / tile_mm, 2 * h / tile_mm))]
    wall_repeat = (2 * h / rng.uniform(1000.0, 4000.0), top / rng.uniform(1000.0, 2500.0))
    for k in range(4):  # each wall seen from inside: its normal points to the room's centre
        a = k * np.pi / 2
        c, s = np.cos(a), np.sin(a)
        p0, p1 = np.array([c * h - s * h, s * h + c * h]), np.array([c * h + s * h, s * h - c * h])
        wall = np.array([[*p0, 0.0], [*p1, 0.0], [*p1, top], [*p0, top]])
        meshes.append(_quad(wall, wall_tex, wall_repeat))
    return meshes


def _textured_primitive(rng, bank: PhotoBank | None):
    """A random primitive with a photo texture (spherical uv), 25-130 mm."""
    import trimesh
    from PIL import Image

    mesh = layouts.random_primitive(rng)
    p = mesh.vertices / (np.linalg.norm(mesh.vertices, axis=1, keepdims=True) + 1e-9)
    uv = np.stack(
        [0.5 + np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi), 0.5 + np.arcsin(np.clip(p[:, 2], -1, 1)) / np.pi], 1
    )
    image = Image.fromarray(_texture(rng, bank, 128))
    return trimesh.Trimesh(
        mesh.vertices, mesh.faces, visual=trimesh.visual.TextureVisuals(uv=uv, image=image), process=False
    )


def _pool_mesh(rng, pool: list):
    """A copy of one distractor object (another model, a built-in object), scaled 0.7-1.3."""
    mesh = pool[int(rng.integers(len(pool)))].copy()
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(rng.uniform(0.7, 1.3))
    return mesh


def distractor(rng, bank: PhotoBank | None, pool: list):
    """Another object (when the pool has some), a photo-textured or a plain coloured primitive."""
    u = rng.random()
    if pool and u < 0.35:
        return _pool_mesh(rng, pool)
    if u < 0.75:
        return _textured_primitive(rng, bank)
    return layouts.coloured_primitive(rng)


def camera_pose(rng, target_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4x4 world-to-camera, unit view direction from target to camera): distance in
    TRAIN_DEPTH_MM, elevation ELEVATION_DEG, roll ~ N(0, 15 deg) within +-45 deg."""
    d = rng.uniform(*TRAIN_DEPTH_MM)
    elev = np.deg2rad(rng.uniform(*ELEVATION_DEG))
    azim = rng.uniform(0, 2 * np.pi)
    roll = np.deg2rad(np.clip(rng.normal(0, ROLL_DEG_SIGMA), -ROLL_DEG_MAX, ROLL_DEG_MAX))
    view = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    return layouts.look_at(target_w + d * view, target_w, roll), view


def _room_extras(rng, T_w2c, bank: PhotoBank | None, pool: list, spots, radii, view, *, behind: bool) -> list:
    """The room's floor and walls, then 3-9 distractors standing on the floor: behind the objects
    (the twin: they hide none of its annotated objects), else in front of them 70 % of the time."""
    extras = [Extra(mesh, T_w2c) for mesh in room_meshes(rng, bank)]
    makers = [lambda: distractor(rng, bank, pool)] * int(rng.integers(3, 10))
    in_front = not behind and rng.random() < 0.7
    for mesh, pose_w in layouts.place_distractors(rng, makers, spots, radii, view, in_front=in_front, behind=behind):
        extras.append(Extra(mesh, T_w2c @ pose_w))
    return extras


def room_layout(rng, geo: dict, obj_ids, K, *, bank: PhotoBank | None, pool: list, margin_px: float = 20) -> Layout:
    """Objects upright on the room's floor, distractors around and in front, the camera above.

    Objects whose centre leaves the view or whose depth t_z leaves TRAIN_DEPTH_MM are left out,
    as in the plane recipe."""
    radii = [geo[o].radius_xy for o in obj_ids]
    spread = rng.uniform(80.0, 250.0)  # mm: a cluster of touching objects up to a spread-out table
    spots = layouts.scatter(rng, radii, spread, gap=2.0)
    yaws = rng.uniform(0, 2 * np.pi, len(obj_ids))
    anchor = spots[int(rng.integers(len(spots)))] if spots else np.zeros(2)
    target = np.array([*(anchor + rng.normal(0, 40.0, 2)), rng.uniform(0, 60)])
    T_w2c, view = camera_pose(rng, target)

    objects = []
    for obj_id, spot, yaw in zip(obj_ids, spots, yaws):
        T_m2w = np.eye(4)
        T_m2w[:3, :3] = layouts.rot_z(yaw)
        T_m2w[:3, 3] = [spot[0], spot[1], -geo[obj_id].min_z + 0.5]
        T_m2c = T_w2c @ T_m2w
        if layouts.in_view(K, T_m2c[:3, 3], margin_px, TRAIN_DEPTH_MM):
            objects.append((obj_id, T_m2c[:3, :3].copy(), T_m2c[:3, 3].copy()))

    extras = _room_extras(rng, T_w2c, bank, pool, spots, radii, view, behind=False)
    return Layout(objects, extras, T_w2c[:3, :3])


def twin_layout(rng, geo: dict, poses, *, bank: PhotoBank | None, pool: list) -> Layout:
    """A room around objects at given camera-frame poses [(obj_id, cam_R_m2c, cam_t_m2c)] (a real
    test image's ground truth): the floor is the plane through the lowest object base, normal to
    the objects' mean model +z (BOP's LineMod objects stand upright: model z up); distractors
    stand behind the objects as seen from the camera, so they hide none of them."""
    up = np.mean([R[:, 2] for _, R, _ in poses], axis=0)
    up = up / np.linalg.norm(up)
    floor_h = min(float((t + R @ np.array([0.0, 0.0, geo[o].min_z])) @ up) for o, R, t in poses)
    centroid = np.mean([t for _, _, t in poses], axis=0)
    origin_c = centroid - (centroid @ up - floor_h) * up  # the world origin: on the floor under the objects
    x = np.array([1.0, 0.0, 0.0]) - up[0] * up
    x = x / np.linalg.norm(x)
    R_w2c = np.stack([x, np.cross(up, x), up], axis=1)  # columns: world axes in the camera frame
    T_w2c = np.eye(4)
    T_w2c[:3, :3], T_w2c[:3, 3] = R_w2c, origin_c
    spots = [(R_w2c.T @ (t - origin_c))[:2] for _, _, t in poses]
    radii = [geo[o].radius_xy for o, _, _ in poses]
    cam_w = R_w2c.T @ -origin_c
    view = cam_w / np.linalg.norm(cam_w)
    extras = _room_extras(rng, T_w2c, bank, pool, spots, radii, view, behind=True)
    objects = [(int(o), np.asarray(R, np.float64), np.asarray(t, np.float64)) for o, R, t in poses]
    return Layout(objects, extras, R_w2c)


def room_lights(rng, R_w2c: np.ndarray) -> tuple[tuple[float, float, float], list[Light]]:
    """(ambient, lights): the emissive ceiling as ambient plus a light from above, one light of
    random colour (0.5-1 per channel, as the recipe's point light) from a random point above the
    objects, and a weak light at the camera. Diffuse shading is albedo * I * cos / pi, so these
    intensities keep a lit surface near its own vertex colour, as the real LineMod objects look
    (brighter lights wash the captured colours out to white)."""
    ambient = tuple(float(a) for a in rng.uniform(0.1, 0.35) * rng.uniform(0.9, 1.1, 3))
    lights = []
    elev, azim = rng.uniform(np.deg2rad(25), np.deg2rad(90)), rng.uniform(0, 2 * np.pi)
    towards_w = -np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    colour = tuple(float(c) for c in rng.uniform(0.5, 1.0, 3))
    lights.append(Light("directional", colour, float(rng.uniform(1.0, 3.5)), layouts.direction_pose(R_w2c @ towards_w)))
    ceiling = R_w2c @ np.array([0.0, 0.0, -1.0])
    lights.append(Light("directional", (1.0, 1.0, 1.0), float(rng.uniform(0.3, 1.2)), layouts.direction_pose(ceiling)))
    lights.append(Light("directional", (1.0, 1.0, 1.0), float(rng.uniform(0.2, 0.8)), np.eye(4)))
    return ambient, lights


def random_materials(rng, obj_ids) -> dict[int, Material]:
    """Per object of an image: tint 0.85-1.15 per channel, metallic 0-0.3, roughness 0.15-0.9
    (the recipe: roughness U(0, 0.5) and specular U(0, 1) of Blender's principled shader)."""
    return {
        int(o): Material(
            tuple(float(t) for t in rng.uniform(0.85, 1.15, 3)),
            float(rng.uniform(0.0, 0.3)),
            float(rng.uniform(0.15, 0.9)),
        )
        for o in sorted(set(obj_ids))
    }


def camera_effects(rng, rgb_HxWx3: np.ndarray) -> tuple[np.ndarray, int]:
    """(rgb uint8, JPEG quality): what a real camera adds to a render, each with random strength."""
    img = rgb_HxWx3.astype(np.float32)
    img *= np.float32(rng.uniform(0.7, 1.3)) * rng.uniform(0.88, 1.12, 3).astype(np.float32)  # exposure, white balance
    if rng.random() < 0.6:  # defocus
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=float(rng.uniform(0.4, 1.4)))
    sigma = rng.uniform(1.0, 8.0)  # read noise plus shot noise that grows with the signal
    img += (
        rng.normal(0, 1, img.shape).astype(np.float32)
        * np.float32(sigma)
        * np.sqrt(np.clip(img, 0, 255) / 128.0 + 0.25)
    )
    quality = int(rng.integers(JPEG_QUALITY[0], JPEG_QUALITY[1] + 1))
    return np.clip(np.round(img), 0, 255).astype(np.uint8), quality


def background(rng, bank: PhotoBank | None, height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """What shows where nothing was drawn (rare in a room: above the walls)."""
    return bank.patch(rng, height, width) if bank is not None else layouts.random_texture(rng, height, width)
