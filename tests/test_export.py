"""cvmljax.serve.export and the export / predict commands: identical poses from the run directory, the
exported folder (model code) and the serialized jax.export artifacts; refusal of other format
versions, missing and truncated files; the CLI's outputs and its errors."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_predictor import BOXES, K_TEST, OBJ_IDS, build_run  # noqa: E402  (shared fixtures' builder)

from cvmljax import cli
from cvmljax.commands import export as export_cmd
from cvmljax.commands import predict as predict_cmd
from cvmljax.core import atomic, images
from cvmljax.serve import export
from cvmljax.serve import predictor as pred


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory) -> Path:
    return build_run(tmp_path_factory.mktemp("export_run") / "run")


@pytest.fixture(scope="session")
def exported_dir(run_dir, tmp_path_factory) -> Path:
    return export.export_predictor(run_dir, tmp_path_factory.mktemp("exported") / "predictor")


@pytest.fixture(scope="session")
def image() -> np.ndarray:
    return np.random.default_rng(5).integers(0, 256, (120, 160, 3), dtype=np.uint8)


@pytest.fixture
def broken_copy(exported_dir, tmp_path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(exported_dir, copy)
    return copy


def _command(module, argv: list[str]) -> int:
    """Run a command module as cvmljax.cli does (its parser, its run, errors -> exit 2)."""
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return module.run(args)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        print(f"error: {err}")
        return 2


def test_folder_layout_and_record(exported_dir):
    record = json.loads((exported_dir / export.PREDICTOR_JSON).read_text())
    assert record["format"] == export.FORMAT_NAME and record["format_version"] == export.FORMAT_VERSION
    assert sorted(record["objects"]) == ["1", "5"]
    obj = record["objects"]["1"]
    assert obj["model_config"]["arch"] == "base" and obj["image_size"] == 32 and obj["knn_k"] == 3
    np.testing.assert_array_equal(
        obj["K_train"], [[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]]
    )
    assert obj["model_box"]["size_xyz"] == [60.0, 60.0, 40.0]
    assert record["software"]["jax"] and record["software"]["orbax-checkpoint"]
    for rel in ("obj_000001/knn.npz", "obj_000001/codebook.npz", "obj_000005/network.jax_export"):
        assert rel in record["files"] and (exported_dir / rel).is_file()
    assert any(rel.startswith("params/") for rel in record["files"])
    assert not list(exported_dir.parent.glob(".*tmp*"))  # the temporary folder was renamed away


@pytest.mark.parametrize("readout", ["cvml", "codebook"])
def test_round_trip_gives_identical_poses(run_dir, exported_dir, image, readout):
    poses = {}
    for name, predictor in (
        ("run", pred.load_predictor(run_dir)),
        ("folder", pred.load_predictor(exported_dir, backend="model")),
        ("artifact", pred.load_predictor(exported_dir, backend="exported")),
    ):
        poses[name] = pred.estimate_poses(predictor, image, BOXES, K_TEST, OBJ_IDS, readout=readout)
    for name in ("folder", "artifact"):
        np.testing.assert_array_equal(poses[name][0], poses["run"][0], err_msg=name)
        np.testing.assert_array_equal(poses[name][1], poses["run"][1], err_msg=name)


def test_artifact_has_a_symbolic_batch_and_runs_without_model_code(exported_dir, image):
    import jax

    exported = jax.export.deserialize(bytearray((exported_dir / "obj_000001" / export.NETWORK_FILE).read_bytes()))
    crops_aval = exported.in_avals[-2]
    assert not isinstance(crops_aval.shape[0], int)  # symbolic "b"
    assert set(exported.platforms) == set(export.EXPORT_PLATFORMS)
    predictor = pred.load_predictor(exported_dir, backend="exported")
    obj = predictor.objects[1]
    crops = pred.cut_crops(image, BOXES, 32)
    for n in (1, 3):  # one artifact, any batch size
        mu, R, centre = (np.asarray(a) for a in obj.network(obj.weights, crops[:n], BOXES[:n].astype(np.float32)))
        assert mu.shape == (n, 8) and R.shape == (n, 3, 3) and centre.shape == (n, 2)


def test_refuses_another_format_version(broken_copy):
    path = broken_copy / export.PREDICTOR_JSON
    record = json.loads(path.read_text())
    record["format_version"] = export.FORMAT_VERSION + 1
    path.write_text(json.dumps(record))
    with pytest.raises(export.PredictorFormatError, match=r"format_version 2, this cvmljax reads version 1"):
        pred.load_predictor(broken_copy)
    record["format"] = "something-else"
    path.write_text(json.dumps(record))
    with pytest.raises(export.PredictorFormatError, match="expected 'cvmljax-predictor'"):
        pred.load_predictor(broken_copy)


@pytest.mark.parametrize("rel", ["obj_000005/knn.npz", "obj_000001/network.jax_export", "params"])
def test_refuses_a_missing_file(broken_copy, rel):
    target = broken_copy / rel
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(export.PredictorFormatError, match="missing from the predictor folder"):
        pred.load_predictor(broken_copy, backend="exported")


def test_refuses_a_truncated_file(broken_copy):
    record = json.loads((broken_copy / export.PREDICTOR_JSON).read_text())
    biggest = max(
        (rel for rel in record["files"] if rel.startswith("params/")), key=lambda rel: record["files"][rel]["bytes"]
    )
    data = (broken_copy / biggest).read_bytes()
    (broken_copy / biggest).write_bytes(data[: len(data) // 2])
    with pytest.raises(export.PredictorFormatError, match="truncated or modified"):
        pred.load_predictor(broken_copy)


def test_refuses_a_modified_file_and_a_truncated_record(broken_copy):
    knn_file = broken_copy / "obj_000001" / "knn.npz"
    data = bytearray(knn_file.read_bytes())
    data[-10] ^= 0xFF
    knn_file.write_bytes(bytes(data))
    with pytest.raises(export.PredictorFormatError, match="corrupted"):
        pred.load_predictor(broken_copy)
    text = (broken_copy / export.PREDICTOR_JSON).read_text()
    (broken_copy / export.PREDICTOR_JSON).write_text(text[: len(text) // 2])
    with pytest.raises(export.PredictorFormatError, match="not valid JSON"):
        pred.load_predictor(broken_copy)


def test_refuses_to_overwrite_without_asking(run_dir, exported_dir):
    with pytest.raises(FileExistsError, match="--overwrite"):
        export.export_predictor(run_dir, exported_dir)


def test_export_command(run_dir, tmp_path, capsys):
    out = tmp_path / "cli_predictor"
    assert _command(export_cmd, [str(run_dir), str(out)]) == 0
    assert "objects 1 (base, 32 px, K=3), 5 (aae, 32 px, K=3)" in capsys.readouterr().out
    assert _command(export_cmd, [str(run_dir), str(out)]) == 2  # exists
    assert _command(export_cmd, [str(run_dir), str(out), "--overwrite"]) == 0
    assert _command(export_cmd, [str(tmp_path / "nothing"), str(tmp_path / "x")]) == 2
    export.read_record(out)


def test_predict_command_writes_poses_and_overlay(exported_dir, image, tmp_path):
    image_path = atomic.write_png(tmp_path / "image.png", image)
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps({"cam_K": K_TEST.reshape(-1).tolist()}))
    out, overlay = tmp_path / "poses.json", tmp_path / "overlay.png"
    argv = [str(exported_dir), str(image_path), "--camera", str(camera), "--out", str(out), "--overlay", str(overlay)]
    for box, obj_id in zip(BOXES, OBJ_IDS):
        argv += ["--box", ",".join(str(v) for v in box), "--obj-id", str(obj_id)]
    assert _command(predict_cmd, argv + ["--backend", "exported"]) == 0
    record = json.loads(out.read_text())
    R, t = pred.estimate_poses(pred.load_predictor(exported_dir), image, BOXES, K_TEST, OBJ_IDS)
    assert [p["obj_id"] for p in record["poses"]] == OBJ_IDS.tolist()
    np.testing.assert_array_equal([p["R"] for p in record["poses"]], R.reshape(-1, 9))
    np.testing.assert_array_equal([p["t"] for p in record["poses"]], t)
    assert images.read_rgb(overlay).shape == image.shape


def test_predict_command_with_detections_and_manual_camera(exported_dir, image, tmp_path):
    image_path = atomic.write_png(tmp_path / "image.png", image)
    dets = tmp_path / "dets.json"
    dets.write_text(
        json.dumps(
            [
                {"scene_id": 2, "image_id": 3, "category_id": 1, "bbox": BOXES[0].tolist(), "score": 0.8},
                {"scene_id": 2, "image_id": 3, "category_id": 9, "bbox": BOXES[1].tolist(), "score": 0.7},
                {"scene_id": 2, "image_id": 4, "category_id": 1, "bbox": BOXES[2].tolist(), "score": 0.6},
            ]
        )
    )
    out = tmp_path / "poses.json"
    base = [
        str(exported_dir),
        str(image_path),
        "--detections",
        str(dets),
        "--fx",
        "600",
        "--fy",
        "610",
        "--cx",
        "320",
        "--cy",
        "240",
        "--out",
        str(out),
    ]
    assert _command(predict_cmd, base) == 2  # two images in the file
    assert _command(predict_cmd, base + ["--im-id", "3"]) == 2  # object 9 is not in the predictor
    assert not out.exists()
    assert _command(predict_cmd, base + ["--im-id", "3", "--skip-unknown-objects"]) == 0
    poses = json.loads(out.read_text())["poses"]
    assert len(poses) == 1 and poses[0]["obj_id"] == 1 and poses[0]["score"] == 0.8


@pytest.mark.parametrize(
    "extra, needs_valid_image",
    [
        (["--box", "150,30,40,30", "--obj-id", "1"], True),  # box outside the image
        (["--box", "20,30,0,30", "--obj-id", "1"], True),  # w = 0
        (["--box", "20,30,40", "--obj-id", "1"], True),  # three numbers
        (["--box", "20,30,40,30", "--obj-id", "7"], True),  # unknown object
        (["--box", "20,30,40,30"], True),  # no obj id
        (["--box", "20,30,40,30", "--obj-id", "1"], False),  # unreadable image
    ],
)
def test_predict_command_bad_input_exits_non_zero(exported_dir, image, tmp_path, extra, needs_valid_image):
    image_path = tmp_path / "image.png"
    if needs_valid_image:
        atomic.write_png(image_path, image)
    else:
        image_path.write_bytes(b"garbage")
    out = tmp_path / "poses.json"
    argv = [
        str(exported_dir),
        str(image_path),
        "--fx",
        "600",
        "--fy",
        "610",
        "--cx",
        "320",
        "--cy",
        "240",
        "--out",
        str(out),
    ] + extra
    assert _command(predict_cmd, argv) == 2
    assert not out.exists()


def test_predict_command_bad_camera(exported_dir, image, tmp_path):
    image_path = atomic.write_png(tmp_path / "image.png", image)
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps({"cam_K": [600, 0, 320, 0, 610, 240, 0, 0]}))
    argv = [
        str(exported_dir),
        str(image_path),
        "--box",
        "20,30,40,30",
        "--obj-id",
        "1",
        "--out",
        str(tmp_path / "p.json"),
    ]
    assert _command(predict_cmd, argv + ["--camera", str(camera)]) == 2
    assert _command(predict_cmd, argv) == 2  # no camera at all
    assert _command(predict_cmd, argv + ["--fx", "nan", "--fy", "1", "--cx", "0", "--cy", "0"]) == 2


def test_cli_dispatch_when_registered(exported_dir, tmp_path):
    assert {"export", "predict"} <= set(cli.COMMANDS)
    code = cli.main(
        [
            "predict",
            str(exported_dir),
            str(tmp_path / "missing.png"),
            "--box",
            "1,1,2,2",
            "--obj-id",
            "1",
            "--fx",
            "1",
            "--fy",
            "1",
            "--cx",
            "0",
            "--cy",
            "0",
            "--out",
            str(tmp_path / "p.json"),
        ]
    )
    assert code == 2


def test_predict_command_refuses_a_truncated_jpeg(exported_dir, image, tmp_path, capsys):
    import cv2

    whole = tmp_path / "whole.jpg"
    cv2.imwrite(str(whole), np.ascontiguousarray(np.tile(image, (4, 4, 1))[:, :, ::-1]))
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(whole.read_bytes()[:1000])  # OpenCV alone decodes this, grey below the cut
    out = tmp_path / "poses.json"
    code = cli.main(
        [
            "predict",
            str(exported_dir),
            str(cut),
            "--box",
            "20,30,40,30",
            "--obj-id",
            "1",
            "--fx",
            "600",
            "--fy",
            "610",
            "--cx",
            "320",
            "--cy",
            "240",
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert err.startswith("cvml predict: error: ") and "cut.jpg: truncated or corrupt JPEG" in err
