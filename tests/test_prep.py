"""cvml prep: target alignment, read-back, determinism, resume, refusals, bad input, real LM-O."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import psutil
import pytest

from cvmljax.bopkit import bop
from cvmljax.core import crop
from cvmljax.data import shards

S = 128


# ---- alignment: crop-aware render == window cut from a 4x supersampled frame ------------------


def _soft(img):
    # Intensity as soft silhouette: the same shading in both renders, so only geometry differs.
    return img.max(axis=-1).astype(np.float64) / 255.0


def _centroid(m):
    ys, xs = np.mgrid[: m.shape[0], : m.shape[1]]
    return np.array([(m * xs).sum(), (m * ys).sum()]) / m.sum()


def _supersampled_reference(renderer, obj_id, R, t, K, window, size):
    """The window cut from a 4x supersampled full-frame render, area-resized to size.

    Only the part of the (unbounded) 4x frame under the window is rendered: it is the same
    pinhole image. Fine pixel j spans coarse [j / 4 - 0.5, (j + 1) / 4 - 0.5], so a coarse
    coordinate u sits at fine 4 u + 1.5; the cut starts at fine 4 x0 (window on a 1/4 px grid).
    Derived here from the pixel grids alone, not from crop.window_intrinsics.
    """
    x0, y0, side = window
    n = int(round(4 * side))
    K4 = np.array(K, np.float64)
    K4[0, 0] *= 4
    K4[1, 1] *= 4
    K4[0, 2] = 4 * K[0, 2] + 1.5 - 4 * x0
    K4[1, 2] = 4 * K[1, 2] + 1.5 - 4 * y0
    fine = renderer.render_target(obj_id, R, t, K4, n, n)
    return cv2.resize(fine, (size, size), interpolation=cv2.INTER_AREA)


def _no_half_pixel_intrinsics(K, x0, y0, side, size):
    k = size / side
    Kw = np.array(K, np.float64)
    Kw[:2] *= k
    Kw[0, 2] = k * (K[0, 2] - x0)
    Kw[1, 2] = k * (K[1, 2] - y0)
    return Kw


def _alignment_errors(renderer, points, cases):
    """Worst centroid distance (px) and soft IoU over cases, the formula of docs/method.md, Data and
    crops, and without its half pixels; cases: (obj_id, R, t, K)."""
    from data_prep import prep

    worst = {"spec": [0.0, 1.0], "no_half": [0.0, 1.0]}
    for obj_id, R, t, K in cases:
        window = prep.target_window(points[obj_id], R, t, K)
        window = tuple(np.round(np.array(window) * 4) / 4)  # on the 4x grid, for the cut
        ref = _soft(_supersampled_reference(renderer, obj_id, R, t, K, window, S))
        for name, Kw in (
            ("spec", crop.window_intrinsics(K, *window, S)),
            ("no_half", _no_half_pixel_intrinsics(K, *window, S)),
        ):
            got = _soft(renderer.render_target(obj_id, R, t, Kw, S, S))
            assert got.sum() > 0.02 * S * S, "the object should fill its own window"
            dist = float(np.linalg.norm(_centroid(got) - _centroid(ref)))
            iou = float(np.minimum(got, ref).sum() / np.maximum(got, ref).sum())
            worst[name] = [max(worst[name][0], dist), min(worst[name][1], iou)]
    return worst


def _crosses_border(window, width, height):
    x0, y0, side = window
    return x0 < 0 or y0 < 0 or x0 + side > width or y0 + side > height


def test_target_alignment_real_lmo(lmo_root):
    from data_prep import prep
    from data_prep.render import Renderer

    dataset = bop.load_dataset(lmo_root, "test")
    table = bop.gt_table(dataset)
    obj_ids = sorted(dataset.models_info)
    meshes = {o: bop.load_ply(lmo_root / "models" / f"obj_{o:06d}.ply") for o in obj_ids}
    points = {o: m.vertices for o, m in meshes.items()}
    renderer = Renderer(meshes)
    cases, crossing = [], 0
    for o in obj_ids:  # 3 instances per object, 24 in all; one crossing the border where any
        rows = np.nonzero(table["obj_id"] == o)[0]
        windows = [
            prep.target_window(points[o], table["cam_R_m2c"][i], table["cam_t_m2c"][i], table["K"][i]) for i in rows
        ]
        border = [i for i, w in zip(rows, windows) if _crosses_border(w, 640, 480)]
        inside = [i for i, w in zip(rows, windows) if not _crosses_border(w, 640, 480)][::37]
        picked = (border[:1] + inside)[:3]
        crossing += len(border[:1])
        cases += [(o, table["cam_R_m2c"][i], table["cam_t_m2c"][i], table["K"][i]) for i in picked]
    assert len(cases) == 24 and crossing >= 4
    worst = _alignment_errors(renderer, points, cases)
    dist, iou = worst["spec"]
    assert dist <= 0.75 and iou >= 0.96, worst
    # The test separates right from nearly right: without the half pixels it fails.
    assert worst["no_half"][0] > 0.75, worst


def test_target_alignment_synthetic(tiny_dataset):
    from data_prep.render import Renderer

    dataset = bop.load_dataset(tiny_dataset, "train_pbr")
    table = bop.gt_table(dataset)
    obj_ids = sorted(dataset.models_info)
    meshes = {o: bop.load_ply(tiny_dataset / "models" / f"obj_{o:06d}.ply") for o in obj_ids}
    points = {o: m.vertices for o, m in meshes.items()}
    renderer = Renderer(meshes)
    cases = []
    for o in obj_ids:
        i = int(np.nonzero(table["obj_id"] == o)[0][0])
        R, t, K = table["cam_R_m2c"][i], table["cam_t_m2c"][i], table["K"][i]
        cases.append((o, R, t, K))
        # The same object moved so its projected centre lands on the image's left border.
        shifted = t.copy()
        shifted[0] = (0.0 - K[0, 2]) * t[2] / K[0, 0]
        cases.append((o, R, shifted, K))
    worst = _alignment_errors(renderer, points, cases)
    dist, iou = worst["spec"]
    assert dist <= 0.75 and iou >= 0.96, worst


# ---- prep on the synthetic tiny dataset ------------------------------------------------------


def _prep(root, split, obj_ids, out, **kw):
    from data_prep import plan, prep

    opts = {k: kw.pop(k) for k in list(kw) if k in plan.PrepOptions.__dataclass_fields__}
    kw.setdefault("workers", 1)
    return prep.prep_dataset(root, split, obj_ids, out, plan.PrepOptions(**opts), **kw)


def _arrays(folder):
    s = shards.open_shards(folder)
    out = {"crops": np.asarray(s.crops), **s.meta}
    if s.targets is not None:
        out["targets"] = np.asarray(s.targets)
    return out


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_prep_reads_back_with_right_metadata(tiny_dataset, tmp_path):
    from data_prep import prep

    report = _prep(tiny_dataset, "train_pbr", [2, 5], tmp_path, shard_size=4)
    assert report.complete
    dataset = bop.load_dataset(tiny_dataset, "train_pbr")
    table = bop.gt_table(dataset, [2])
    keep = table["visib_fract"] >= 0.1
    folder = shards.shard_dir(tmp_path, "synth", "train_pbr", 2, S)
    s = shards.open_shards(folder)
    assert len(s) == keep.sum() and s.targets is not None
    assert all(isinstance(p, np.memmap) for p in s.crops.parts + s.targets.parts)
    assert s.manifest["num_samples"] == len(s) and s.manifest["image_size"] == S
    assert s.manifest["source_root"] == str(Path(tiny_dataset).resolve())
    np.testing.assert_array_equal(s.meta["im_id"], table["im_id"][keep])
    np.testing.assert_array_equal(s.meta["inst_idx"], table["inst_idx"][keep])
    np.testing.assert_allclose(s.meta["cam_t_m2c"], table["cam_t_m2c"][keep])
    np.testing.assert_allclose(s.meta["bbox_visib"], table["bbox_visib"][keep])
    assert np.isnan(s.meta["det_score"]).all()
    # Row 0 recomputed by hand from the image, the crop rule and the rendered target.
    i = 0
    window = crop.square_window(s.meta["bbox_visib"][i])
    np.testing.assert_allclose(s.meta["crop_window"][i], window)
    assert s.meta["crop_scale"][i] == pytest.approx(S / window[2])
    path = dataset.image_path(int(s.meta["scene_id"][i]), int(s.meta["im_id"][i]))
    rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(s.crops[i], crop.crop_and_resize(rgb, window, S))
    target = s.targets[i]
    assert target.max() > 0 and (target.max(axis=-1) == 0).mean() > 0.05  # object on black
    # The target window holds the whole object: its border rows and columns are black.
    edge = np.concatenate([target[0], target[-1], target[:, 0], target[:, -1]])
    assert edge.max(axis=-1).mean() < 0.2 * 255
    train, val = s.split(seed=0)
    assert len(train) + len(val) == len(s) and len(val) >= 1
    # The visible mask, cut with the crop's window (cvmljax.data.background pastes the object with it).
    mask_png = dataset.mask_path(int(s.meta["scene_id"][i]), int(s.meta["im_id"][i]), int(s.meta["inst_idx"][i]))
    mask = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(s.masks[i], crop.crop_and_resize(mask[:, :, None], window, S)[:, :, 0])
    assert s.masks.shape == (len(s), S, S) and s.manifest["has_masks"]
    assert s.backgrounds.shape == (prep.BACKGROUND_PATCHES, S, S, 3) and s.backgrounds.std() > 10


def test_test_splits_have_no_masks_and_older_folders_are_redone(tiny_dataset, tmp_path):
    from data_prep import plan

    report = _prep(tiny_dataset, "test", [2], tmp_path)
    s = shards.open_shards(report.objects[0]["folder"])
    assert s.masks is None and s.backgrounds is None and not s.manifest["has_masks"]
    # A training folder of a prep before masks: its plan.json has no with_masks; it is refused
    # (the demo then redoes it) instead of being reused without masks.
    _prep(tiny_dataset, "train_pbr", [2], tmp_path)
    folder = shards.shard_dir(tmp_path, "synth", "train_pbr", 2, S)
    record = json.loads((folder / shards.PLAN).read_text())
    del record["with_masks"]
    (folder / shards.PLAN).write_text(json.dumps(record))
    with pytest.raises(plan.PrepError, match="with_masks differ.*--overwrite"):
        _prep(tiny_dataset, "train_pbr", [2], tmp_path)
    # Redone, with the background patches cut from the user's photographs (here one flat grey one).
    from data_prep.photos import PhotoBankError

    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "grey.png"), np.full((40, 60, 3), 128, np.uint8))
    _prep(tiny_dataset, "train_pbr", [2], tmp_path, overwrite=True, backgrounds=str(photos))
    s = shards.open_shards(folder)
    assert s.manifest["backgrounds_source"] == str(photos.resolve())
    assert s.backgrounds.reshape(len(s.backgrounds), -1, 3).std(axis=1).max() < 2  # flat patches
    with pytest.raises(PhotoBankError, match="--backgrounds .*not a folder"):
        _prep(tiny_dataset, "train_pbr", [2], tmp_path / "other", backgrounds=str(tmp_path / "run"))
    assert not (tmp_path / "other").exists()  # refused before any work


def test_prep_is_deterministic_across_worker_counts(tiny_dataset, tmp_path):
    _prep(tiny_dataset, "train_pbr", [3, 6], tmp_path / "one", shard_size=2, workers=1)
    _prep(tiny_dataset, "train_pbr", [3, 6], tmp_path / "two", shard_size=2, workers=2)
    for obj in (3, 6):
        a = shards.shard_dir(tmp_path / "one", "synth", "train_pbr", obj, S)
        b = shards.shard_dir(tmp_path / "two", "synth", "train_pbr", obj, S)
        _assert_same(_arrays(a), _arrays(b))
        for f in sorted(a.glob("shard_*.npy")):
            assert f.read_bytes() == (b / f.name).read_bytes(), f.name


def test_resume_after_partial_and_interrupted_runs(tiny_dataset, tmp_path):
    full = tmp_path / "full"
    _prep(tiny_dataset, "train_pbr", [2], full, shard_size=2)
    expected = _arrays(shards.shard_dir(full, "synth", "train_pbr", 2, S))

    out = tmp_path / "resumed"
    report = _prep(tiny_dataset, "train_pbr", [2], out, shard_size=2, num_shards=2, shard_index=1)
    folder = shards.shard_dir(out, "synth", "train_pbr", 2, S)
    assert not report.complete and not (folder / shards.MANIFEST).exists()
    with pytest.raises(shards.ShardFormatError, match="not finished"):
        shards.open_shards(folder)
    # What a killed worker leaves: a temporary file, and arrays without their record.
    (folder / ".tmp-host-1-shard_00000.crops.npy").write_bytes(b"half")
    np.save(folder / "shard_00002.crops.npy", np.zeros((1, S, S, 3), np.uint8))
    report = _prep(tiny_dataset, "train_pbr", [2], out, shard_size=2)
    assert report.complete
    _assert_same(_arrays(folder), expected)
    assert not list(folder.glob(".tmp-*"))


def test_array_job_pieces_merge_into_one_manifest(tiny_dataset, tmp_path):
    from data_prep import plan

    whole = tmp_path / "whole"
    _prep(tiny_dataset, "train_pbr", [5, 6], whole, shard_size=2, render_targets=False)
    out = tmp_path / "pieces"
    reports = [
        _prep(tiny_dataset, "train_pbr", [5, 6], out, shard_size=2, render_targets=False, num_shards=3, shard_index=i)
        for i in (2, 0, 1)
    ]
    assert [r.complete for r in reports] == [False, False, True]  # the last piece merges
    for obj in (5, 6):
        a = _arrays(shards.shard_dir(whole, "synth", "train_pbr", obj, S))
        _assert_same(a, _arrays(shards.shard_dir(out, "synth", "train_pbr", obj, S)))
    with pytest.raises(plan.PrepError, match="--overwrite with --num-shards"):
        _prep(tiny_dataset, "train_pbr", [5], out, num_shards=2, shard_index=0, overwrite=True)


def _cli_prep(root, *args) -> list[str]:
    """The command line of `cvml prep ROOT ARGS...` as a subprocess runs it."""
    return [sys.executable, "-m", "cvmljax.cli", "prep", str(root), *map(str, args)]


def _workers_when(pid, folder, timeout=120.0):
    """Wait until the first shard of a run is written; return the run's pool workers. Other
    children may come and go meanwhile (a library's short-lived helper process, already a
    zombie when listed): those are skipped, not read."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(folder.glob("shard_*.json")):
            workers = []
            for child in psutil.Process(pid).children(recursive=True):
                try:
                    if "spawn_main" in " ".join(child.cmdline()):
                        workers.append(child)
                except (psutil.ZombieProcess, psutil.NoSuchProcess):
                    continue
            return workers
        time.sleep(0.02)
    raise AssertionError(f"no shard written in {folder} within {timeout} s")


@pytest.mark.parametrize("how", ["kill_worker", pytest.param("ctrl_c", marks=pytest.mark.slow)])
def test_resume_after_a_real_interruption(tiny_dataset, tmp_path, how):
    full = tmp_path / "full"
    _prep(tiny_dataset, "train_pbr", [2, 5], full, shard_size=1)
    # The kill must land while shards are left to make (9 of them, ~0.3 s each): on a loaded
    # machine the last ones can be done before it does, and the run then rightly succeeds. Such
    # an attempt is repeated; a run that ignored a dead worker would succeed every time.
    for attempt in range(3):
        out = tmp_path / f"cut{attempt}"
        cmd = _cli_prep(
            tiny_dataset, "--obj-ids", "2", "5", "--out", out, "--shard-size", "1", "--workers", "2", "--quiet"
        )
        proc = subprocess.Popen(
            cmd,
            cwd=Path(__file__).resolve().parents[1],
            start_new_session=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        folder = shards.shard_dir(out, "synth", "train_pbr", 2, S)
        workers = _workers_when(proc.pid, folder)
        if how == "kill_worker":
            os.kill(workers[-1].pid, signal.SIGKILL)
        else:
            os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends
        _, err = proc.communicate(timeout=120)
        if proc.returncode != 0:
            break
    assert proc.returncode != 0, f"{attempt + 1} runs finished despite the interruption"
    assert "error" in err or "interrupted" in err
    objects = [shards.shard_dir(out, "synth", "train_pbr", o, S) for o in (2, 5)]
    assert not any((f / shards.MANIFEST).exists() for f in objects), "the run should be cut short"
    assert not [p for f in objects for p in f.glob(".tmp-*")], "nothing half-written remains"
    rerun = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    for o, f in zip((2, 5), objects):
        _assert_same(_arrays(f), _arrays(shards.shard_dir(full, "synth", "train_pbr", o, S)))


def test_changed_arguments_or_source_are_refused(tiny_dataset, tmp_path):
    from data_prep import plan

    out = tmp_path / "out"
    _prep(tiny_dataset, "train_pbr", [4], out, shard_size=4, render_targets=False)
    with pytest.raises(plan.PrepError, match="arguments.shard_size"):
        _prep(tiny_dataset, "train_pbr", [4], out, shard_size=2, render_targets=False)
    # An identical re-run is a no-op; --overwrite replaces.
    assert _prep(tiny_dataset, "train_pbr", [4], out, shard_size=4, render_targets=False).complete
    _prep(tiny_dataset, "train_pbr", [4], out, shard_size=2, render_targets=False, overwrite=True)
    folder = shards.shard_dir(out, "synth", "train_pbr", 4, S)
    assert shards.open_shards(folder).manifest["arguments"]["shard_size"] == 2

    copy = tmp_path / "synth"
    shutil.copytree(tiny_dataset, copy)
    _prep(copy, "train_pbr", [4], out, shard_size=2, render_targets=False)  # same bytes: fine
    info = copy / "train_pbr" / "000000" / "scene_gt_info.json"
    info.write_text(info.read_text() + "\n")
    with pytest.raises(plan.PrepError, match="source_fingerprint"):
        _prep(copy, "train_pbr", [4], out, shard_size=2, render_targets=False)


@pytest.fixture
def broken_copy(tiny_dataset, tmp_path):
    """A copy of the tiny dataset with one unreadable image and one zero-width box."""
    copy = tmp_path / "synth"
    shutil.copytree(tiny_dataset, copy)
    scene = copy / "train_pbr" / "000000"
    gt = bop.load_scene_gt(scene / "scene_gt.json")
    im_bad = sorted(gt)[0]
    bad_image = next((scene / "rgb").glob(f"{im_bad:06d}.*"))
    bad_image.write_bytes(b"not an image")
    obj_bad = gt[im_bad][0].obj_id
    raw = json.loads((scene / "scene_gt_info.json").read_text())
    im_box = sorted(gt)[1]
    k = next(k for k, p in enumerate(gt[im_box]) if p.obj_id == obj_bad)
    raw[str(im_box)][k]["bbox_visib"][2] = 0
    (scene / "scene_gt_info.json").write_text(json.dumps(raw))
    return copy, obj_bad, bad_image


def test_bad_images_and_boxes_are_skipped_and_counted(broken_copy, tmp_path):
    root, obj, bad_image = broken_copy
    table = bop.gt_table(bop.load_dataset(root, "train_pbr"), [obj])
    in_bad_image = int(((table["scene_id"] == 0) & (table["im_id"] == int(bad_image.stem))).sum())
    report = _prep(root, "train_pbr", [obj], tmp_path / "out", render_targets=False)
    status = report.objects[0]
    assert status["skips"] == {"unreadable_image": in_bad_image, "empty_box": 1}
    assert str(bad_image) in status["examples"]["unreadable_image"][0]
    assert "w or h <= 0" in status["examples"]["empty_box"][0]
    s = shards.open_shards(status["folder"])
    assert s.manifest["skips"] == status["skips"]
    assert len(s) == len(table["obj_id"]) - in_bad_image - 1
    assert "unreadable_image" in report.summary()


def test_bad_arguments_give_one_clear_error(tiny_dataset, tmp_path):
    from data_prep import plan

    copy = tmp_path / "synth"
    shutil.copytree(tiny_dataset, copy)
    (copy / "models" / "obj_000003.ply").unlink()
    with pytest.raises(plan.PrepError, match=r"models folder .* has no obj_000003.ply"):
        _prep(copy, "train_pbr", [3], tmp_path / "out")
    with pytest.raises(plan.PrepError, match="object 99 is not in"):
        _prep(copy, "train_pbr", [99], tmp_path / "out")
    with pytest.raises(plan.PrepError, match="object 1 has no usable instance"):
        _prep(copy, "train_pbr", [1], tmp_path / "out", min_visib_fract=1.01, render_targets=False)
    with pytest.raises(plan.PrepError, match="image size 100"):
        _prep(copy, "train_pbr", [1], tmp_path / "out", image_size=100)
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").rglob("shard_*"))


def test_detections_keep_the_best_box_per_object(tiny_dataset, tmp_path):
    dataset = bop.load_dataset(tiny_dataset, "test_lmo")
    table = bop.gt_table(dataset, [2])
    dets = []
    for i in range(len(table["obj_id"])):
        box = table["bbox_visib"][i].astype(float)
        base = {
            "scene_id": int(table["scene_id"][i]),
            "image_id": int(table["im_id"][i]),
            "category_id": 2,
            "time": 0.1,
        }
        dets.append({**base, "bbox": (box + [1, 1, 2, 2]).tolist(), "score": 0.9})
        dets.append({**base, "bbox": (box + [40, 0, 0, 0]).tolist(), "score": 0.5})
    # A box far outside the 640 x 480 image, the best of its image for object 3.
    first = {"scene_id": int(table["scene_id"][0]), "image_id": int(table["im_id"][0])}
    dets.append({**first, "category_id": 3, "bbox": [2000, 10, 30, 30], "score": 1.0, "time": 0.1})
    dets.append({**first, "category_id": 3, "bbox": [100, 10, 30, 30], "score": 0.2, "time": 0.1})
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(dets))
    report = _prep(tiny_dataset, "test_lmo", [2, 3], tmp_path / "out", detections=str(path))
    folder = shards.shard_dir(tmp_path / "out", "synth", "test_lmo_det_dets", 2, S)
    s = shards.open_shards(folder)
    assert s.targets is None and len(s) == len(table["obj_id"])
    np.testing.assert_allclose(s.meta["det_score"], 0.9)
    np.testing.assert_allclose(s.meta["crop_box"], table["bbox_visib"] + [1, 1, 2, 2])
    np.testing.assert_array_equal(s.meta["inst_idx"], table["inst_idx"])
    np.testing.assert_allclose(s.meta["cam_t_m2c"], table["cam_t_m2c"])
    obj3 = next(o for o in report.objects if o["obj_id"] == 3)
    assert obj3["skips"] == {"window_outside_image": 1}
    assert "outside" in obj3["examples"]["window_outside_image"][0]


def test_cli_prep_with_preview(tiny_dataset, tmp_path):
    preview = tmp_path / "sheet.png"
    cmd = _cli_prep(
        tiny_dataset,
        "--obj-ids",
        "1",
        "--size",
        "64",
        "--out",
        tmp_path / "out",
        "--workers",
        "1",
        "--quiet",
        "--preview",
        preview,
    )
    run = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "samples" in run.stdout
    sheet = cv2.imread(str(preview))
    assert sheet is not None and sheet.shape[0] >= 64 and sheet.shape[1] >= 2 * 64
    bad = subprocess.run(
        cmd[:-2] + ["--size", "64", "--obj-ids", "42"],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert bad.returncode == 2 and "cvml prep: error: object 42" in bad.stderr


# ---- the real LM-O test split ------------------------------------------------------------


def test_prep_real_lmo_test_split_counts_match_targets(lmo_root, tmp_path):
    report = _prep(lmo_root, "test", [], tmp_path)
    assert report.complete
    targets = bop.load_test_targets(lmo_root / "test_targets_bop19.json")
    dataset = bop.load_dataset(lmo_root, "test")
    present = np.array([any((dataset.scenes[2].path / "rgb").glob(f"{i:06d}.*")) for i in targets["im_id"]])
    assert 0 < present.sum() < len(present)  # 40 of the 200 images are here
    total = 0
    for status in report.objects:
        o = status["obj_id"]
        mine = targets["obj_id"] == o
        s = shards.open_shards(status["folder"])
        assert len(s) == targets["inst_count"][mine & present].sum(), o
        assert status["skips"] == {"missing_image": int(targets["inst_count"][mine & ~present].sum())}
        assert s.targets is None and s.crops.shape[1:] == (S, S, 3)
        assert set(s.meta["im_id"]) <= set(targets["im_id"][present])
        total += len(s)
    assert total == targets["inst_count"][present].sum()
