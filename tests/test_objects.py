"""Built-in procedural objects: topology, size, symmetries, colours and the BOP model files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from cvmljax.bopkit import bop
from data_prep import objects


@pytest.fixture(scope="module")
def builtins():
    return objects.builtin_objects()


def _rotation(axis, deg):
    return trimesh.transformations.rotation_matrix(np.deg2rad(deg), axis)


def test_six_objects_with_ids_names_and_genus_from_euler(builtins):
    assert [o.obj_id for o in builtins] == [1, 2, 3, 4, 5, 6]
    assert len({o.name for o in builtins}) == 6
    for o in builtins:
        mesh = o.mesh
        assert mesh.is_watertight and mesh.is_winding_consistent, o.name
        assert len(mesh.split(only_watertight=False)) == 1, o.name
        chi = len(mesh.vertices) - len(mesh.edges_unique) + len(mesh.faces)
        assert chi == 2 - 2 * o.genus, (o.name, chi)
        assert objects.genus_from_euler(mesh) == o.genus
    assert {o.genus for o in builtins} >= {0, 1, 2}


def test_sizes_like_linemod_and_centred(builtins):
    for o in builtins:
        v = np.asarray(o.mesh.vertices)
        diameter = objects.mesh_diameter(v)
        assert 90.0 <= diameter <= 250.0, (o.name, diameter)
        np.testing.assert_allclose(v.min(axis=0) + v.max(axis=0), 0.0, atol=1e-6)


def test_diameter_is_the_largest_vertex_distance():
    points = np.random.default_rng(0).normal(size=(1500, 3)) * [50.0, 20.0, 5.0]
    assert objects.mesh_diameter(points) == pytest.approx(pdist(points).max(), rel=1e-12)


_SURFACES: dict = {}


def _pose_mismatch(mesh: trimesh.Trimesh, T: np.ndarray) -> tuple[float, float]:
    """(max distance of moved vertices to the surface mm, mean colour difference at the nearest vertex).

    The surface is a dense sample (about 0.5 mm apart), so distances are exact to about that;
    2000 vertices stand for the mesh."""
    if id(mesh) not in _SURFACES:
        surface, _ = trimesh.sample.sample_surface(mesh, 150_000, seed=0)
        _SURFACES[id(mesh)] = (cKDTree(np.concatenate([surface, mesh.vertices])), cKDTree(mesh.vertices))
    surface_tree, vertex_tree = _SURFACES[id(mesh)]
    pick = np.random.default_rng(0).choice(len(mesh.vertices), min(2000, len(mesh.vertices)), replace=False)
    v = np.asarray(mesh.vertices)[pick]
    moved = v @ T[:3, :3].T + T[:3, 3]
    dist, _ = surface_tree.query(moved)
    _, nearest = vertex_tree.query(moved)
    rgb = mesh.visual.vertex_colors[:, :3].astype(float)
    return float(dist.max()), float(np.abs(rgb[nearest] - rgb[pick]).mean())


def test_declared_symmetries_map_shape_and_colours_onto_themselves(builtins):
    by_name = {o.name: o for o in builtins}
    crate = by_name["crate"]
    assert len(crate.symmetries_discrete) == 1 and not crate.symmetries_continuous
    S = np.array(crate.symmetries_discrete[0]).reshape(4, 4)
    dist, colour = _pose_mismatch(crate.mesh, S)
    assert dist < 1.0 and colour < 2.0
    bottle = by_name["bottle"]
    (sym,) = bottle.symmetries_continuous
    assert sym == {"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}
    for angle in (37.0, 123.0):
        dist, colour = _pose_mismatch(bottle.mesh, _rotation([0, 0, 1], angle))
        assert dist < 1.0 and colour == 0.0


def test_other_poses_are_distinguishable(builtins):
    # No rotation other than the declared symmetries maps shape and colours onto themselves.
    turns = [
        _rotation([0, 0, 1], 90),
        _rotation([0, 0, 1], 180),
        _rotation([1, 0, 0], 180),
        _rotation([0, 1, 0], 180),
        _rotation([1, 1, 0], 120),
    ]
    for o in builtins:
        if o.symmetries_continuous:
            continue
        declared = [np.array(s).reshape(4, 4) for s in o.symmetries_discrete]
        for T in turns:
            if any(np.allclose(T, S) for S in declared):
                continue
            dist, colour = _pose_mismatch(o.mesh, T)
            assert dist > 2.0 or colour > 10.0, (o.name, T.round(2).tolist(), dist, colour)


def test_objects_are_deterministic():
    a = objects.builtin_objects(["mug", "plate"])
    b = objects.builtin_objects(["plate", "mug"])
    for x, y in zip(a, b):
        assert objects.ply_bytes(x.mesh) == objects.ply_bytes(y.mesh)


def test_unknown_object_name_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown built-in object"):
        objects.builtin_objects(["teapot"])


def test_write_models_gives_bop_files(tmp_path, builtins):
    info = objects.write_models(tmp_path, builtins)
    for sub in ("models", "models_eval"):
        loaded = bop.load_models_info(tmp_path / sub / "models_info.json")
        assert sorted(loaded) == [1, 2, 3, 4, 5, 6]
        for o in builtins:
            ply = bop.load_ply(tmp_path / sub / f"obj_{o.obj_id:06d}.ply")
            mesh = o.mesh if sub == "models" else objects.eval_mesh(o.mesh)
            np.testing.assert_allclose(ply.vertices, mesh.vertices, atol=1e-4)  # float32 in the file
            assert ply.colors is not None and ply.normals is not None
            np.testing.assert_array_equal(ply.colors, mesh.visual.vertex_colors[:, :3])
            m = loaded[o.obj_id]
            assert m.diameter == pytest.approx(info[o.obj_id].diameter)
            # one models_info for both folders (as BOP's LM-O): that of the dense mesh
            tol = 1e-3 if sub == "models" else objects.EVAL_CELL_MM
            np.testing.assert_allclose(m.min_xyz, ply.vertices.min(axis=0), atol=tol)
            np.testing.assert_allclose(m.size_xyz, np.ptp(ply.vertices, axis=0), atol=2 * tol)
    header = (tmp_path / "models" / "obj_000001.ply").read_bytes()[:400]
    assert b"binary_little_endian" in header and b"red" in header and b"nx" in header
    raw = json.loads((tmp_path / "models" / "models_info.json").read_text())
    assert raw["4"]["symmetries_discrete"] == [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]
    assert raw["5"]["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    genus = json.loads((tmp_path / "models" / "objects_genus.json").read_text())
    assert genus["2"] == {"name": "mug", "genus": 1} and genus["3"] == {"name": "plate", "genus": 2}


def test_copy_models_from_a_bop_folder(tmp_path, lmo_root):
    info = objects.copy_models(lmo_root / "models", tmp_path, [1, 10])
    assert sorted(info) == [1, 10]
    assert len(info[10].symmetries_discrete) > 0  # eggbox keeps its symmetries
    for sub in ("models", "models_eval"):
        assert sorted(p.name for p in (tmp_path / sub).glob("*.ply")) == ["obj_000001.ply", "obj_000010.ply"]
    assert (tmp_path / "models_eval" / "obj_000001.ply").read_bytes() == (
        lmo_root / "models_eval" / "obj_000001.ply"
    ).read_bytes()
    with pytest.raises(ValueError, match="no object"):
        objects.copy_models(lmo_root / "models", tmp_path / "x", [3])


def test_models_eval_is_a_resampled_copy_of_the_surface(tmp_path):
    """models_eval keeps the surface (diameter within 2 %, every vertex near the dense mesh) with
    a BOP-like vertex count, which keeps ADD-S / MSSD affordable."""
    built = objects.builtin_objects()
    objects.write_models(tmp_path, built)
    for o in built:
        dense = bop.load_model_points(tmp_path / "models", o.obj_id)
        sparse = bop.load_model_points(tmp_path / "models_eval", o.obj_id)
        assert 1000 < len(sparse) < 0.4 * len(dense)
        assert objects.mesh_diameter(sparse) == pytest.approx(objects.mesh_diameter(dense), rel=0.02)
        gap, _ = cKDTree(dense).query(sparse)
        assert gap.max() < objects.EVAL_CELL_MM * np.sqrt(3)
        # and the dense surface is everywhere close to an evaluation vertex
        back, _ = cKDTree(sparse).query(dense)
        assert back.max() < 2 * objects.EVAL_CELL_MM * np.sqrt(3)
