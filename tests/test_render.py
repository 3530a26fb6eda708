"""data_prep.render: frames (checked on real LM-O), targets, alone masks and scene visibility."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from cvmljax.bopkit import bop
from cvmljax.core.geometry import project_points
from data_prep.render import Renderer
from data_prep.scene import Extra, Light

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _cube(size=60.0):
    mesh = trimesh.creation.box(extents=(size, size, size))
    mesh.visual.vertex_colors = np.tile([200, 120, 40, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    return mesh


@pytest.fixture(scope="module")
def cubes():
    return Renderer({1: _cube(), 2: _cube(40.0)})


def test_lmo_meshes_at_gt_poses_land_on_the_gt_boxes(lmo_root):
    """The frame convention on real data: silhouettes at the GT poses vs scene_gt_info's bbox_obj."""
    scene = lmo_root / "test" / "000002"
    gt = bop.load_scene_gt(scene / "scene_gt.json")
    info = bop.load_scene_gt_info(scene / "scene_gt_info.json")
    cams = bop.load_scene_camera(scene / "scene_camera.json")
    renderer = Renderer.from_models_dir(lmo_root / "models")
    checked = 0
    for im_id in (3, 38):
        for pose, gi in zip(gt[im_id], info[im_id]):
            m = renderer.object_mask(pose.obj_id, pose.cam_R_m2c, pose.cam_t_m2c, cams[im_id].K, W, H)
            # bop_toolkit's renderer puts pixel centres half a pixel off OpenCV's: up to 1 px apart.
            np.testing.assert_allclose(m.bbox_obj, gi.bbox_obj, atol=2, err_msg=f"im {im_id} obj {pose.obj_id}")
            assert abs(m.px_count_all - gi.px_count_all) <= 0.03 * gi.px_count_all + 10
            checked += 1
    assert checked >= 10


def test_lmo_target_render_sits_on_the_real_object(lmo_root):
    """The coloured render must look like the photo where it lands (colour correlation)."""
    import cv2

    scene = lmo_root / "test" / "000002"
    gt = bop.load_scene_gt(scene / "scene_gt.json")
    cams = bop.load_scene_camera(scene / "scene_camera.json")
    photo = cv2.imread(str(scene / "rgb" / "000003.png"))[..., ::-1].astype(float)
    renderer = Renderer.from_models_dir(lmo_root / "models", [9])  # the yellow duck
    pose = next(p for p in gt[3] if p.obj_id == 9)
    rgb = renderer.render_target(9, pose.cam_R_m2c, pose.cam_t_m2c, cams[3].K, W, H)
    on = rgb.sum(axis=2) > 0
    shifted = np.roll(on, 25, axis=1)  # the same silhouette moved 25 px off the duck
    yellow = lambda img, sel: (img[sel][:, :2].mean(axis=1) - img[sel][:, 2]).mean()  # noqa: E731
    assert yellow(photo, on) > yellow(photo, shifted & ~on) + 30


def test_target_is_the_object_alone_on_black(cubes):
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    rgb = cubes.render_target(1, R, t, K, W, H)
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    silhouette = rgb.sum(axis=2) > 0
    assert silhouette.mean() > 0.01
    assert (rgb[0, 0] == 0).all() and (rgb[-1, -1] == 0).all()
    # Lit by the camera's light: the vertex colour's hue (orange 200:120:40, plus a little white
    # specular), shaded smoothly.
    centre = rgb[H // 2, W // 2].astype(float)
    assert centre[0] > centre[1] + 20 > centre[2] + 40
    assert len(np.unique(rgb[silhouette], axis=0)) > 10
    # A square viewport, other size: the renderer's viewport is resized, no stale framebuffer.
    small = cubes.render_target(1, R, t, K / np.array([[5.0], [5.0], [1.0]]), 128, 128)
    assert small.shape == (128, 128, 3)
    np.testing.assert_array_equal(cubes.render_target(1, R, t, K, W, H), rgb)


def test_cube_silhouette_matches_its_projection(cubes):
    R = trimesh.transformations.rotation_matrix(0.4, [1, 1, 0])[:3, :3]
    t = np.array([30.0, -20.0, 600.0])
    m = cubes.object_mask(1, R, t, K, W, H)
    uv = project_points(np.asarray(_cube().vertices), R, t, K)
    x, y, w, h = m.bbox_obj
    # A pixel is drawn when its centre (integer coordinates, OpenCV) is inside the projection:
    # the box lies inside the projected corners' range, short of it by under a pixel and a half
    # (a sharp corner may cover no pixel centre).
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    assert lo[0] - 1e-3 <= x <= lo[0] + 1.5 and hi[0] - 1.5 <= x + w <= hi[0] + 1e-3
    assert lo[1] - 1e-3 <= y <= lo[1] + 1.5 and hi[1] - 1.5 <= y + h <= hi[1] + 1e-3
    assert m.px_count_all == m.mask.sum()
    depth = m.depth[m.mask]
    corners_z = (np.asarray(_cube().vertices) @ R.T + t)[:, 2]
    assert corners_z.min() - 0.01 <= depth.min() and depth.max() <= corners_z.max() + 0.01


def test_truncated_object_keeps_its_whole_box(cubes):
    t = np.array([-330.0, 0.0, 600.0])  # centre left of the image border
    m = cubes.object_mask(1, np.eye(3), t, K, W, H)
    assert m.bbox_obj[0] < 0
    assert m.px_count_all > m.mask.sum() > 0
    # The same view in an image 700 px wider on the left holds all of it: same pixels, shifted.
    K_wide = K + np.array([[0.0, 0.0, 700.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    full = cubes.object_mask(1, np.eye(3), t, K_wide, W + 700, H)
    assert full.px_count_all == m.px_count_all == full.mask.sum()
    assert full.bbox_obj == (m.bbox_obj[0] + 700, *m.bbox_obj[1:])


def test_scene_visibility_from_depth(cubes):
    front = (2, np.eye(3), np.array([0.0, 0.0, 500.0]))
    back = (1, np.eye(3), np.array([20.0, 0.0, 800.0]))
    light = Light("directional", (1.0, 1.0, 1.0), 3.0, np.eye(4))
    out = cubes.render_scene([back, front], K, W, H, lights=[light])
    back_m, front_m = out.objects
    assert (out.masks_visib[1] == front_m.mask).all()  # nothing is in front of the front cube
    assert out.masks_visib[0].sum() < back_m.mask.sum()  # the back cube is partly hidden
    assert not (out.masks_visib[0] & front_m.mask).any()
    assert (out.masks_visib <= np.stack([back_m.mask, front_m.mask])).all()
    both = back_m.mask & front_m.mask
    np.testing.assert_allclose(out.depth[both], np.minimum(back_m.depth, front_m.depth)[both], atol=1e-3)
    # An unannotated extra hides the front cube entirely.
    wall_pose = np.eye(4)
    wall_pose[2, 3] = 300.0
    wall = Extra(trimesh.creation.box(extents=(400.0, 400.0, 1.0)), wall_pose)
    hidden = cubes.render_scene([front], K, W, H, lights=[light], extras=[wall])
    assert hidden.masks_visib.sum() == 0 and hidden.objects[0].mask.sum() > 0


def test_two_renderers_share_the_context():
    a, b = Renderer({1: _cube()}), Renderer({1: _cube(30.0)})
    t = np.array([0.0, 0.0, 500.0])
    big, small = a.object_mask(1, np.eye(3), t, K, W, H), b.object_mask(1, np.eye(3), t, K, W, H)
    assert big.px_count_all > 3 * small.px_count_all
    with pytest.raises(KeyError, match="not loaded"):
        a.render_target(7, np.eye(3), t, K, W, H)


def test_models_dir_renderer_reads_bop_models(tmp_path):
    from data_prep import objects

    objects.write_models(tmp_path, objects.builtin_objects(["mug"]))
    renderer = Renderer.from_models_dir(tmp_path / "models")
    assert renderer.obj_ids == [2]
    info = json.loads((tmp_path / "models" / "models_info.json").read_text())
    rgb = renderer.render_target(2, np.eye(3), np.array([0.0, 0.0, 600.0]), K, W, H)
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 20  # coloured and shaded
    assert info["2"]["diameter"] > 90


def _sphere_with_colours():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=50.0)
    v = np.asarray(sphere.vertices)
    sphere.visual.vertex_colors = np.c_[np.clip(127 + v / 50.0 * 120, 0, 255), np.full(len(v), 255)].astype(np.uint8)
    return sphere


def _assert_target_shader_matches_stock(mesh):
    renderer = Renderer({1: mesh})
    rng = np.random.default_rng(3)
    from scipy.spatial.transform import Rotation

    for R in Rotation.random(6, random_state=4).as_matrix():
        t = np.array([rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(350, 900)])
        f = 0.8 * t[2]  # a ~100 mm object spans ~80 of the 128 px
        Kw = np.array([[f, 0.0, 63.5], [0.0, f, 63.5], [0.0, 0.0, 1.0]])
        fast = renderer.render_target(1, R, t, Kw, 128, 128)
        stock = renderer.render_target(1, R, t, Kw, 128, 128, stock_shader=True)
        assert (stock > 0).any(axis=2).mean() > 0.05, "the object should fill part of the window"
        assert np.abs(fast.astype(int) - stock.astype(int)).max() <= 1


@pytest.mark.parametrize("make_mesh", [_cube, _sphere_with_colours], ids=["cube", "coloured sphere"])
def test_target_shader_draws_what_pyrenders_stock_shader_draws(make_mesh):
    """The one-light target shader is a speed-up only: the pixels of pyrender's general shader."""
    _assert_target_shader_matches_stock(make_mesh())


def test_target_shader_matches_stock_on_a_real_lmo_mesh(lmo_root):
    _assert_target_shader_matches_stock(bop.load_ply(lmo_root / "models" / "obj_000009.ply"))


def test_directional_scene_shader_draws_what_pyrenders_stock_shader_draws():
    """Synthetic scenes (vertex-coloured objects, a textured support, coloured directional lights,
    ambient) come out as pyrender's general shader draws them."""
    from PIL import Image

    renderer = Renderer({1: _cube(), 2: _sphere_with_colours()})
    rng = np.random.default_rng(5)
    plane = trimesh.Trimesh(
        [[-300, -300, 0], [300, -300, 0], [300, 300, 0], [-300, 300, 0]],
        [[0, 1, 2], [0, 2, 3]],
        visual=trimesh.visual.TextureVisuals(
            uv=[[0, 0], [1, 0], [1, 1], [0, 1]],
            image=Image.fromarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)),
        ),
        process=False,
    )
    plane_pose = np.eye(4)
    plane_pose[:3, :3] = _rot_x(150.0)
    plane_pose[2, 3] = 900.0
    tilt = np.eye(4)
    tilt[:3, :3] = _rot_x(200.0)
    lights = [Light("directional", (1.0, 0.8, 0.7), 4.0, tilt), Light("directional", (0.9, 0.9, 1.0), 1.5, np.eye(4))]
    objects = [(1, _rot_x(30.0), np.array([-60.0, 10.0, 700.0])), (2, _rot_x(-20.0), np.array([70.0, 0.0, 650.0]))]
    kwargs = dict(lights=lights, ambient=(0.2, 0.2, 0.2), extras=[Extra(plane, plane_pose)])
    fast = renderer.render_scene(objects, K, W, H, **kwargs)
    stock = renderer.render_scene(objects, K, W, H, stock_shader=True, **kwargs)
    assert (stock.rgb > 0).any(axis=2).mean() > 0.3, "the support should fill much of the frame"
    assert np.abs(fast.rgb.astype(int) - stock.rgb.astype(int)).max() <= 1
    np.testing.assert_array_equal(fast.masks_visib, stock.masks_visib)


def _rot_x(degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
