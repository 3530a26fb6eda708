"""The object's mesh drawn at a pose with OpenCV alone (no GL): a painter's-algorithm render of a
simplified mesh, flat-shaded by a light at the camera, blended over the frame.

Meshes come from a BOP models folder (obj_%06d.ply, mm); for drawing they are simplified by
vertex clustering to about MAX_FACES faces (cv2.fillConvexPoly costs per face, and a video frame
needs no more), keeping the vertex colours. Faces turned away from the camera are dropped, the
rest filled far to near.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cvmljax.bopkit import bop

MAX_FACES = 2500
_SHIFT = 4  # cv2 fixed-point bits: sub-pixel vertices
_LIMIT = 1 << 20  # keeps far-off vertices inside OpenCV's coordinate range


class MeshError(ValueError):
    """A mesh that cannot be drawn (missing file, no faces), in one line naming it."""


@dataclass(frozen=True, eq=False)
class DrawMesh:
    """A mesh ready to draw: vertices (V, 3) mm, faces (F, 3), face colours (F, 3) RGB 0-255."""

    vertices: np.ndarray
    faces: np.ndarray
    face_colours: np.ndarray


def simplify(vertices_Vx3, faces_Fx3, colours_Vx3=None, max_faces: int = MAX_FACES) -> DrawMesh:
    """Vertex clustering: vertices merged on a grid whose cell grows until at most max_faces
    distinct, non-degenerate faces are left; a face takes the mean colour of its vertices
    (grey where the mesh has none)."""
    vertices = np.asarray(vertices_Vx3, np.float64)
    faces = np.asarray(faces_Fx3, np.int64)
    colours = np.full((len(vertices), 3), 180.0) if colours_Vx3 is None else np.asarray(colours_Vx3, np.float64)
    face_colours = colours[faces].mean(axis=1)
    if len(faces) <= max_faces:
        return DrawMesh(vertices, faces, face_colours)
    extent = float(np.ptp(vertices, axis=0).max())
    cells = 64
    while True:
        step = extent / cells
        keys = np.floor((vertices - vertices.min(axis=0)) / step).astype(np.int64)
        _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        cluster = cluster.reshape(-1)
        new_faces = cluster[faces]
        keep = (new_faces[:, 0] != new_faces[:, 1]) & (new_faces[:, 1] != new_faces[:, 2])
        keep &= new_faces[:, 0] != new_faces[:, 2]
        new_faces, kept_colours = new_faces[keep], face_colours[keep]
        _, first = np.unique(np.sort(new_faces, axis=1), axis=0, return_index=True)
        if len(first) <= max_faces or cells <= 4:
            break
        cells = int(cells * 0.8)
    first = np.sort(first)
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, cluster, vertices)
    centres /= counts[:, None]
    return DrawMesh(centres, new_faces[first], kept_colours[first])


def load_draw_meshes(models_dir, obj_ids, max_faces: int = MAX_FACES) -> dict[int, DrawMesh]:
    """{obj_id: DrawMesh} of models_dir/obj_%06d.ply for every obj_id; MeshError names a missing file."""
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise MeshError(f"--models {models_dir}: no such folder (expected obj_%06d.ply meshes in mm)")
    out = {}
    for obj_id in sorted({int(o) for o in obj_ids}):
        path = models_dir / f"obj_{obj_id:06d}.ply"
        if not path.is_file():
            raise MeshError(f"{path}: no mesh for obj_id {obj_id}")
        mesh = bop.load_ply(path)
        out[obj_id] = simplify(mesh.vertices, mesh.faces, mesh.colors, max_faces)
    return out


def render(mesh: DrawMesh, R_3x3, t_3, K_3x3, image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    """(rgb uint8 (H, W, 3), mask bool (H, W)) of the mesh at the pose (cam_R_m2c, cam_t_m2c mm),
    flat-shaded by a light at the camera; None where a vertex lies at or behind the camera."""
    R = np.asarray(R_3x3, np.float64)
    cam = mesh.vertices @ R.T + np.asarray(t_3, np.float64)
    if np.any(cam[:, 2] <= 1.0):
        return None
    K = np.asarray(K_3x3, np.float64)
    uv = cam[:, :2] / cam[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
    tri = cam[mesh.faces]  # (F, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centres = tri.mean(axis=1)
    facing = -np.einsum("fi,fi->f", normals, centres)  # > 0: the face turns towards the camera
    norm = np.linalg.norm(normals, axis=1) * np.linalg.norm(centres, axis=1)
    shade = np.clip(facing / np.maximum(norm, 1e-12), 0.0, 1.0)
    front = np.flatnonzero(facing > 0)
    order = front[np.argsort(-centres[front, 2], kind="stable")]  # far to near
    colours = np.clip(mesh.face_colours * (0.35 + 0.65 * shade)[:, None], 0, 255).astype(np.uint8)
    fixed = np.clip(np.round(uv * (1 << _SHIFT)), -_LIMIT, _LIMIT).astype(np.int32)
    height, width = image_hw
    # RGBA: the alpha channel is the silhouette (a black face still covers its pixels).
    canvas = np.zeros((height, width, 4), np.uint8)
    polys = fixed[mesh.faces]
    for f in order:
        r, g, b = (int(c) for c in colours[f])
        cv2.fillConvexPoly(canvas, polys[f], (r, g, b, 255), cv2.LINE_8, _SHIFT)
    return np.ascontiguousarray(canvas[:, :, :3]), canvas[:, :, 3] > 0


def blend(image_HxWx3: np.ndarray, render_HxWx3: np.ndarray, mask_HxW: np.ndarray, alpha: float = 0.6) -> np.ndarray:
    """The image with the render laid over it where mask is set, at opacity alpha, and the
    silhouette's outline drawn in white."""
    out = np.array(image_HxWx3, dtype=np.uint8, copy=True)
    rows, cols = np.flatnonzero(mask_HxW.any(axis=1)), np.flatnonzero(mask_HxW.any(axis=0))
    if rows.size == 0:
        return out
    # Only the silhouette's box is mixed: a whole-frame blend costs more than the render.
    y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    box, sub = out[y0:y1, x0:x1], mask_HxW[y0:y1, x0:x1]
    mixed = cv2.addWeighted(box, 1.0 - alpha, render_HxWx3[y0:y1, x0:x1], alpha, 0.0)
    box[sub] = mixed[sub]
    contours, _ = cv2.findContours(sub.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(box, contours, -1, (255, 255, 255), 1, cv2.LINE_AA)
    return out
