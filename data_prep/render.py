"""The one place pyrender lives: reconstruction targets, object masks and synthetic scenes.

Frames and units: poses are BOP's (OpenCV camera: x right, y down, z forward; mm). pyrender's
camera is OpenGL's (looks down -z, y up), so the camera sits at the identity and every mesh or
light goes at diag(1, -1, -1, 1) @ [R | t]. K is OpenCV's, with pixel centres at integer
coordinates; OpenGL puts them at +0.5, hence the half pixel added to cx, cy below. Depth comes
back in mm, 0 where nothing was drawn.

pyrender binds a `pyrender.Mesh` to the GL context that first draws it, so the process keeps
ONE OffscreenRenderer (`_offscreen`) whose viewport is resized per call, and each Renderer
caches its pyrender meshes; all Renderers of a process share that context.

Targets are drawn with shaders/target_mesh.frag, pyrender's own fragment shader cut down to the
one directional light a target has, and scenes lit by directional lights only with
shaders/directional_mesh.frag, pyrender's without its point- and spot-light loops: the same
arithmetic (the same pixels as pyrender's stock shader, tested), 2.6x the targets per second on
Mesa's llvmpipe, which pays for a light loop even when it runs zero times.
"""

from __future__ import annotations

import contextlib
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from collections.abc import Mapping, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pyrender  # noqa: E402
import trimesh  # noqa: E402
from pyrender.shader_program import ShaderProgramCache  # noqa: E402

from cvmljax.bopkit import bop  # noqa: E402
from data_prep.scene import Extra, Light, Material  # noqa: E402

ZNEAR_MM = 10.0
ZFAR_MM = 10000.0
TARGET_LIGHT_INTENSITY = 5.0  # docs/method.md, Data and crops: one directional light of intensity 5 at the camera
VISIBLE_DEPTH_TOL_MM = 1.0  # same geometry, same z-buffer: a visible pixel matches to ~0.01 mm
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])

_OFFSCREEN: pyrender.OffscreenRenderer | None = None
SHADER_DIR = Path(__file__).resolve().parent / "shaders"


class _FragmentShaderCache(ShaderProgramCache):
    """pyrender's program cache with its mesh fragment shader swapped for one of ours (an
    absolute path: ShaderProgramCache joins it onto its own shader folder, which leaves it as is)."""

    def __init__(self, fragment_shader: Path):
        super().__init__()
        self.fragment_shader = str(fragment_shader)

    def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        if fragment_shader == "mesh.frag":
            fragment_shader = self.fragment_shader
        return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)


# One directional light and nothing else (targets); directional lights only (synthetic scenes).
_SHADER_FILES = {"target": SHADER_DIR / "target_mesh.frag", "directional": SHADER_DIR / "directional_mesh.frag"}
_SHADER_CACHES: dict[str, _FragmentShaderCache] = {}


class _OrderedScene(pyrender.Scene):
    """A pyrender.Scene that hands its lights and meshes to the renderer in insertion order.

    pyrender keeps nodes in sets, ordered by memory address: the lights' contributions were then
    summed in a different order from run to run, and a few pixels came out one level apart.
    Nodes are named by insertion index, and these views sort by it.
    """

    def add(self, obj, pose=None):
        return super().add(obj, name=f"{len(self.nodes):04d}", pose=pose)

    @property
    def light_nodes(self):
        return sorted(super().light_nodes, key=lambda n: n.name)

    @property
    def mesh_nodes(self):
        return sorted(self._mesh_nodes, key=lambda n: n.name)


def _offscreen(width: int, height: int) -> pyrender.OffscreenRenderer:
    """The process-wide OffscreenRenderer, resized to width x height px."""
    global _OFFSCREEN
    if _OFFSCREEN is None:
        _OFFSCREEN = pyrender.OffscreenRenderer(viewport_width=width, viewport_height=height)
    else:
        _OFFSCREEN.viewport_width = width
        _OFFSCREEN.viewport_height = height
    return _OFFSCREEN


def _render_with_shader(offscreen: pyrender.OffscreenRenderer, scene: pyrender.Scene, shader: str):
    """offscreen.render(scene), drawn with our fragment shader `shader` (a key of _SHADER_FILES)."""
    if shader not in _SHADER_CACHES:
        _SHADER_CACHES[shader] = _FragmentShaderCache(_SHADER_FILES[shader])
    gl_renderer = offscreen._renderer  # pyrender has no public hook for shaders
    stock, gl_renderer._program_cache = gl_renderer._program_cache, _SHADER_CACHES[shader]
    try:
        return offscreen.render(scene)
    finally:
        gl_renderer._program_cache = stock


def pose_matrix(cam_R_m2c, cam_t_m2c) -> np.ndarray:
    """4x4 model-to-camera transform [R | t] (t in mm)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(cam_R_m2c, np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(cam_t_m2c, np.float64).reshape(3)
    return T


def _camera(K, cx_shift: float = 0.0, cy_shift: float = 0.0) -> pyrender.IntrinsicsCamera:
    K = np.asarray(K, np.float64).reshape(3, 3)
    # +0.5: OpenCV pixel centres are integers, OpenGL's are half-integers.
    return pyrender.IntrinsicsCamera(
        fx=K[0, 0],
        fy=K[1, 1],
        cx=K[0, 2] + 0.5 + cx_shift,
        cy=K[1, 2] + 0.5 + cy_shift,
        znear=ZNEAR_MM,
        zfar=ZFAR_MM,
    )


def mask_bbox(mask_HxW: np.ndarray) -> tuple[int, int, int, int]:
    """[x, y, w, h] px of a mask, bop_toolkit's convention w = x_max - x_min; [-1]*4 if empty."""
    rows = np.flatnonzero(mask_HxW.any(axis=1))
    if rows.size == 0:
        return (-1, -1, -1, -1)
    cols = np.flatnonzero(mask_HxW.any(axis=0))
    return (int(cols[0]), int(rows[0]), int(cols[-1] - cols[0]), int(rows[-1] - rows[0]))


def as_trimesh(mesh) -> trimesh.Trimesh:
    """A trimesh with vertex colours from a trimesh or any object with vertices/faces/colors/normals."""
    if isinstance(mesh, trimesh.Trimesh):
        return mesh
    colors = getattr(mesh, "colors", None)
    out = trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices, np.float64),
        faces=np.asarray(mesh.faces, np.int64),
        vertex_normals=None if getattr(mesh, "normals", None) is None else np.asarray(mesh.normals),
        vertex_colors=None if colors is None else np.asarray(colors),
        process=False,
    )
    return out


@dataclass(frozen=True)
class ObjectMask:
    """An object rendered alone, on a canvas large enough to hold all of it."""

    mask: np.ndarray  # HxW bool, inside the image
    depth: np.ndarray  # HxW float32 mm, 0 off the object
    bbox_obj: tuple[
        int, int, int, int
    ]  # [x, y, w, h] px (w = x_max - x_min) of the whole silhouette; may leave the image
    px_count_all: int  # silhouette pixels, inside and outside the image


@dataclass(frozen=True)
class SceneRender:
    rgb: np.ndarray  # HxWx3 uint8, black where nothing was drawn
    depth: np.ndarray  # HxW float32 mm, 0 where nothing was drawn
    objects: tuple[ObjectMask, ...]  # one per annotated object, in input order
    masks_visib: np.ndarray  # NxHxW bool: the object's pixels not hidden by anything else


def srgb_vertex_colours(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A copy whose vertex colours are decoded from sRGB to linear (see Renderer.render_scene)."""
    out = mesh.copy()
    rgba = np.asarray(mesh.visual.vertex_colors, np.float64) / 255.0
    c = rgba[:, :3]
    rgba[:, :3] = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    out.visual.vertex_colors = np.round(rgba * 255.0).astype(np.uint8)
    return out


@contextlib.contextmanager
def _materials(renderer: Renderer, materials: Mapping[int, Material], srgb: bool):
    """Sets the cached meshes' material factors for one render and restores them afterwards."""
    saved = []
    try:
        for obj_id, material in materials.items():
            for primitive in renderer._mesh(obj_id, srgb).primitives:
                m = primitive.material
                saved.append((m, np.array(m.baseColorFactor), m.metallicFactor, m.roughnessFactor))
                m.baseColorFactor = np.array([*material.tint, 1.0])
                m.metallicFactor = float(material.metallic)
                m.roughnessFactor = float(material.roughness)
        yield
    finally:
        for m, colour, metallic, roughness in saved:
            m.baseColorFactor, m.metallicFactor, m.roughnessFactor = colour, metallic, roughness


class Renderer:
    """Renders the objects of `meshes` ({obj_id: PlyMesh or trimesh}, mm); one per process."""

    def __init__(self, meshes: Mapping[int, object]):
        self._trimeshes = {int(k): as_trimesh(v) for k, v in meshes.items()}
        self._meshes: dict[tuple[int, bool], pyrender.Mesh] = {}  # (obj_id, srgb) -> uploaded mesh
        self._vertices = {k: np.asarray(m.vertices, np.float64) for k, m in self._trimeshes.items()}

    @classmethod
    def from_models_dir(cls, models_dir: str | Path, obj_ids: Sequence[int] | None = None) -> Renderer:
        """Load obj_%06d.ply of a BOP models folder (all listed in models_info.json, or obj_ids)."""
        models_dir = Path(models_dir)
        if obj_ids is None:
            obj_ids = sorted(bop.load_models_info(models_dir / "models_info.json"))
        return cls({obj_id: bop.load_ply(models_dir / f"obj_{obj_id:06d}.ply") for obj_id in obj_ids})

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self._trimeshes)

    def vertices(self, obj_id: int) -> np.ndarray:
        return self._vertices[obj_id]

    def trimesh(self, obj_id: int) -> trimesh.Trimesh:
        return self._trimeshes[obj_id]

    def _mesh(self, obj_id: int, srgb: bool = False) -> pyrender.Mesh:
        if obj_id not in self._trimeshes:
            raise KeyError(f"object {obj_id} not loaded in this Renderer (has {self.obj_ids})")
        if (obj_id, srgb) not in self._meshes:
            mesh = self._trimeshes[obj_id]
            if srgb:
                mesh = srgb_vertex_colours(mesh)
            self._meshes[(obj_id, srgb)] = pyrender.Mesh.from_trimesh(mesh, smooth=True)
        return self._meshes[(obj_id, srgb)]

    def _add_objects(self, scene: pyrender.Scene, posed: Sequence[tuple[int, np.ndarray]], srgb: bool = False) -> None:
        """Add the posed objects [(obj_id, 4x4 model-to-camera)] to scene, plus every other cached
        mesh hidden: pyrender unbinds (and later re-uploads) any mesh missing from a scene."""
        wanted = {(obj_id, srgb) for obj_id, _ in posed}
        for obj_id, pose_c in posed:
            scene.add(self._mesh(obj_id, srgb), pose=CV_TO_GL @ pose_c)
        for key, mesh in self._meshes.items():
            mesh.is_visible = key in wanted
            if key not in wanted:
                scene.add(mesh, pose=np.eye(4))

    def render_target(
        self, obj_id: int, cam_R_m2c, cam_t_m2c, K, width: int, height: int, *, stock_shader: bool = False
    ) -> np.ndarray:
        """The reconstruction target: the object alone on black, one directional light of
        intensity 5 at the camera, smooth shading; uint8 height x width x 3. stock_shader: draw
        with pyrender's general fragment shader instead of the one-light copy (for comparison)."""
        scene = _OrderedScene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        self._add_objects(scene, [(obj_id, pose_matrix(cam_R_m2c, cam_t_m2c))])
        scene.add(_camera(K), pose=np.eye(4))
        scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=TARGET_LIGHT_INTENSITY), pose=np.eye(4))
        offscreen = _offscreen(width, height)
        rgb, _ = offscreen.render(scene) if stock_shader else _render_with_shader(offscreen, scene, "target")
        return np.ascontiguousarray(rgb[..., :3])

    def render_depth(self, obj_id: int, cam_R_m2c, cam_t_m2c, K, width: int, height: int) -> np.ndarray:
        """Depth of the object alone, float32 height x width mm (0 off the object)."""
        return self._depth_only(obj_id, pose_matrix(cam_R_m2c, cam_t_m2c), K, width, height)

    def _depth_only(self, obj_id, pose_c, K, width, height, cx_shift=0.0, cy_shift=0.0) -> np.ndarray:
        scene = _OrderedScene(bg_color=[0.0, 0.0, 0.0, 0.0])
        self._add_objects(scene, [(obj_id, pose_c)])
        scene.add(_camera(K, cx_shift, cy_shift), pose=np.eye(4))
        depth = _offscreen(width, height).render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
        return np.asarray(depth, np.float32)

    def object_mask(self, obj_id: int, cam_R_m2c, cam_t_m2c, K, width: int, height: int) -> ObjectMask:
        """The object alone: its in-image mask and depth, and its whole silhouette's box and area.

        Like bop_toolkit's calc_gt_info, the silhouette is measured on a canvas that covers all of
        it, also past the image border, so bbox_obj and px_count_all see truncated parts too. The
        canvas is the projected vertices' box (+2 px), not the whole image: far fewer pixels.
        """
        pose_c = pose_matrix(cam_R_m2c, cam_t_m2c)
        K = np.asarray(K, np.float64).reshape(3, 3)
        cam_pts = self._vertices[obj_id] @ pose_c[:3, :3].T + pose_c[:3, 3]
        z = np.maximum(cam_pts[:, 2], ZNEAR_MM)
        u = K[0, 0] * cam_pts[:, 0] / z + K[0, 2]
        v = K[1, 1] * cam_pts[:, 1] / z + K[1, 2]
        x0 = int(np.clip(np.floor(u.min()) - 2, -width, 2 * width - 1))
        y0 = int(np.clip(np.floor(v.min()) - 2, -height, 2 * height - 1))
        x1 = int(np.clip(np.ceil(u.max()) + 3, x0 + 1, 2 * width))
        y1 = int(np.clip(np.ceil(v.max()) + 3, y0 + 1, 2 * height))
        canvas = self._depth_only(obj_id, pose_c, K, x1 - x0, y1 - y0, cx_shift=-x0, cy_shift=-y0)
        silhouette = canvas > 0
        depth = np.zeros((height, width), np.float32)
        # Paste the part of the canvas that overlaps the image.
        ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
        if ix0 < ix1 and iy0 < iy1:
            depth[iy0:iy1, ix0:ix1] = canvas[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0]
        bbox = mask_bbox(silhouette)
        if bbox[0] >= 0:
            bbox = (bbox[0] + x0, bbox[1] + y0, bbox[2], bbox[3])
        return ObjectMask(mask=depth > 0, depth=depth, bbox_obj=bbox, px_count_all=int(silhouette.sum()))

    def render_scene(
        self,
        objects: Sequence[tuple[int, np.ndarray, np.ndarray]],
        K,
        width: int,
        height: int,
        *,
        lights: Sequence[Light],
        ambient: Sequence[float] = (0.2, 0.2, 0.2),
        extras: Sequence[Extra] = (),
        materials: Mapping[int, Material] | None = None,
        srgb_colours: bool = False,
        stock_shader: bool = False,
    ) -> SceneRender:
        """A scene of annotated objects [(obj_id, cam_R_m2c, cam_t_m2c mm)] and unannotated extras.

        rgb and depth see everything; each object also gets its alone-render (mask, bbox_obj,
        px_count_all) and its visible mask (alone depth == scene depth within 1 mm). Scenes lit by
        directional lights only are drawn with the directional-only shader (same pixels as
        pyrender's, stock_shader=True draws with pyrender's). materials: {obj_id: Material} for
        this render only (the cached meshes get their own material back afterwards, so targets
        never see it). srgb_colours: read the objects' vertex colours as sRGB, as photographs and
        textures are (pyrender takes vertex colours as linear and gamma-encodes its output, which
        turns a captured colour paler: (150, 55, 56) lit at 1 comes out (201, 120, 122)).
        """
        with _materials(self, materials or {}, srgb_colours):
            return self._render_scene(objects, K, width, height, lights, ambient, extras, srgb_colours, stock_shader)

    def _render_scene(self, objects, K, width, height, lights, ambient, extras, srgb, stock_shader) -> SceneRender:
        scene = _OrderedScene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=np.asarray(ambient, np.float64))
        self._add_objects(scene, [(obj_id, pose_matrix(R, t)) for obj_id, R, t in objects], srgb)
        for extra in extras:
            scene.add(pyrender.Mesh.from_trimesh(extra.mesh, smooth=False), pose=CV_TO_GL @ extra.pose_c)
        for light in lights:
            if light.kind == "directional":
                node = pyrender.DirectionalLight(color=np.asarray(light.colour), intensity=light.intensity)
            elif light.kind == "point":
                node = pyrender.PointLight(color=np.asarray(light.colour), intensity=light.intensity)
            else:
                raise ValueError(f"light kind {light.kind!r}: expected 'directional' or 'point'")
            # A light shines along its local -z in OpenGL; CV_TO_GL @ pose makes that the pose's +z.
            scene.add(node, pose=CV_TO_GL @ np.asarray(light.pose_c, np.float64) @ CV_TO_GL)
        scene.add(_camera(K), pose=np.eye(4))
        offscreen = _offscreen(width, height)
        if stock_shader or any(light.kind != "directional" for light in lights):
            rgb, depth = offscreen.render(scene)
        else:
            rgb, depth = _render_with_shader(offscreen, scene, "directional")
        depth = np.asarray(depth, np.float32)
        alone = tuple(self.object_mask(obj_id, R, t, K, width, height) for obj_id, R, t in objects)
        visib = (
            np.stack([m.mask & (np.abs(m.depth - depth) < VISIBLE_DEPTH_TOL_MM) for m in alone])
            if alone
            else np.zeros((0, height, width), bool)
        )
        return SceneRender(rgb=np.ascontiguousarray(rgb[..., :3]), depth=depth, objects=alone, masks_visib=visib)
