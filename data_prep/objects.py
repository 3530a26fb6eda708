"""Built-in procedural objects for the synthetic BOP dataset, in millimetres, with vertex colours.

Six objects sized like the LineMod ones (diameters 90-250 mm), each distinguishable under
rotation unless a symmetry is declared, spanning genus 0, 1 and 2:

  1 figure  fused blobs, coloured by blob            genus 0
  2 mug     cup with a handle and a side logo        genus 1
  3 plate   slab with two holes of different size    genus 2
  4 crate   box with a knob, 180 deg symmetric about z (shape and colours)   genus 0
  5 bottle  plain-coloured solid of revolution, continuous symmetry about z  genus 0
  6 drill   grip, barrel, chuck and battery          genus 0

Every mesh is watertight (its genus follows from the Euler characteristic V - E + F = 2 - 2g),
centred on its bounding box, and stands on its lowest face with +z up (the synthetic generator
places objects upright on a support). Colours are functions of the vertex position, so they
survive the boolean operations that build the shapes. Everything here is deterministic: no
randomness at all.

`write_models(root, objects)` writes the BOP model folders of a dataset root: `models/` and
`models_eval/` (the same surfaces resampled to about one vertex per EVAL_CELL_MM cube, like
BOP's models_eval: the metrics' cost grows with the vertex count, their values hardly) with
`obj_%06d.ply` (binary PLY, vertex normals and colours, as BOP's) and `models_info.json`, plus
the side file `models/objects_genus.json` ({obj_id: {"name", "genus"}}).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from cvmljax.bopkit import bop
from cvmljax.core import atomic

MODELS_DIRS = ("models", "models_eval")
MAX_EDGE_MM = 6.0  # longest mesh edge: fine enough for the colour patterns
EVAL_CELL_MM = 5.0  # models_eval: vertices clustered on this grid (LM-O's have 2.8k-10k vertices)


class ModelsError(ValueError):
    """A models folder that cannot be used: one line naming the file and what was expected."""


@dataclass(frozen=True)
class ProceduralObject:
    """One built-in object: a watertight trimesh in mm with RGBA uint8 vertex colours."""

    obj_id: int
    name: str
    genus: int
    mesh: trimesh.Trimesh = field(repr=False)
    # BOP convention: each a flattened row-major 4x4 (translation in mm) mapping the model onto itself.
    symmetries_discrete: tuple[tuple[float, ...], ...] = ()
    # BOP convention: {"axis": [x, y, z], "offset": [x, y, z] mm}.
    symmetries_continuous: tuple[dict, ...] = ()


# ---------------------------------------------------------------- primitives (dense, for colours)


def _box(extents, centre=(0.0, 0.0, 0.0), subdivisions: int = 4) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=extents)
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    mesh.apply_translation(centre)
    return mesh


def _sphere(radius: float, centre, subdivisions: int = 4) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(centre)
    return mesh


def _cylinder(radius: float, z0: float, z1: float, sections: int = 96, transform=None) -> trimesh.Trimesh:
    """A cylinder about z from z0 to z1 (mm), optionally moved by a 4x4 transform."""
    mesh = trimesh.creation.cylinder(radius=radius, segment=[[0, 0, z0], [0, 0, z1]], sections=sections)
    if transform is not None:
        mesh.apply_transform(transform)
    return mesh


def _union(*meshes: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.union(list(meshes), engine="manifold")


def _difference(mesh: trimesh.Trimesh, *cutters: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.difference([mesh, *cutters], engine="manifold")


def _rotation(axis, angle_deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.deg2rad(angle_deg), axis)


def _finish(mesh: trimesh.Trimesh, colour_fn: Callable[[np.ndarray], np.ndarray]) -> trimesh.Trimesh:
    """Centre on the bounding box, colour the vertices, and fix a canonical vertex/face order."""
    mesh = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=True)
    # Long thin triangles (cylinder sides, boolean seams) would smear the vertex colours: split
    # every edge longer than MAX_EDGE_MM at a shared midpoint (stays watertight).
    vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, MAX_EDGE_MM)
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    # A canonical order (vertices sorted by position, faces by their vertex ids) makes the PLY
    # files byte-identical whatever order the boolean engine emitted.
    order = np.lexsort(mesh.vertices.T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[mesh.faces]
    faces = _rotate_min_first(faces)
    faces = faces[np.lexsort(faces.T[::-1])]
    vertices = mesh.vertices[order]
    rgb = np.clip(np.round(colour_fn(vertices)), 0, 255).astype(np.uint8)
    rgba = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    out = trimesh.Trimesh(vertices, faces, vertex_colors=rgba, process=False)
    if not out.is_watertight or not out.is_winding_consistent or out.volume <= 0:
        raise AssertionError("procedural mesh is not a closed, outward-oriented surface")
    return out


def _rotate_min_first(faces: np.ndarray) -> np.ndarray:
    """Cycle each triangle so its smallest vertex id comes first (keeps the winding)."""
    shift = np.argmin(faces, axis=1)
    idx = (np.arange(3)[None, :] + shift[:, None]) % 3
    return np.take_along_axis(faces, idx, axis=1)


def _mix(colours: np.ndarray, weights_VxC: np.ndarray) -> np.ndarray:
    weights = weights_VxC / weights_VxC.sum(axis=1, keepdims=True)
    return weights @ np.asarray(colours, np.float64)


# ------------------------------------------------------------------------------ the objects


def figure() -> ProceduralObject:
    """Fused blobs, like a small animal figure (ape/duck size, ~150 mm); genus 0."""
    blobs = [  # centre (mm), radius (mm), colour RGB
        ((0.0, 0.0, 0.0), 40.0, (150, 90, 50)),  # body
        ((8.0, -4.0, 56.0), 28.0, (225, 185, 90)),  # head
        ((34.0, -14.0, 64.0), 11.0, (210, 40, 40)),  # nose
        ((-30.0, 22.0, 8.0), 16.0, (90, 130, 60)),  # left arm
        ((36.0, 18.0, 12.0), 14.0, (60, 90, 170)),  # right arm
        ((-12.0, -10.0, -42.0), 15.0, (70, 50, 40)),  # foot
        ((20.0, 6.0, -40.0), 13.0, (70, 50, 40)),  # foot
    ]
    mesh = _union(*(_sphere(r, c) for c, r, _ in blobs))
    shift = mesh.bounds.mean(axis=0)
    centres = np.array([c for c, _, _ in blobs]) - shift
    radii = np.array([r for _, r, _ in blobs])
    colours = np.array([col for _, _, col in blobs], np.float64)

    def colour(v):
        # Soft nearest-blob colouring: distance to each blob surface, sharpened.
        d = np.linalg.norm(v[:, None, :] - centres[None], axis=2) - radii[None]
        return _mix(colours, np.exp(-(d - d.min(axis=1, keepdims=True)) / 2.0))

    return ProceduralObject(1, "figure", 0, _finish(mesh, colour))


def mug() -> ProceduralObject:
    """A mug (~155 mm diameter) with a handle (genus 1) and a logo patch opposite the handle."""
    radius, height, wall, floor = 40.0, 95.0, 6.0, 7.0
    body = _cylinder(radius, -height / 2, height / 2)
    # The handle: a torus in the xz plane, centred outside the wall, half of it buried in the body.
    handle = trimesh.creation.torus(26.0, 7.0, major_sections=64, minor_sections=24)
    handle.apply_transform(_rotation([1, 0, 0], 90.0))
    handle.apply_translation([radius + 8.0, 0.0, 0.0])
    cavity = _cylinder(radius - wall, -height / 2 + floor, height / 2 + 10.0)
    mesh = _difference(_union(body, handle), cavity)
    shift = mesh.bounds.mean(axis=0)

    def colour(v):
        x, y, z = (v + shift).T
        r = np.hypot(x, y)
        out = np.tile(np.array([235.0, 230.0, 215.0]), (len(v), 1))  # glaze
        out[r < radius - wall + 0.5] = (120, 70, 40)  # the inside: coffee stains
        on_handle = (r > radius + 0.5) & (x > 0)
        out[on_handle] = (200, 30, 40)
        # A logo opposite the handle: a blue band with a yellow square, on one side only.
        angle = np.arctan2(y, x)
        outer = r > radius - 0.5
        band = outer & (np.abs(z) < 14.0) & (np.abs(np.abs(angle) - np.pi) < 0.9)
        out[band] = (40, 70, 190)
        square = outer & (z > 16.0) & (z < 36.0) & (angle > 1.2) & (angle < 2.0)
        out[square] = (240, 200, 20)
        return out

    return ProceduralObject(2, "mug", 1, _finish(mesh, colour))


def plate() -> ProceduralObject:
    """A slab 180 x 110 x 22 mm with two holes of different sizes (genus 2)."""
    slab = _box((180.0, 110.0, 22.0), subdivisions=5)
    big = _cylinder(26.0, -20.0, 20.0, transform=trimesh.transformations.translation_matrix([-45.0, -5.0, 0.0]))
    small = _cylinder(15.0, -20.0, 20.0, transform=trimesh.transformations.translation_matrix([50.0, 18.0, 0.0]))
    mesh = _difference(slab, big, small)

    def colour(v):
        x, y, z = v.T
        u = (x + 90.0) / 180.0
        top = np.stack([40 + 40 * u, 90 + 140 * u, 200 - 120 * u], axis=1)  # blue -> green along x
        bottom = np.tile([230.0, 140.0, 40.0], (len(v), 1))
        side = np.tile([150.0, 150.0, 150.0], (len(v), 1))
        out = np.where((z > 10.5)[:, None], top, np.where((z < -10.5)[:, None], bottom, side))
        # A red corner mark on the top face breaks the remaining look-alike poses.
        mark = (z > 10.5) & (x > 60.0) & (y < -30.0)
        out[mark] = (210, 30, 30)
        return out

    return ProceduralObject(3, "plate", 2, _finish(mesh, colour))


def crate() -> ProceduralObject:
    """A box 120 x 80 x 70 mm with a knob on top: symmetric under 180 deg about z, coloured so too."""
    body = _box((120.0, 80.0, 70.0), subdivisions=5)
    knob = _cylinder(16.0, 30.0, 55.0, sections=64)
    rim = _box((30.0, 80.0, 12.0), centre=(0.0, 0.0, 38.0), subdivisions=4)
    mesh = _union(body, knob, rim)
    shift = mesh.bounds.mean(axis=0)

    def colour(v):
        x, y, z = (v + shift).T
        # Functions of (x*y, x^2, y^2, z) only: invariant under (x, y) -> (-x, -y), i.e. R_z(180).
        quadrant = x * y > 0
        out = np.where(quadrant[:, None], [[200.0, 60.0, 60.0]], [[60.0, 160.0, 90.0]])
        out = out * (0.65 + 0.35 * ((z + 35.0) / 90.0))[:, None]
        out[z > 36.5] = (240, 220, 60)  # rim and knob
        out[(np.abs(x) > 59.5) & (z < 0)] = (40, 40, 40)  # the two short ends, lower half
        return out

    rz180 = (-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    return ProceduralObject(4, "crate", 0, _finish(mesh, colour), symmetries_discrete=(rz180,))


def bottle() -> ProceduralObject:
    """A plain-coloured bottle 180 mm tall: a solid of revolution, continuous symmetry about z."""
    profile = np.array(
        [  # (radius, z) in mm, from the bottom centre to the top centre
            [0.0, 0.0],
            [30.0, 0.0],
            [34.0, 4.0],
            [35.0, 10.0],
            [35.0, 110.0],
            [32.0, 125.0],
            [22.0, 142.0],
            [13.0, 152.0],
            [12.0, 170.0],
            [14.0, 172.0],
            [14.0, 180.0],
            [0.0, 180.0],
        ]
    )
    mesh = trimesh.creation.revolve(profile, sections=96)
    mesh = _union(mesh)  # the manifold pass welds the poles into one closed surface

    def colour(v):
        return np.tile([40.0, 120.0, 60.0], (len(v), 1))

    axis_z = {"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}
    return ProceduralObject(5, "bottle", 0, _finish(mesh, colour), symmetries_continuous=(axis_z,))


def drill() -> ProceduralObject:
    """A cordless drill ~230 mm: grip, barrel, chuck and battery, coloured by part; genus 0."""
    grip = _box((36.0, 44.0, 110.0), centre=(0.0, 0.0, 0.0), subdivisions=4)
    grip.apply_transform(_rotation([0, 1, 0], -12.0))
    battery = _box((80.0, 64.0, 28.0), centre=(8.0, 0.0, -62.0), subdivisions=4)
    barrel = _cylinder(
        26.0,
        -50.0,
        95.0,
        transform=trimesh.transformations.translation_matrix([0.0, 0.0, 0.0]) @ _rotation([0, 1, 0], 90.0),
    )
    barrel.apply_translation([0.0, 0.0, 62.0])
    chuck = trimesh.creation.cone(radius=16.0, height=45.0, sections=64)
    chuck.apply_transform(_rotation([0, 1, 0], 90.0))
    chuck.apply_translation([95.0, 0.0, 62.0])
    trigger = _box((14.0, 16.0, 26.0), centre=(24.0, 0.0, 34.0), subdivisions=3)
    mesh = _union(grip, battery, barrel, chuck, trigger)
    shift = mesh.bounds.mean(axis=0)

    def colour(v):
        x, y, z = (v + shift).T
        out = np.tile([30.0, 110.0, 100.0], (len(v), 1))  # grip: teal
        out[z > 35.5] = (200, 200, 40)  # barrel: yellow
        out[(z > 35.5) & (x > 94.0)] = (160, 160, 170)  # chuck: steel
        out[z < -47.5] = (25, 25, 25)  # battery: black
        out[(z < -47.5) & (y > 20.0)] = (230, 120, 20)  # an orange stripe on one side only
        out[(x > 16.0) & (z > 20.0) & (z < 48.0) & (np.abs(y) < 8.5)] = (200, 30, 30)  # trigger
        return out

    return ProceduralObject(6, "drill", 0, _finish(mesh, colour))


BUILDERS = {"figure": figure, "mug": mug, "plate": plate, "crate": crate, "bottle": bottle, "drill": drill}


GENUS_FILE = "objects_genus.json"  # models/ side file of the built-in objects: {obj_id: {"name", "genus"}}


def builtin_objects(names: Sequence[str] | None = None) -> list[ProceduralObject]:
    """The built-in objects (all, or those named), in obj_id order."""
    names = list(BUILDERS) if names is None else list(names)
    unknown = [n for n in names if n not in BUILDERS]
    if unknown:
        raise ModelsError(f"unknown built-in object(s) {unknown}; expected some of {sorted(BUILDERS)}")
    return sorted((BUILDERS[n]() for n in names), key=lambda o: o.obj_id)


# ------------------------------------------------------------------------- models_info and files


def mesh_diameter(vertices_Nx3: np.ndarray) -> float:
    """The largest distance between two vertices (mm), exact: the pair lies on the convex hull."""
    hull = np.asarray(vertices_Nx3, np.float64)[ConvexHull(vertices_Nx3).vertices]
    best = 0.0
    for start in range(0, len(hull), 512):  # chunks keep the pair matrix small
        chunk = hull[start : start + 512]
        best = max(best, float(((chunk[:, None, :] - hull[None, :, :]) ** 2).sum(axis=2).max()))
    return float(np.sqrt(best))


def models_info_entry(vertices_Nx3: np.ndarray, symmetries_discrete=(), symmetries_continuous=()) -> dict:
    """One models_info.json entry (BOP keys; mm)."""
    lo = vertices_Nx3.min(axis=0)
    size = vertices_Nx3.max(axis=0) - lo
    entry = {
        "diameter": mesh_diameter(vertices_Nx3),
        "min_x": float(lo[0]),
        "min_y": float(lo[1]),
        "min_z": float(lo[2]),
        "size_x": float(size[0]),
        "size_y": float(size[1]),
        "size_z": float(size[2]),
    }
    if symmetries_discrete:
        entry["symmetries_discrete"] = [[float(a) for a in s] for s in symmetries_discrete]
    if symmetries_continuous:
        entry["symmetries_continuous"] = [
            {"axis": [float(a) for a in s["axis"]], "offset": [float(a) for a in s["offset"]]}
            for s in symmetries_continuous
        ]
    return entry


def genus_from_euler(mesh: trimesh.Trimesh) -> int:
    """Genus of a closed connected orientable surface: V - E + F = 2 - 2g."""
    chi = len(mesh.vertices) - len(mesh.edges_unique) + len(mesh.faces)
    return (2 - chi) // 2


def ply_bytes(mesh: trimesh.Trimesh) -> bytes:
    """Binary little-endian PLY with x y z nx ny nz red green blue alpha, as BOP's models."""
    return trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=True, include_attributes=False)


def model_info(obj: ProceduralObject) -> bop.ModelInfo:
    """The models_info.json entry of a built-in object."""
    entry = models_info_entry(np.asarray(obj.mesh.vertices))
    return bop.ModelInfo(
        obj_id=obj.obj_id,
        diameter=entry["diameter"],
        min_xyz=np.array([entry["min_x"], entry["min_y"], entry["min_z"]]),
        size_xyz=np.array([entry["size_x"], entry["size_y"], entry["size_z"]]),
        symmetries_discrete=np.array(obj.symmetries_discrete, np.float64).reshape(-1, 4, 4),
        symmetries_continuous=tuple(
            (np.array(s["axis"], np.float64), np.array(s["offset"], np.float64)) for s in obj.symmetries_continuous
        ),
    )


def eval_mesh(mesh: trimesh.Trimesh, cell_mm: float = EVAL_CELL_MM) -> trimesh.Trimesh:
    """The mesh resampled for evaluation: vertices clustered on a cell_mm grid (each cluster
    replaced by its mean position and colour), faces that collapse dropped. Deterministic."""
    vertices = np.asarray(mesh.vertices, np.float64)
    cells = np.floor(vertices / cell_mm).astype(np.int64)
    _, first, cluster = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    cluster = cluster.reshape(-1)
    count = np.bincount(cluster).astype(np.float64)
    centres = np.stack([np.bincount(cluster, vertices[:, i]) for i in range(3)], axis=1) / count[:, None]
    colours = np.asarray(mesh.visual.vertex_colors, np.float64)
    rgba = np.stack([np.bincount(cluster, colours[:, i]) for i in range(4)], axis=1) / count[:, None]
    faces = cluster[np.asarray(mesh.faces)]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = np.unique(_rotate_min_first(faces[keep]), axis=0)
    return trimesh.Trimesh(centres, faces, vertex_colors=np.round(rgba).astype(np.uint8), process=False)


def write_models(root: str | Path, objects: Sequence[ProceduralObject]) -> dict[int, bop.ModelInfo]:
    """Write models/ and models_eval/ of dataset `root` (atomic per file); return models_info."""
    root = Path(root)
    info = {o.obj_id: model_info(o) for o in objects}
    for sub in MODELS_DIRS:
        folder = root / sub
        folder.mkdir(parents=True, exist_ok=True)
        for o in objects:
            mesh = o.mesh if sub == "models" else eval_mesh(o.mesh)
            atomic.write_bytes(folder / f"obj_{o.obj_id:06d}.ply", ply_bytes(mesh))
        bop.write_models_info(folder / "models_info.json", info)
    atomic.write_json(
        root / "models" / GENUS_FILE,
        {str(o.obj_id): {"name": o.name, "genus": o.genus} for o in objects},
        layout="bop",
    )
    return info


def copy_models(src: str | Path, root: str | Path, obj_ids: Sequence[int] | None = None) -> dict[int, bop.ModelInfo]:
    """Copy a BOP models folder (obj_*.ply + models_info.json) into root/models and root/models_eval.

    models_eval/ is taken from a sibling `models_eval` of `src` when there is one, else from `src`.
    Returns the (possibly filtered) models_info, keyed by obj_id.
    """
    src = Path(src)
    eval_src = src.parent / "models_eval" if (src.parent / "models_eval" / "models_info.json").is_file() else src
    root = Path(root)
    infos = {}
    for sub, source in (("models", src), ("models_eval", eval_src)):
        info_path = source / "models_info.json"
        if not info_path.is_file():
            raise ModelsError(f"{info_path}: not found; --models expects a BOP models folder with models_info.json")
        info = bop.load_models_info(info_path)
        if obj_ids is not None:
            missing = sorted(set(obj_ids) - set(info))
            if missing:
                raise ModelsError(f"{info_path}: no object(s) {missing}; it has {sorted(info)}")
            info = {k: info[k] for k in obj_ids}
        folder = root / sub
        folder.mkdir(parents=True, exist_ok=True)
        for obj_id in sorted(info):
            ply = source / f"obj_{obj_id:06d}.ply"
            if not ply.is_file():
                raise ModelsError(f"{ply}: not found; models_info.json lists object {obj_id}")
            atomic.write_bytes(folder / ply.name, ply.read_bytes())
        bop.write_models_info(folder / "models_info.json", info)
        infos[sub] = info
    return infos["models"]
