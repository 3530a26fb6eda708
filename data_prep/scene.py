"""What a scene render is made of, as plain values: lights, unannotated meshes, object materials.

No pyrender here: scene layouts (data_prep.layouts, data_prep.rooms) build these without a GL
context; data_prep.render draws them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass(frozen=True)
class Light:
    """A light in the OpenCV camera frame: kind "directional" (shines along the pose's +z) or "point"."""

    kind: str
    colour: tuple[float, float, float]
    intensity: float  # pyrender units (directional: W/m^2-ish; point: candela-ish, scaled for mm below)
    pose_c: np.ndarray  # 4x4 in the OpenCV camera frame (mm)


@dataclass(frozen=True)
class Extra:
    """A mesh that is drawn but not annotated (distractor, support plane), posed in the camera frame."""

    mesh: trimesh.Trimesh
    pose_c: np.ndarray  # 4x4 model-to-camera (mm)


@dataclass(frozen=True)
class Material:
    """A scene render's surface of one object: vertex colours times tint, pyrender's PBR factors."""

    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # multiplies the vertex colours
    metallic: float = 0.2  # pyrender's default for vertex-coloured meshes
    roughness: float = 0.8  # the same
