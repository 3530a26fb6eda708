"""The room recipe's layouts, lights, materials and camera effects: pure NumPy, no GL context."""

from __future__ import annotations

import numpy as np
import pytest

from data_prep import layouts, objects, rooms
from data_prep.photos import PhotoBank, default_photo_paths

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def geo():
    return {o.obj_id: layouts.ObjectGeometry(np.asarray(o.mesh.vertices)) for o in objects.builtin_objects()}


@pytest.fixture(scope="module")
def bank():
    if not default_photo_paths():
        pytest.skip("scikit-image's bundled photos are not installed")
    return PhotoBank.default()


def test_room_layouts_keep_objects_upright_on_the_floor_in_view_and_apart(geo, bank):
    rng = np.random.default_rng(0)
    seen = 0
    for _ in range(40):
        ids = [int(i) for i in rng.choice(sorted(geo), 4, replace=False)]
        layout = rooms.room_layout(rng, geo, ids, K, bank=bank, pool=[])
        T_w2c = layout.extras[0].pose_c  # the floor is posed by the world-to-camera transform
        np.testing.assert_allclose(T_w2c[:3, :3], layout.R_w2c)
        placed = []
        for obj_id, R, t in layout.objects:
            seen += 1
            R_m2w = layout.R_w2c.T @ R
            np.testing.assert_allclose(R_m2w[:, 2], [0, 0, 1], atol=1e-9)  # model +z is world up
            p_w = layout.R_w2c.T @ (t - T_w2c[:3, 3])
            assert p_w[2] + geo[obj_id].min_z == pytest.approx(0.5)  # standing on the floor z = 0
            assert layouts.TRAIN_DEPTH_MM[0] <= t[2] <= layouts.TRAIN_DEPTH_MM[1]
            u, v = layouts.project(K, t)
            assert 20 <= u <= layouts.WIDTH - 20 and 20 <= v <= layouts.HEIGHT - 20
            placed.append((obj_id, p_w))
        for i, (oi, pi) in enumerate(placed):  # footprints (discs of radius_xy) do not intersect
            for oj, pj in placed[i + 1 :]:
                assert np.linalg.norm((pi - pj)[:2]) >= geo[oi].radius_xy + geo[oj].radius_xy + 1.9
        assert len(layout.extras) >= 5  # floor and four walls, then distractors
    assert seen > 60


def test_camera_within_the_recipe_ranges():
    rng = np.random.default_rng(1)
    target = np.array([10.0, -20.0, 30.0])
    elevations, distances, rolls = [], [], []
    for _ in range(2000):
        T, view = rooms.camera_pose(rng, target)
        cam_w = -T[:3, :3].T @ T[:3, 3]
        d = cam_w - target
        distances.append(np.linalg.norm(d))
        elevations.append(np.degrees(np.arcsin(d[2] / np.linalg.norm(d))))
        z_c = T[:3, :3] @ (target - cam_w)  # the target lies on the optical axis
        np.testing.assert_allclose(z_c[:2], 0, atol=1e-6)
        up_c = T[:3, :3] @ np.array([0.0, 0.0, 1.0])  # world up in the camera; roll turns it about z
        rolls.append(np.degrees(np.arctan2(up_c[0], -up_c[1])))
    assert rooms.TRAIN_DEPTH_MM[0] <= min(distances) and max(distances) <= rooms.TRAIN_DEPTH_MM[1]
    assert rooms.ELEVATION_DEG[0] - 1e-6 <= min(elevations) and max(elevations) <= rooms.ELEVATION_DEG[1] + 1e-6
    assert max(np.abs(rolls)) <= rooms.ROLL_DEG_MAX + 1e-6 and max(np.abs(rolls)) > 30


def test_room_meshes_face_the_inside(bank):
    rng = np.random.default_rng(2)
    meshes = rooms.room_meshes(rng, bank)
    assert len(meshes) == 5
    np.testing.assert_allclose(meshes[0].face_normals, [[0, 0, 1]] * 2, atol=1e-9)  # floor faces up
    for wall in meshes[1:]:
        centre = wall.vertices.mean(axis=0)
        inwards = -centre[:2] / np.linalg.norm(centre[:2])
        np.testing.assert_allclose(wall.face_normals[:, :2], [inwards] * 2, atol=1e-9)


def test_lights_materials_and_camera_effects_in_range():
    rng = np.random.default_rng(3)
    R = np.eye(3)
    for _ in range(200):
        ambient, lights = rooms.room_lights(rng, R)
        assert all(0.09 <= a <= 0.39 for a in ambient) and len(lights) == 3
        assert all(0.5 <= c <= 1.0 for c in lights[0].colour)
        m = rooms.random_materials(rng, [1, 1, 2])
        assert sorted(m) == [1, 2]
        for mat in m.values():
            assert all(0.85 <= t <= 1.15 for t in mat.tint) and 0 <= mat.metallic <= 0.3
            assert 0.15 <= mat.roughness <= 0.9
    img = np.full((48, 64, 3), 120, np.uint8)
    qualities = set()
    outs = []
    for _ in range(50):
        out, q = rooms.camera_effects(rng, img)
        assert out.shape == img.shape and out.dtype == np.uint8
        qualities.add(q)
        outs.append(out.mean())
    assert min(qualities) >= 70 and max(qualities) <= 95 and len(qualities) > 5
    assert np.std(outs) > 5  # exposure and white balance vary from image to image


def test_room_layouts_are_deterministic(geo, bank):
    a = rooms.room_layout(np.random.default_rng(5), geo, [1, 2, 3], K, bank=bank, pool=[])
    b = rooms.room_layout(np.random.default_rng(5), geo, [1, 2, 3], K, bank=bank, pool=[])
    assert [(o, R.tolist(), t.tolist()) for o, R, t in a.objects] == [
        (o, R.tolist(), t.tolist()) for o, R, t in b.objects
    ]
    assert len(a.extras) == len(b.extras)
    for ea, eb in zip(a.extras, b.extras):
        np.testing.assert_array_equal(ea.mesh.vertices, eb.mesh.vertices)
        np.testing.assert_array_equal(ea.pose_c, eb.pose_c)
