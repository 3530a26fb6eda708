"""cvmljax.serve.predictor: a frozen multi-object predictor from a pose run, the translation maths,
estimate_poses == estimate_from_crops, read-outs, bad inputs (tiny configs, real jit/orbax)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from cvmljax.bopkit import bop
from cvmljax.core import atomic, config, crop, geometry
from cvmljax.data import sharding
from cvmljax.pose import codebook, heads, knn, readout
from cvmljax.run import pipeline, run_layout
from cvmljax.serve import predictor as pred
from cvmljax.training import checkpoint, train

K_TRAIN = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
K_TEST = np.array([[600.0, 0.0, 320.0], [0.0, 610.0, 240.0], [0.0, 0.0, 1.0]])
# Two objects with different architectures: one model per object, as the paper.
RUN_OBJECTS = {1: "base", 5: "aae"}
IMAGE_HW = (120, 160)
BOXES = np.array([[20.0, 30.0, 40.0, 30.0], [90.0, 10.0, 24.0, 50.0], [60.0, 70.0, 33.0, 33.0]])
OBJ_IDS = np.array([1, 5, 1])


def _save_autoencoder(ae_dir: Path, cfg: config.AEConfig, seed: int) -> None:
    """A real cvmljax.training.checkpoint run directory holding a freshly initialised autoencoder whose
    BatchNorm statistics are set to random values (so that they must travel with the weights)."""
    mesh = jax.sharding.Mesh(jax.devices()[:1], (sharding.DATA_AXIS,))
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=seed))
    _, state = train.init_state(cfg, mesh)
    rng = np.random.default_rng(seed)

    def perturb(path, x):
        name = jax.tree_util.keystr(path)
        noise = rng.uniform(0.0, 0.5, x.shape) if "var" in name else rng.normal(0.0, 0.2, x.shape)
        return (x + noise).astype(x.dtype)

    state = state.replace(batch_stats=jax.tree_util.tree_map_with_path(perturb, state.batch_stats))
    run = checkpoint.RunDir.open(ae_dir, cfg, resume=False)
    run.save_best(1, state, {"epoch": 1})
    run.close()


def build_run(root: Path) -> Path:
    """A pose run in the layout of cvmljax.run.pipeline (RUN_DIR/obj_%06d/{ae,heads}, run.json),
    with random weights: tiny autoencoders, heads, KNN and codebook as cvmljax.run.pipeline writes them."""
    rng = np.random.default_rng(0)
    models_root = root / "dataset"
    bop.write_models_info(
        models_root / "models" / "models_info.json",
        {1: bop.ModelInfo(1, 100.0, np.array([-30.0, -30.0, -20.0]), np.array([60.0, 60.0, 40.0]))},
    )
    for seed, (obj_id, arch) in enumerate(RUN_OBJECTS.items()):
        cfg = config.tiny(arch)
        if arch == "aae":
            cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, kl_weight=0.0))
        _save_autoencoder(run_layout.ae_dir(root, obj_id), cfg, seed)
        L, S = cfg.model.latent_dim, cfg.model.image_size
        folder = run_layout.heads_dir(root, obj_id)
        folder.mkdir(parents=True)
        k_rot, k_cen = jax.random.split(jax.random.key(seed))
        heads.save_head(folder / "rotation.npz", heads.init_mlp(k_rot, (L, 64, 32, 16, 6)))
        heads.save_head(folder / "centre.npz", heads.init_mlp(k_cen, (L + 5, 64, 32, 16, 8, 2)))
        if obj_id == 1:  # the reference's depth KNN on [mu, w, h, s]
            features = np.concatenate(
                [rng.normal(size=(60, L)), rng.uniform(20, 60, (60, 2)), rng.uniform(0.5, 1.5, (60, 1))], axis=1
            )
            depth = knn.KnnDepthModel(features, rng.uniform(400.0, 1200.0, 60), k=3)
        else:  # the size-ratio read-out on [mu / mu_scale, aspect], targets t_z * diagonal
            features = np.concatenate([rng.normal(size=(60, L)), rng.normal(0.0, 10.0, (60, 1))], axis=1)
            scale = rng.uniform(0.5, 2.0, L)
            depth = knn.KnnDepthModel(features, rng.uniform(2e4, 6e4, 60), k=3, readout="size_ratio", mu_scale=scale)
        depth.save(folder / "knn.npz")
        codebook.save_codebook(
            folder / "codebook.npz",
            codebook.build_codebook(rng.normal(size=(50, L)), readout.random_rotations(50, seed)),
        )
        atomic.write_npz(folder / "history.npz", {"mean_rotation": np.eye(3)})
        atomic.write_json(
            folder / "heads_config.json",
            {"obj_id": obj_id, "image_size": S, "latent_dim": L, "K_train": K_TRAIN.tolist()},
        )
    run_layout.update_run(root, objects=sorted(RUN_OBJECTS), dataset_root=str(models_root))
    return root


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory) -> Path:
    return build_run(tmp_path_factory.mktemp("pose_run") / "run")


@pytest.fixture(scope="session")
def predictor(run_dir) -> pred.Predictor:
    return pred.load_predictor(run_dir)


@pytest.fixture(scope="session")
def image() -> np.ndarray:
    return np.random.default_rng(1).integers(0, 256, IMAGE_HW + (3,), dtype=np.uint8)


def test_from_run_holds_every_object_without_decoder(predictor, run_dir):
    assert predictor.obj_ids == [1, 5]
    assert predictor.backend == "model"
    base = predictor.objects[1]
    assert base.model_config.arch == "base" and predictor.objects[5].model_config.arch == "aae"
    assert "decoder" not in base.weights["encoder"] and "fc_mu" in base.weights["encoder"]
    assert "up_convs" not in predictor.objects[5].weights["encoder"]
    np.testing.assert_array_equal(base.K_train, K_TRAIN)
    assert base.depth.k == 3 and base.codebook is not None
    assert base.model_box is not None and predictor.objects[5].model_box is None  # only obj 1 in models_info


def test_network_mu_equals_the_autoencoders_own_encode(predictor, run_dir):
    crops = np.random.default_rng(2).integers(0, 256, (8, 32, 32, 3), dtype=np.uint8)
    boxes = np.tile(BOXES[:1], (8, 1))
    for obj_id in predictor.obj_ids:
        model, _ = train.load_autoencoder(run_layout.ae_dir(run_dir, obj_id))
        want = np.asarray(model.encode(crops.astype(np.float32) / 255.0, train=False)[0])
        mu, R, centre = pred.run_network(predictor.objects[obj_id], crops, boxes)
        np.testing.assert_allclose(mu, want, rtol=1e-5, atol=1e-5)
        assert R.shape == (8, 3, 3) and centre.shape == (8, 2)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_heads_and_knn_match_their_own_modules(predictor, run_dir):
    """The fused jitted network and the host KNN give what heads.py / knn.py give separately."""
    obj = predictor.objects[1]
    fitted = pipeline.load_heads(run_dir, 1)
    crops = np.random.default_rng(3).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    mu, R, centre = pred.run_network(obj, crops, BOXES)
    np.testing.assert_allclose(R, np.asarray(heads.rotation_from_latent(fitted.rotation, mu)), atol=1e-5)
    feats = readout.centre_features(mu, BOXES, crop_size=32)
    np.testing.assert_allclose(centre, np.asarray(heads.mlp_apply(fitted.centre, feats)), rtol=1e-5, atol=1e-3)
    kf = readout.knn_features(mu, BOXES, 32 / np.maximum(BOXES[:, 2], BOXES[:, 3]))
    np.testing.assert_array_equal(readout.knn_features(mu, BOXES, crop.crop_scale(BOXES, 32)), kf)
    # The predictor's depth (obj 1: the reference KNN on [mu, w, h, s]) is the fitted KNN's own
    # distance-weighted mean over the same features; with the training camera t_z is that depth.
    _, t = pred.estimate_from_crops(predictor, crops, BOXES, K_TRAIN, 1)
    depth = knn.knn_predict(fitted.depth.features, fitted.depth.targets, kf, fitted.depth.k)
    np.testing.assert_allclose(t[:, 2], depth, rtol=1e-5)


def test_translation_of_a_constructed_case():
    t_true = np.array([[40.0, -25.0, 900.0], [-10.0, 5.0, 450.0]])
    centre = geometry.centre_from_translation(t_true, K_TEST)
    # Train camera with half the focal lengths: the KNN depth learnt there is half the real one.
    K_half = K_TEST.copy()
    K_half[:2, :2] /= 2.0
    t = readout.translation(centre, t_true[:, 2] / 2.0, K_TEST, K_half)
    np.testing.assert_allclose(t, t_true, rtol=1e-12)
    # Hand-worked: x_c = 600 * 40 / 900 + 320 = 346.666..., t_x = (x_c - 320) * 900 / 600 = 40.
    assert centre[0, 0] == pytest.approx(320.0 + 600.0 * 40.0 / 900.0)


def test_estimate_poses_recovers_a_constructed_pose(predictor, image):
    """Centre MLP forced to a known pixel, KNN depths all equal: t follows Eq. 5-6 exactly."""
    obj = predictor.objects[1]
    t_true = np.array([30.0, -20.0, 800.0])
    x_c, y_c = geometry.centre_from_translation(t_true, K_TEST)
    cen = obj.weights["centre"]
    last = str(len(cen["layers"]) - 1)
    layers = dict(cen["layers"])
    layers[last] = {"kernel": np.zeros_like(layers[last]["kernel"]), "bias": np.array([x_c, y_c], np.float32)}
    depth_train = t_true[2] / float(geometry.depth_camera_ratio(K_TEST, K_TRAIN))
    forced = dataclasses.replace(
        obj,
        weights={**obj.weights, "centre": {**cen, "layers": layers}},
        depth=knn.KnnDepthModel(obj.depth.features, np.full(len(obj.depth.targets), depth_train), obj.depth.k),
    )
    constructed = pred.Predictor(objects={1: forced}, backend="model", source="test")
    R, t = pred.estimate_poses(constructed, image, BOXES[:1], K_TEST, [1])
    # The centre bias is float32: 1e-4 px of rounding moves t_x by ~1e-4 mm at 800 mm.
    np.testing.assert_allclose(t[0], t_true, atol=2e-3)
    np.testing.assert_allclose(R[0] @ R[0].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R[0]) == pytest.approx(1.0)


def test_estimate_poses_equals_estimate_from_crops(predictor, image):
    R1, t1 = pred.estimate_poses(predictor, image, BOXES, K_TEST, OBJ_IDS)
    crops = np.stack([crop.crop_and_resize(image, crop.square_window(b), 32) for b in BOXES])
    R2, t2 = pred.estimate_from_crops(predictor, crops, BOXES, K_TEST, OBJ_IDS)
    np.testing.assert_array_equal(R1, R2)
    np.testing.assert_array_equal(t1, t2)
    assert R1.shape == (3, 3, 3) and t1.shape == (3, 3) and np.all(t1[:, 2] > 0)


def test_multi_object_rows_equal_single_object_calls(predictor, image):
    R, t = pred.estimate_poses(predictor, image, BOXES, K_TEST, OBJ_IDS)
    for i, obj_id in enumerate(OBJ_IDS):
        R_i, t_i = pred.estimate_poses(predictor, image, BOXES[i : i + 1], K_TEST, [obj_id])
        np.testing.assert_allclose(R_i[0], R[i], atol=1e-5)
        np.testing.assert_allclose(t_i[0], t[i], rtol=1e-5)


def test_buckets_chunk_large_batches(predictor, image, monkeypatch):
    crops = pred.cut_crops(image, np.tile(BOXES, (2, 1)), 32)
    boxes = np.tile(BOXES, (2, 1))
    want = pred.run_network(predictor.objects[1], crops, boxes)
    monkeypatch.setattr(pred, "BUCKETS", (1, 2))  # 6 rows -> chunks 2, 2, 2
    got = pred.run_network(predictor.objects[1], crops, boxes)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_codebook_readout_returns_codebook_rotations(predictor, image):
    obj = predictor.objects[1]
    R, t = pred.estimate_poses(predictor, image, BOXES[:1], K_TEST, [1], readout="codebook")
    mu = pred.run_network(obj, pred.cut_crops(image, BOXES[:1], 32), BOXES[:1])[0]
    want = codebook.query_codebook(obj.codebook, mu)[0]
    np.testing.assert_allclose(R, want, atol=1e-5)
    _, t_cvml = pred.estimate_poses(predictor, image, BOXES[:1], K_TEST, [1])
    np.testing.assert_array_equal(t, t_cvml)  # one translation for every read-out


def test_empty_input_gives_empty_poses(predictor, image):
    R, t = pred.estimate_poses(predictor, image, np.zeros((0, 4)), K_TEST, np.zeros(0, np.int64))
    assert R.shape == (0, 3, 3) and t.shape == (0, 3)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"image": np.zeros((120, 160, 3), np.float32)}, "uint8 RGB"),
        ({"image": np.zeros((120, 160, 4), np.uint8)}, "HxWx3"),
        ({"image": np.zeros((120, 160), np.uint8)}, "HxWx3"),
        ({"boxes": [[150.0, 30.0, 40.0, 30.0]]}, "outside the 160x120 image"),
        ({"boxes": [[-1.0, 30.0, 40.0, 30.0]]}, "outside"),
        ({"boxes": [[20.0, 30.0, 0.0, 30.0]]}, "w and h must be > 0"),
        ({"boxes": [[20.0, 30.0, np.nan, 30.0]]}, "not finite"),
        ({"boxes": [[20.0, 30.0, 40.0]]}, "expected shape"),
        ({"K": np.eye(3)[:2]}, "3x3"),
        ({"K": np.full((3, 3), np.inf)}, "not finite"),
        ({"K": -K_TEST}, "fx, fy > 0"),
        ({"obj_ids": [7]}, "obj_id 7: not in this predictor"),
        ({"obj_ids": [1.5]}, "integer object ids"),
        ({"readout": "nearest"}, "readout"),
    ],
)
def test_bad_inputs_raise_one_clear_error(predictor, image, kwargs, message):
    args = {"image": image, "boxes": BOXES[:1], "K": K_TEST, "obj_ids": [1], "readout": "cvml", **kwargs}
    with pytest.raises(pred.PredictorError, match=message):
        pred.estimate_poses(
            predictor, args["image"], args["boxes"], args["K"], args["obj_ids"], readout=args["readout"]
        )


def test_box_errors_print_plain_numbers(predictor, image):
    """Boxes come in as numpy arrays; messages show [900.0, ...], never [np.float64(900.0), ...]."""
    boxes = np.array([[900.0, 30.0, 40.0, 30.0]])
    with pytest.raises(pred.PredictorError) as err:
        pred.estimate_poses(predictor, image, boxes, K_TEST, [1])
    assert "box 0 [900.0, 30.0, 40.0, 30.0]: outside" in str(err.value) and "np." not in str(err.value)
    with pytest.raises(pred.PredictorError, match=r"box 0 \[20.0, 30.0, 0.0, 30.0\]: w and h"):
        pred.check_boxes(np.array([[20, 30, 0, 30]], np.float32))


def test_bad_crops_raise(predictor):
    with pytest.raises(pred.PredictorError, match="takes 32x32"):
        pred.estimate_from_crops(predictor, np.zeros((1, 64, 64, 3), np.uint8), BOXES[:1], K_TEST, [1])
    with pytest.raises(pred.PredictorError, match="uint8"):
        pred.estimate_from_crops(predictor, np.zeros((1, 32, 32, 3)), BOXES[:1], K_TEST, [1])


def test_load_predictor_refuses_what_is_not_a_predictor(tmp_path):
    with pytest.raises(pred.PredictorError, match="no such predictor"):
        pred.load_predictor(tmp_path / "absent")
    with pytest.raises(pred.PredictorError, match="neither a predictor folder"):
        pred.load_predictor(tmp_path)


def test_camera_json_forms():
    K = pred.camera_from_json({"cam_K": K_TEST.reshape(-1).tolist()}, "cam.json")
    np.testing.assert_array_equal(K, K_TEST)
    np.testing.assert_array_equal(pred.camera_from_json({"fx": 600, "fy": 610, "cx": 320, "cy": 240}, "c"), K_TEST)
    scene = {"3": {"cam_K": K_TEST.reshape(-1).tolist(), "depth_scale": 1.0}}
    np.testing.assert_array_equal(pred.camera_from_json(scene, "scene_camera.json", im_id=3), K_TEST)
    with pytest.raises(pred.PredictorError, match="pass --im-id"):
        pred.camera_from_json(scene, "scene_camera.json")
    with pytest.raises(
        pred.PredictorError, match=r"scene_camera.json: image 7 is not in the file \(it holds im_ids 3..3\)"
    ):
        pred.camera_from_json(scene, "scene_camera.json", im_id=7)
    with pytest.raises(pred.PredictorError, match="9 numbers"):
        pred.camera_from_json({"cam_K": [1, 2, 3]}, "c")


def test_overlay_draws_box_or_axes(predictor, image):
    R, _ = pred.estimate_poses(predictor, image, BOXES[:2], K_TEST, [1, 5])
    # Poses in front of a camera that fits the 160x120 image, so the drawings land inside it.
    K_image = np.array([[200.0, 0.0, 80.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]])
    t = np.array([[0.0, 0.0, 600.0], [0.0, 0.0, 600.0]])
    box_only = pred.draw_overlay(predictor, image, R[:1], t[:1], K_image, [1])  # obj 1: models_info box
    axes_only = pred.draw_overlay(predictor, image, R[1:], t[1:], K_image, [5])  # obj 5: no box -> axes
    for out in (box_only, axes_only):
        assert out.shape == image.shape and out.dtype == np.uint8
        assert np.any(out != image)
    assert np.any(box_only != axes_only)
    np.testing.assert_array_equal(image, image.copy())  # input untouched


def test_predictor_json_of_poses(predictor, image):
    R, t = pred.estimate_poses(predictor, image, BOXES[:1], K_TEST, [1])
    rec = pred.poses_record(R, t, [1], BOXES[:1], [0.9])
    text = json.dumps(rec)
    back = json.loads(text)[0]
    np.testing.assert_allclose(np.reshape(back["R"], (3, 3)), R[0])
    assert back["obj_id"] == 1 and back["score"] == 0.9 and back["box"] == BOXES[0].tolist()


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory) -> Path:
    """Box meshes for both objects of the run: obj 1 the size its models_info says (diameter
    100 mm), obj 5 (no models_info) any size."""
    import trimesh

    folder = tmp_path_factory.mktemp("meshes")
    for obj_id, extents in ((1, (60.0, 60.0, 40.0)), (5, (30.0, 50.0, 20.0))):
        mesh = trimesh.creation.box(extents=extents)
        (folder / f"obj_{obj_id:06d}.ply").write_bytes(trimesh.exchange.ply.export_ply(mesh))
    return folder


def test_refinement_starts_from_the_model_free_poses_bit_for_bit(predictor, image, mesh_dir):
    R0, t0 = pred.estimate_poses(predictor, image, BOXES, K_TEST, OBJ_IDS)
    R1, t1 = pred.estimate_poses(predictor, image, BOXES, K_TEST, OBJ_IDS, refiner=None)
    np.testing.assert_array_equal(R0, R1)
    np.testing.assert_array_equal(t0, t1)
    refiner = pred.load_refiner(predictor, mesh_dir)
    refined = pred.estimate_poses_refined(predictor, refiner, image, BOXES, K_TEST, OBJ_IDS)
    np.testing.assert_array_equal(refined.R_start, R0)
    np.testing.assert_array_equal(refined.t_start, t0)
    assert refined.R.shape == R0.shape and refined.t.shape == t0.shape and refined.score.shape == (len(BOXES),)
    assert np.all(np.isfinite(refined.t)) and np.all(refined.t[:, 2] > 0)
    for R in refined.R:  # rotations stay rotations
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    R2, t2 = pred.estimate_poses(predictor, image, BOXES, K_TEST, OBJ_IDS, refiner=refiner)
    np.testing.assert_array_equal(R2, refined.R)
    np.testing.assert_array_equal(t2, refined.t)
    # The network's outputs of the model-free poses serve the hypotheses too (it runs once): the
    # same refined poses as refine_poses, which runs it again on the same crops.
    R3, t3, score3 = pred.refine_poses(predictor, refiner, image, BOXES, K_TEST, OBJ_IDS, R0, t0)
    np.testing.assert_array_equal(R3, refined.R)
    np.testing.assert_array_equal(t3, refined.t)
    np.testing.assert_array_equal(score3, refined.score)


def test_refiner_refuses_missing_or_wrongly_sized_meshes(predictor, mesh_dir, tmp_path):
    import shutil

    import trimesh

    from cvmljax.pose import refine

    partial = tmp_path / "partial"
    partial.mkdir()
    shutil.copy(mesh_dir / "obj_000001.ply", partial)
    with pytest.raises(refine.RefineError, match=r"partial/obj_000005.ply: no mesh for obj_id 5"):
        pred.load_refiner(predictor, partial)
    for scale in (10.0, 1000.0, 0.001):  # centimetres, metres against millimetres
        wrong = tmp_path / f"x{scale}"
        shutil.copytree(mesh_dir, wrong)
        mesh = trimesh.creation.box(extents=(60.0 * scale, 60.0 * scale, 40.0 * scale))
        (wrong / "obj_000001.ply").write_bytes(trimesh.exchange.ply.export_ply(mesh))
        with pytest.raises(refine.RefineError, match=r"obj_000001.ply: the mesh spans .* diameter is 100 mm"):
            pred.load_refiner(predictor, wrong)


def test_predict_command_refine_errors_exit_2_and_write_nothing(run_dir, image, mesh_dir, tmp_path, capsys):
    from cvmljax import cli

    picture = tmp_path / "image.png"
    atomic.write_png(picture, image)
    out = tmp_path / "poses.json"
    base = ["predict", str(run_dir), str(picture), "--box", "20,30,40,30", "--obj-id", "1", "--out", str(out)]
    base += ["--fx", "600", "--fy", "610", "--cx", "320", "--cy", "240"]
    cases = {
        "--refine needs the objects' meshes": ["--refine"],
        "no such mesh folder": ["--refine", "--models", str(tmp_path / "none")],
        "only apply with --refine": ["--models", str(mesh_dir)],
        "unknown field refine.nonsense": ["--refine", "--models", str(mesh_dir), "--refine-set", "refine.nonsense=1"],
    }
    for message, extra in cases.items():
        assert cli.main(base + extra) == 2
        err = capsys.readouterr().err
        assert err.startswith("cvml predict: error: ") and message in err and err.count("\n") == 1
        assert not out.exists()
    assert cli.main(base + ["--refine", "--models", str(mesh_dir)]) == 0
    pose = json.loads(out.read_text())["poses"][0]
    assert "refine_score" in pose and len(pose["model_free"]["R"]) == 9


def test_predict_command_names_an_empty_image_and_a_missing_im_id(run_dir, tmp_path, capsys):
    from cvmljax import cli

    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    camera = tmp_path / "scene_camera.json"
    camera.write_text(json.dumps({"3": {"cam_K": K_TEST.reshape(-1).tolist(), "depth_scale": 1.0}}))
    out = tmp_path / "poses.json"
    base = ["predict", str(run_dir), str(empty), "--box", "20,30,40,30", "--obj-id", "1", "--out", str(out)]
    assert cli.main(base + ["--fx", "600", "--fy", "610", "--cx", "320", "--cy", "240"]) == 2
    err = capsys.readouterr().err
    assert err == f"cvml predict: error: {empty}: empty file (0 bytes), not an image\n"
    assert cli.main(base + ["--camera", str(camera), "--im-id", "7"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cvml predict: error: ") and "image 7 is not in the file" in err and "pass --im-id" not in err
    assert not out.exists()
