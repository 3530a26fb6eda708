"""Optional refinement with the object's mesh: align the model-free pose with the image's edges.

The paper's read-out needs no 3D model; this stage, after it and off by default, uses the mesh
that every user trained from. For one instance it takes the image, the box the crop was cut
from, the camera, the mesh and one or more starting poses, and returns the pose whose
projected outline best fits the image's edges, with that fit as a score (docs/method.md,
Refinement):

- The evidence: edges of the image in a window around the box (Canny), split into orientation
  bins, and one distance transform per bin. A pose's cost is the mean, over points sampled
  along its projected outline, of the distance to the nearest image edge of the outline's own
  orientation, truncated at `truncate_px`: where an occluder hides the outline, those points pay
  the same capped cost at every depth, so they do not pull the pose (directional chamfer
  matching, Liu et al., CVPR 2010). The visible box also bounds the pose: the outline must
  cover it (the visible part lies inside the whole object), else a penalty per pixel.
- The outline: the mesh's points projected through the window's intrinsics, splatted into a
  mask and closed (no OpenGL: cvmljax never imports pyrender); its outer contour, sampled.
- The search: with the rotation fixed in the camera frame, moving the object along its centre
  ray scales its outline about the projected centre (to within ~1 % of its size at LM-O's
  distances), and a small move across the ray shifts it. So each outline is drawn once and
  moved in 2-D over a grid of depth ratios and shifts, coarse then fine, then redrawn at the
  best pose and searched again (which removes the approximation). Rotation hypotheses (the
  rotation MLP's, the codebook's, their neighbours) are each searched and ranked by the same
  score; then small rotations about the camera axes are tried around the best few, the best
  turned pose wins, and it alone is turned again by a finer step.

Everything here is NumPy and OpenCV on the host; `refine_pose` never returns a pose that scores
worse than its best start.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import cv2
import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import crop, geometry
from cvmljax.core.config import apply_overrides


class RefineError(ValueError):
    """Bad input to the refinement (mesh, box, pose, config), in one line."""


@dataclass(frozen=True)
class RefineConfig:
    """How the refinement searches; the defaults are what docs/results.md measures."""

    window_size: int = 160  # px: the side of the resampled window the fit runs in
    context: float = 2.0  # the window's side over the larger of the box's and the start outline's sides
    contour_points: int = 160  # points sampled along the outline
    orientation_bins: int = 8  # edge orientations over 180 degrees; a point matches its bin and both neighbours
    truncate_px: float = 4.0  # window px: the chamfer cost's cap (occluded outline points pay it)
    canny_low: float = 40.0  # Canny thresholds on the window's colour gradient
    canny_high: float = 100.0
    depth_range: float = 0.3  # depths searched: t_z in [t_z0 / (1 + r), t_z0 (1 + r)]
    depth_steps: int = 41  # coarse grid of depth ratios (log-spaced)
    shift_px: float = 8.0  # window px: the coarse grid of centre shifts spans +-shift_px
    shift_steps: int = 9
    # Penalty per window px that the visible box sticks out of the outline's box (beyond 1 px):
    # the visible part lies inside the whole object, so an outline smaller than it is implausible.
    box_weight: float = 0.5
    # Window px around the visible box within which outline points read the image's edges (the
    # rest pay the cap); negative: everywhere in the window.
    box_margin_px: float = 2.0
    shift_weight: float = 0.0  # penalty per window px of centre shift from the start (trust in the centre MLP)
    rotation_steps_deg: tuple[float, ...] = (6.0, 3.0)  # local rotation search around the turned hypotheses
    polish_steps_deg: tuple[float, ...] = (2.0,)  # then finer turns of the winner alone
    redraws: int = 2  # outline redrawn at the found pose and searched again
    refit_hypotheses: int = 5  # the best hypotheses after one search each, redrawn and refitted
    codebook_hypotheses: int = 6  # the codebook's next-best distinct rotations tried beside both read-outs'
    turned_hypotheses: int = 4  # the best refitted hypotheses that each get the local rotation search
    # Each turn tried gets one fine grid of translations and the moved outline's cost (True), or
    # two grids and a redrawn outline (False); the turned pose is refitted in full either way.
    quick_turns: bool = True
    # The fine grids' sub-pixel reads: from the capped maps upsampled this many times (bilinearly,
    # once per window), at the nearest of the finer pixels, within 1 / (2 * factor) px of a bilinear
    # read at about half its cost; 0: each point read bilinearly.
    fine_read_factor: int = 2

    def __post_init__(self):
        if self.window_size < 32 or self.contour_points < 8 or self.orientation_bins < 2:
            raise RefineError("refine config: window_size >= 32, contour_points >= 8, orientation_bins >= 2")
        if not (self.truncate_px > 0 and 0 < self.depth_range < 1 and self.context >= 1):
            raise RefineError("refine config: truncate_px > 0, 0 < depth_range < 1, context >= 1")
        if self.depth_steps < 3 or self.shift_steps < 1 or self.redraws < 0:
            raise RefineError("refine config: depth_steps >= 3, shift_steps >= 1, redraws >= 0")
        if self.refit_hypotheses < 1 or self.turned_hypotheses < 1:
            raise RefineError("refine config: refit_hypotheses >= 1, turned_hypotheses >= 1")
        if not 0 <= self.fine_read_factor <= 8:
            raise RefineError("refine config: 0 <= fine_read_factor <= 8")


def with_overrides(config: RefineConfig, *items: str) -> RefineConfig:
    """A copy of the config with refine.FIELD=VALUE overrides (cvmljax.core.config.apply_overrides,
    the grammar of every command); a bad item is a one-line RefineError."""
    return apply_overrides({"refine": config}, items, error=RefineError)["refine"]


@dataclass(frozen=True, eq=False)
class RefineMesh:
    """The points the outline is drawn from: the mesh's vertices merged on a grid (mm)."""

    obj_id: int
    points_Nx3: np.ndarray  # float32 mm, model frame
    diameter: float  # mm (models_info)
    points_3xN: np.ndarray = dataclasses.field(init=False, repr=False)  # the same, laid out for projecting

    def __post_init__(self):
        object.__setattr__(self, "points_3xN", np.ascontiguousarray(np.asarray(self.points_Nx3, np.float32).T))


def mesh_points(vertices_Nx3, diameter: float, cells_per_diameter: int = 80) -> np.ndarray:
    """The vertices merged on a grid of diameter / cells_per_diameter (their mean per cell): an
    even point density, so the splatted outline closes at the window's scale."""
    v = np.asarray(vertices_Nx3, np.float64)
    key = np.floor(v / (diameter / cells_per_diameter)).astype(np.int64)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = int(inverse.max()) + 1
    sums = np.zeros((n, 3))
    np.add.at(sums, inverse, v)
    return sums / np.bincount(inverse, minlength=n)[:, None]


def make_mesh(obj_id: int, vertices_Nx3, diameter: float, where: str = "mesh") -> RefineMesh:
    """A RefineMesh, checked against the diameter the predictor knows (models_info, mm).

    A mesh whose own extent is not within a factor of 1.5 of that diameter is another unit
    (metres against millimetres) or another object: a RefineError naming `where`.
    """
    v = np.asarray(vertices_Nx3, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.all(np.isfinite(v)):
        raise RefineError(f"{where}: expected finite vertices (N >= 4, 3), got {v.shape}")
    if not diameter > 0:
        raise RefineError(f"{where}: the object's diameter must be > 0 mm, got {diameter}")
    extent = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))  # the box diagonal: diameter <= it <= ~1.7x
    if not (diameter / 1.5 <= extent <= 1.5 * 1.8 * diameter):
        raise RefineError(
            f"{where}: the mesh spans {extent:.4g} (box diagonal) but obj_id {obj_id}'s diameter is "
            f"{diameter:.4g} mm (models_info): another unit or another object?"
        )
    points = mesh_points(v, diameter).astype(np.float32)  # float32: the projection is the hot loop
    return RefineMesh(obj_id=int(obj_id), points_Nx3=points, diameter=float(diameter))


def load_meshes(models_dir, diameters: dict) -> dict[int, RefineMesh]:
    """obj_id -> RefineMesh from models_dir/obj_%06d.ply for each obj_id of `diameters` (mm, from
    the predictor's or the dataset's models_info; None: the mesh's own box diagonal, unchecked)."""
    from pathlib import Path

    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise RefineError(f"{models_dir}: no such mesh folder (expected obj_%06d.ply per object)")
    meshes = {}
    for o, diameter in sorted(diameters.items()):
        path = models_dir / f"obj_{int(o):06d}.ply"
        if not path.is_file():
            raise RefineError(f"{path}: no mesh for obj_id {o} (the mesh folder needs obj_%06d.ply per object)")
        try:
            vertices = bop.load_ply(path).vertices
        except bop.BopFormatError as err:
            raise RefineError(str(err)) from None
        if diameter is None:
            diameter = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
        meshes[int(o)] = make_mesh(o, vertices, float(diameter), where=str(path))
    return meshes


@dataclass(frozen=True)
class EdgeMaps:
    """The image's evidence in one window: a distance transform per orientation bin."""

    window: tuple[float, float, float]  # (x0, y0, side) image px
    K_window: np.ndarray  # (3, 3) intrinsics of the resampled window
    distance_BxSxS: np.ndarray  # float32 window px to the nearest edge of each bin (and its neighbours)
    edges_SxS: np.ndarray  # uint8 0/1, for pictures
    # The same distances capped at `cap`, (B, S + 1, S + 1) with one more row and column of the cap,
    # for the coarse search's nearest-pixel reads (_costs; points outside the window or box read there).
    capped: np.ndarray
    cap: float
    # The capped maps upsampled fine_read_factor (U) times, (B, U S + 1, U S + 1) with a pad row and
    # column of the cap, for the fine grids' reads (None: fine_read_factor 0, bilinear reads).
    fine: np.ndarray | None = None
    box_window: np.ndarray | None = None  # (4,) the visible box's corners x0, y0, x1, y1 in window px
    start_centre: np.ndarray | None = None  # (2,) the starting pose's projected centre, window px


def edge_maps(image_HxWx3, window, K, config: RefineConfig) -> EdgeMaps:
    """Canny edges of the window (zero padding outside the image ignored), binned by the
    gradient's orientation mod 180 degrees, one distance transform per bin and its neighbours."""
    S, nb = config.window_size, config.orientation_bins
    roi = crop.crop_and_resize(np.asarray(image_HxWx3), window, S)
    height, width = np.asarray(image_HxWx3).shape[:2]
    inside = crop.crop_and_resize(np.full((height, width, 1), 255, np.uint8), window, S)[:, :, 0] > 250
    inside = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    edges = (cv2.Canny(roi, config.canny_low, config.canny_high, L2gradient=True) > 0) & inside
    grey = cv2.GaussianBlur(cv2.cvtColor(roi, cv2.COLOR_RGB2GRAY).astype(np.float32), (5, 5), 1.0)
    gx, gy = cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1)
    bins = orientation_bin(np.arctan2(gy, gx), nb)
    distance = np.empty((nb, S, S), np.float32)
    for b in range(nb):
        near = edges & ((bins == b) | (bins == (b + 1) % nb) | (bins == (b - 1) % nb))
        distance[b] = cv2.distanceTransform((~near).astype(np.uint8), cv2.DIST_L2, 3)
    capped = np.full((nb, S + 1, S + 1), config.truncate_px, np.float32)
    capped[:, :S, :S] = np.minimum(distance, config.truncate_px)
    fine, U = None, config.fine_read_factor
    if U:
        # cv2.resize puts fine pixel j at (j + 0.5) / U - 0.5 window px: _costs reads the nearest one.
        fine = np.full((nb, U * S + 1, U * S + 1), config.truncate_px, np.float32)
        for b in range(nb):
            fine[b, : U * S, : U * S] = cv2.resize(capped[b, :S, :S], (U * S, U * S), interpolation=cv2.INTER_LINEAR)
    x0, y0, side = window
    K_window = crop.window_intrinsics(K, x0, y0, side, S)
    return EdgeMaps(window, K_window, distance, edges.astype(np.uint8), capped, config.truncate_px, fine)


def orientation_bin(angle, bins: int) -> np.ndarray:
    """Bin index of an orientation (radians), modulo 180 degrees."""
    return (np.floor(np.mod(angle, np.pi) / np.pi * bins).astype(np.int64)) % bins


@dataclass(frozen=True)
class Outline:
    """Points along a pose's projected outer contour in the window (px), their normals' bins."""

    points_Mx2: np.ndarray  # float64 window px
    bins_M: np.ndarray  # int64 orientation bin of each point's normal
    centre_2: np.ndarray  # the projected model origin, window px


def outline_points(mesh: RefineMesh, R, t, K_window, size: int, count: int):
    """(points (count, 2), outward unit normals (count, 2)) evenly along the outer contour of the
    mesh at pose (R, t mm) seen through K_window in a size x size window (px), or None where
    nothing of it lies in front of the camera and inside the window."""
    # Coordinates as rows (3, N): the projection's arithmetic runs over contiguous arrays.
    X = np.asarray(R, np.float32) @ mesh.points_3xN + np.asarray(t, np.float32)[:, None]
    if np.any(X[2] <= 1e-3):
        return None
    # Splat at twice the window's resolution (window px u -> 2u + 0.5) for a sub-pixel outline;
    # the closing joins neighbouring points into one region.
    n = 2 * size
    K_window = np.asarray(K_window, np.float64)
    f2, c2 = 2 * np.diag(K_window)[:2].astype(np.float32), (2 * K_window[:2, 2] + 0.5).astype(np.float32)
    iu, iv = np.rint(X[:2] / X[2] * f2[:, None] + c2[:, None]).astype(np.int32)
    keep = (iu >= 0) & (iu < n) & (iv >= 0) & (iv < n)
    if keep.sum() < 4:
        return None
    mask = np.zeros((n, n), np.uint8)
    mask.reshape(-1)[(iv * n + iu)[keep]] = 1
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contours = [c[:, 0, :].astype(np.float64) for c in contours if len(c) >= 8]
    if not contours:
        return None
    points, normals = [], []
    for c in contours:
        # The tangent over the neighbours two steps either way along the closed contour.
        tangent = np.empty_like(c)
        tangent[2:-2] = c[4:] - c[:-4]
        tangent[:2], tangent[-2:] = c[2:4] - c[-2:], c[:2] - c[-4:-2]
        normal = np.empty_like(c)
        normal[:, 0], normal[:, 1] = tangent[:, 1], -tangent[:, 0]
        points.append(c)
        normals.append(normal)
    points, normals = (points[0], normals[0]) if len(points) == 1 else (np.concatenate(points), np.concatenate(normals))
    pick = _even_picks(len(points), count)
    points, normals = points[pick], normals[pick]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
    # Outward: the side where the mask is empty. The contour runs through the region's border
    # pixels, inside the silhouette's edge; a quarter of a (2x) pixel out is where renders' Canny
    # edges lie (measured on renders: 0 and 0.5 fit the true depth less well).
    probe = np.minimum(np.maximum(np.rint(points + 2.0 * normals).astype(np.int64), 0), 2 * size - 1)
    normals[mask[probe[:, 1], probe[:, 0]] > 0] *= -1
    points = points + 0.25 * normals
    return (points - 0.5) / 2.0, normals


@functools.lru_cache(maxsize=4096)
def _even_picks(length: int, count: int) -> np.ndarray:
    """`count` indices evenly over range(length) (read-only: shared between calls)."""
    pick = np.linspace(0, length, count, endpoint=False).astype(np.int64)
    pick.setflags(write=False)
    return pick


def outline(mesh: RefineMesh, R, t, maps: EdgeMaps, config: RefineConfig) -> Outline | None:
    """The outline of the mesh at pose (R, t mm) in the fit's window (or None, as outline_points)."""
    found = outline_points(mesh, R, t, maps.K_window, config.window_size, config.contour_points)
    if found is None:
        return None
    points, normals = found
    bins = orientation_bin(np.arctan2(normals[:, 1], normals[:, 0]), config.orientation_bins)
    centre = geometry.centre_from_translation(t, maps.K_window)
    return Outline(points, bins, centre)


def _costs(
    line: Outline, maps: EdgeMaps, scales_A, shifts_x_B, shifts_y_C, config: RefineConfig, exact: bool = True
) -> np.ndarray:
    """Costs (A * B * C,) of the outline scaled about its centre by each of scales_A and shifted by
    each (shifts_x_B[b], shifts_y_C[c]) window px, in that order (a, b, c; C fastest).
    exact: the distance maps read to a sub-pixel (the nearest pixel of the upsampled maps, or
    bilinearly with fine_read_factor 0), else at the nearest pixel (coarse grids).
    A point's column depends on its scale and x shift only and its row on the scale and y shift, so
    both are worked out once per pair and only the reads span the whole grid."""
    S, tau = config.window_size, config.truncate_px
    rel = (line.points_Mx2 - line.centre_2).astype(np.float32)
    scales = np.asarray(scales_A, np.float64)
    origin_x = (line.centre_2[0] + np.asarray(shifts_x_B, np.float64)).astype(np.float32)
    origin_y = (line.centre_2[1] + np.asarray(shifts_y_C, np.float64)).astype(np.float32)
    scales32 = scales.astype(np.float32)[:, None, None]
    u = origin_x[None, :, None] + scales32 * rel[None, None, :, 0]  # A, B, M
    v = origin_y[None, :, None] + scales32 * rel[None, None, :, 1]  # A, C, M
    out_u, out_v = (u < 0) | (u > S - 1), (v < 0) | (v > S - 1)
    if maps.box_window is not None and config.box_margin_px >= 0:
        # The visible part lies inside its box: an outline point outside it is hidden (or out of
        # the image) whatever edge lies there, so it pays the cap, never an occluder's reward.
        m, b = config.box_margin_px, maps.box_window
        out_u |= (u < b[0] - m) | (u > b[2] + m)
        out_v |= (v < b[1] - m) | (v > b[3] + m)
    base = line.bins_M.astype(np.int32)
    if maps.cap != tau:
        raise RefineError(f"edge maps capped at {maps.cap} px, the config's truncate_px is {tau}")
    if exact and config.fine_read_factor:
        if maps.fine is None or maps.fine.shape[1] != config.fine_read_factor * S + 1:
            raise RefineError(f"edge maps without the fine reads of fine_read_factor {config.fine_read_factor}")
        d = _capped_reads(maps.fine, config.fine_read_factor, u, v, out_u, out_v, base)
    elif exact:
        u, v = np.clip(u, 0, S - 1.001), np.clip(v, 0, S - 1.001)
        x, y = u.astype(np.int32), v.astype(np.int32)
        fx, fy = (u - x)[:, :, None], (v - y)[:, None]
        i = (base * (S * S) + y * S)[:, None] + x[:, :, None]  # A, B, C, M
        flat = maps.distance_BxSxS.reshape(-1)
        d = (1 - fy) * ((1 - fx) * np.take(flat, i) + fx * np.take(flat, i + 1)) + fy * (
            (1 - fx) * np.take(flat, i + S) + fx * np.take(flat, i + S + 1)
        )
        d = np.minimum(d, tau)
        d[out_u[:, :, None] | out_v[:, None]] = tau
    else:
        d = _capped_reads(maps.capped, 1, u, v, out_u, out_v, base)
    chamfer = d.reshape(-1, len(rel)).mean(axis=1, dtype=np.float64)
    # Each candidate's scale and centre in the grid's order (a, b, c; C fastest).
    sx, sy = np.asarray(shifts_x_B, np.float64), np.asarray(shifts_y_C, np.float64)
    scales_G = np.repeat(scales, len(sx) * len(sy))
    centre = line.centre_2 + np.stack(
        [np.tile(np.repeat(sx, len(sy)), len(scales)), np.tile(sy, len(scales) * len(sx))], axis=1
    )
    if maps.start_centre is not None and config.shift_weight > 0:
        chamfer = chamfer + config.shift_weight * np.hypot(*(centre - maps.start_centre).T)
    box_window = maps.box_window
    if box_window is None:
        return chamfer
    # Scaling by a positive factor keeps the extreme points extreme: the outline's box from two corners.
    lo = centre + scales_G[:, None] * rel.min(axis=0)
    hi = centre + scales_G[:, None] * rel.max(axis=0)
    overhang = np.maximum(lo - box_window[:2] - 1, 0).sum(axis=1) + np.maximum(box_window[2:] - hi - 1, 0).sum(axis=1)
    return chamfer + config.box_weight * overhang


def _capped_reads(capped_BxNxN, factor: int, u_ABM, v_ACM, out_u, out_v, bins_M) -> np.ndarray:
    """(A, B, C, M) reads of maps capped and upsampled `factor` times (N = factor S + 1) at the
    nearest fine pixel; a point outside the window or the box reads the extra row or column."""
    n = capped_BxNxN.shape[1]
    last = n - 2
    # (np.minimum / np.maximum: np.clip's overhead is most of the cost on arrays this small)
    x = np.where(out_u, n - 1, np.minimum(np.maximum(np.rint((u_ABM + 0.5) * factor - 0.5).astype(np.int32), 0), last))
    y = np.where(out_v, n - 1, np.minimum(np.maximum(np.rint((v_ACM + 0.5) * factor - 0.5).astype(np.int32), 0), last))
    i = (bins_M * (n * n) + y * n)[:, None] + x[:, :, None]
    return np.take(capped_BxNxN.reshape(-1), i)


@functools.lru_cache(maxsize=256)
def _grid(depth_range: float, depth_steps: int, shift_px: float, shift_steps: int):
    """The grid's axes: depth ratios (log-spaced, about 1) and centre shifts (about 0, both axes);
    read-only, as they are shared between calls (a search asks for the same few grids)."""
    log_r = np.log1p(depth_range)
    scales = np.exp(np.linspace(-log_r, log_r, depth_steps))
    offsets = np.linspace(-shift_px, shift_px, shift_steps) if shift_steps > 1 else np.zeros(1)
    scales.setflags(write=False)
    offsets.setflags(write=False)
    return scales, offsets


def _search(line: Outline, maps: EdgeMaps, config: RefineConfig, coarse: bool, finest: bool = True):
    """(best scale, best shift (2,), its cost): a coarse grid then finer ones around its best
    (finest=False: without the last, quarter-step one). Every grid holds its centre (odd step
    counts), so each pass's best is at least as good as the last pass's in that pass's own
    (nearest or sub-pixel) reading of the maps."""
    best_scale, best_shift = 1.0, np.zeros(2)
    passes = []
    if coarse:
        passes.append((config.depth_range, config.depth_steps, config.shift_px, config.shift_steps))
    step_depth = 2 * np.log1p(config.depth_range) / (config.depth_steps - 1)
    step_shift = 2 * config.shift_px / max(config.shift_steps - 1, 1)
    passes.append((np.expm1(step_depth), 9, step_shift, 5))
    if finest:
        passes.append((np.expm1(step_depth / 4), 5, step_shift / 4, 5))
    best_cost = float("inf")
    for k, (depth_range, depth_steps, shift_px, shift_steps) in enumerate(passes):
        scales, offsets = _grid(depth_range, depth_steps, shift_px, shift_steps)
        scales, shifts_x, shifts_y = scales * best_scale, offsets + best_shift[0], offsets + best_shift[1]
        costs = _costs(line, maps, scales, shifts_x, shifts_y, config, exact=not (coarse and k == 0))
        i = int(np.argmin(costs))
        a, b, c = np.unravel_index(i, (len(scales), len(shifts_x), len(shifts_y)))
        best_cost, best_scale, best_shift = float(costs[i]), float(scales[a]), np.array([shifts_x[b], shifts_y[c]])
    return best_scale, best_shift, best_cost


def _moved_pose(t, scale: float, shift, maps: EdgeMaps) -> np.ndarray:
    """t (mm) moved so the outline scales by `scale` and its centre shifts by `shift` window px."""
    Kw = maps.K_window
    centre = geometry.centre_from_translation(t, Kw) + shift
    return geometry.translation_from_centre_depth(centre, float(t[2]) / scale, Kw)


def pose_cost(mesh: RefineMesh, R, t, maps: EdgeMaps, config: RefineConfig) -> float:
    """The cost of one pose (lower is better; infinite where its outline is not in the window)."""
    line = outline(mesh, R, t, maps, config)
    return float("inf") if line is None else _pose_cost_of(line, maps, config)


def _pose_cost_of(line: Outline, maps: EdgeMaps, config: RefineConfig) -> float:
    return float(_costs(line, maps, np.ones(1), np.zeros(1), np.zeros(1), config)[0])


def _fit_translation(mesh, R, t, maps, config, coarse: bool, cost: float | None = None):
    """The best translation for rotation R from t (cost: t's, if known): search, redraw at the
    found pose, search again; each move kept only if the redrawn pose's cost is lower."""
    line = outline(mesh, R, t, maps, config)
    if line is None:
        return t, float("inf")
    if cost is None:
        cost = _pose_cost_of(line, maps, config)
    for i in range(config.redraws + 1):
        scale, shift, _ = _search(line, maps, config, coarse=coarse and i == 0)
        t_new = _moved_pose(t, scale, shift, maps)
        line_new = outline(mesh, R, t_new, maps, config)
        if line_new is None:
            break
        cost_new = _pose_cost_of(line_new, maps, config)
        if not cost_new < cost:
            break
        t, cost, line = t_new, cost_new, line_new
    return t, cost


def _axis_rotation(axis: int, degrees: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    M = np.eye(3)
    M[i, i], M[i, j], M[j, i], M[j, j] = c, -s, s, c
    return M


def _turned(mesh, R, t, cost: float, maps: EdgeMaps, config: RefineConfig):
    """(R, t, cost) after the local rotation search from a fitted pose: small rotations about the
    camera axes (rotation_steps_deg, at most two greedy moves per step), each with its best
    translation; the last pose's translation refitted with redraws."""
    local = dataclasses.replace(config, redraws=0)  # one search per rotation tried; the last fit redraws
    before = R, t, cost
    for step in config.rotation_steps_deg:
        for _ in range(2):
            moved = False
            for axis in range(3):
                for sign in (1.0, -1.0):
                    R_try = _axis_rotation(axis, sign * step) @ R
                    if config.quick_turns:
                        t_try, c_try = _quick_translation(mesh, R_try, t, maps, config)
                    else:
                        t_try, c_try = _fit_translation(mesh, R_try, t, maps, local, coarse=False)
                    if c_try < cost:
                        cost, R, t, moved = c_try, R_try, t_try, True
            if not moved:
                break
    if config.rotation_steps_deg:
        # A quick turn's cost is its moved outline's, not its redrawn pose's: measured anew.
        known = None if config.quick_turns else cost
        t, cost = _fit_translation(mesh, R, t, maps, config, coarse=False, cost=known)
    return (R, t, cost) if cost <= before[2] else before


def _quick_translation(mesh, R, t, maps: EdgeMaps, config: RefineConfig):
    """(t, cost) for a turned rotation: one fine grid around t (a small turn moves the best
    translation little), its cost that of the moved outline, not redrawn (~1 % of its size at
    LM-O's distances, docs/method.md)."""
    line = outline(mesh, R, t, maps, config)
    if line is None:
        return t, float("inf")
    scale, shift, cost = _search(line, maps, config, coarse=False, finest=False)
    return _moved_pose(t, scale, shift, maps), cost


@dataclass(frozen=True)
class Refined:
    """A refined pose: cam_R_m2c (3, 3), cam_t_m2c (3,) mm, its fit score and its start's."""

    R: np.ndarray
    t: np.ndarray
    score: float  # 1 - cost / truncate_px: 1 a perfect fit, 0 no outline point near an edge
    start_score: float  # the best starting pose's score
    hypothesis: int  # which start the refined pose came from


def refinement_window(box_xywh, mesh: RefineMesh, R, t, K, config: RefineConfig) -> tuple[float, float, float]:
    """The square window the fit runs in: centred on the box, `context` times the larger of the
    box's side and the start pose's projected extent (so a whole occluded object fits in it)."""
    x, y, w, h = (float(v) for v in box_xywh)
    side = max(w, h)
    X = mesh.points_Nx3 @ np.asarray(R).T + np.asarray(t)
    if np.all(X[:, 2] > 0):
        uv = X[:, :2] / X[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]
        side = max(side, float(np.max(uv.max(axis=0) - uv.min(axis=0))))
    side *= config.context
    return x + 0.5 * w - 0.5 * side, y + 0.5 * h - 0.5 * side, side


def score_from_cost(cost: float, config: RefineConfig) -> float:
    return 1.0 - cost / config.truncate_px


def refine_pose(
    image_HxWx3, box_xywh, K_3x3, mesh: RefineMesh, R_starts_Hx3x3, t_start_3, config: RefineConfig | None = None
) -> Refined:
    """The pose that best aligns the mesh's outline with the image's edges, from H starting
    rotations sharing one starting translation (mm), or each with its own (t_start (H, 3): a
    tracker's previous pose beside the read-outs'): each rotation gets its best translation
    (depth along the ray and a small shift from its own start), the best `refit_hypotheses` are
    refitted and the best `turned_hypotheses` of those turned by small rotations about the camera
    axes; the winner is turned again by `polish_steps_deg`. Never scores worse than the best start."""
    config = config or RefineConfig()
    K = np.asarray(K_3x3, np.float64).reshape(3, 3)
    starts = np.asarray(R_starts_Hx3x3, np.float64).reshape(-1, 3, 3)
    t_starts = np.asarray(t_start_3, np.float64)
    t_starts = np.broadcast_to(t_starts.reshape(3), (len(starts), 3)) if t_starts.size == 3 else t_starts
    box = np.asarray(box_xywh, np.float64).reshape(4)
    if t_starts.shape != (len(starts), 3):
        raise RefineError(f"starting translations: expected (3,) or ({len(starts)}, 3), got {t_starts.shape}")
    if not (np.all(np.isfinite(t_starts)) and np.all(t_starts[:, 2] > 0) and np.all(np.isfinite(starts))):
        raise RefineError(f"starting pose: expected finite rotations and t_z > 0 mm, got t {t_starts[0].tolist()}")
    t0 = t_starts[0]
    window = refinement_window(box, mesh, starts[0], t0, K, config)
    maps = edge_maps(image_HxWx3, window, K, config)
    k = config.window_size / window[2]
    box_window = np.array(
        [
            k * (box[0] - window[0] + 0.5) - 0.5,
            k * (box[1] - window[1] + 0.5) - 0.5,
            k * (box[0] + box[2] - window[0] + 0.5) - 0.5,
            k * (box[1] + box[3] - window[1] + 0.5) - 0.5,
        ]
    )
    if not maps.edges_SxS.any():  # nothing in the image to align with: the start stands
        return Refined(starts[0], t0, float("-inf"), float("-inf"), 0)
    Kw = maps.K_window
    maps = dataclasses.replace(maps, box_window=box_window)
    # Each start's centre shift is weighed from its own projected centre.
    maps_of = [dataclasses.replace(maps, start_centre=geometry.centre_from_translation(t_h, Kw)) for t_h in t_starts]
    start_costs = [pose_cost(mesh, R, t_h, m, config) for R, t_h, m in zip(starts, t_starts, maps_of)]
    best_start = int(np.argmin(start_costs))
    # Every hypothesis gets its translation from one outline (coarse and fine grids); the best
    # `refit_hypotheses` are redrawn and refitted; the best `turned_hypotheses` of those are turned a little.
    quick = dataclasses.replace(config, redraws=0)
    fits = []
    for h, R in enumerate(starts):
        t, c = _fit_translation(mesh, R, t_starts[h], maps_of[h], quick, coarse=True, cost=start_costs[h])
        fits.append((c, h, t))
    fits.sort(key=lambda fit: fit[:2])
    refits = []
    for c_h, h_h, t_h in fits[: config.refit_hypotheses]:
        t_h, c_h = _fit_translation(mesh, starts[h_h], t_h, maps_of[h_h], config, coarse=False, cost=c_h)
        refits.append((c_h, h_h, t_h))
    refits = [fit for fit in sorted(refits, key=lambda fit: fit[0]) if np.isfinite(fit[0])]  # stable: ties keep order
    if not refits:  # no outline anywhere in the window: keep the start
        return Refined(starts[best_start], t_starts[best_start], -np.inf, -np.inf, best_start)
    cost, R, t, h = float("inf"), None, None, best_start
    for c_h, h_h, t_h in refits[: config.turned_hypotheses]:
        R_h, t_h, c_h = _turned(mesh, starts[h_h], t_h, c_h, maps_of[h_h], config)
        if c_h < cost:
            cost, R, t, h = c_h, R_h, t_h, h_h
    if config.polish_steps_deg and np.isfinite(cost):
        # Finer turns of the winner alone: precision, not another basin.
        polish = dataclasses.replace(config, rotation_steps_deg=config.polish_steps_deg)
        R, t, cost = _turned(mesh, R, t, cost, maps_of[h], polish)
    start_cost = start_costs[best_start]
    if not cost < start_cost:
        start_score = score_from_cost(start_cost, config)
        return Refined(starts[best_start], t_starts[best_start], start_score, start_score, best_start)
    return Refined(R, t, score_from_cost(cost, config), score_from_cost(start_cost, config), h)
