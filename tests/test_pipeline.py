"""Pose-run stages: the layout they write, skipping finished work, the read-outs and Eq. 5-6."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from pose_run_fixture import tiny_pose_run  # noqa: F401  (session fixture)

from cvmljax.bopkit import bop
from cvmljax.core import atomic, geometry, stages
from cvmljax.data import shards
from cvmljax.pose import readout
from cvmljax.run import ae_latents, heads_copies, pipeline, refine_run, run_layout


def _is_rotation(R):
    R = np.asarray(R, np.float64)
    eye = np.broadcast_to(np.eye(3), R.shape)
    return np.allclose(R @ np.swapaxes(R, -1, -2), eye, atol=1e-9) and np.allclose(np.linalg.det(R), 1.0)


def test_stages_write_the_run_layout(tiny_pose_run):
    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    info = json.loads((run / "run.json").read_text())
    assert info["objects"] == [o]
    assert set(info["shard_dirs"]) == {"train_pbr", "test", "test_lmo"}
    assert info["versions"]["jax"]
    for split in ("train_pbr", "test", "test_lmo"):
        lat = ae_latents.load_latents(run, o, split)
        data = shards.open_shards(tiny_pose_run.shard[(split, o)])
        assert lat.mu.shape == (len(data), 128) and lat.mu.dtype == np.float32
        assert np.all(np.isfinite(lat.mu))
        for name in shards.META_FIELDS:
            np.testing.assert_array_equal(lat.meta[name], data.meta[name])
        # Only a training split (targets rendered) carries the AE's validation rows.
        assert (lat.is_val is not None) == (split == "train_pbr")
    lat = ae_latents.load_latents(run, o, "train_pbr")
    data = shards.open_shards(tiny_pose_run.shard[("train_pbr", o)])
    cfg = ae_latents.ae_config_of(run, o)
    _, val_idx = data.split(seed=cfg.train.seed, val_fraction=cfg.train.val_fraction)
    np.testing.assert_array_equal(np.flatnonzero(lat.is_val), val_idx)
    folder = run_layout.heads_dir(run, o)
    for name in pipeline.HEADS_FILES + ("curves.png",):
        assert (folder / name).is_file(), name
    summary = json.loads((folder / "heads_config.json").read_text())
    assert summary["n_train"] + summary["n_val"] == len(lat)
    assert 1 <= summary["knn"]["k"] <= summary["knn"]["k_max"] == min(19, summary["n_train"])
    np.testing.assert_allclose(summary["K_train"], lat.meta["K"][~lat.is_val][0])


def _mtimes(paths):
    return {p: p.stat().st_mtime_ns for p in paths}


def test_rerun_skips_finished_stages_and_redoes_changed_ones(tiny_pose_run):
    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    lat = run_layout.latents_path(run, o, "test")
    heads_files = [run_layout.heads_dir(run, o) / n for n in pipeline.HEADS_FILES]
    poses = run_layout.poses_path(run, o, "test")
    before = _mtimes([lat, poses, *heads_files])
    ae_latents.encode_split(run, o, tiny_pose_run.shard[("test", o)], "test", batch_size=2)
    pipeline.train_heads(run, o, tiny_pose_run.heads_cfg)
    first = pipeline.predict_split(run, o, "test")
    assert _mtimes([lat, poses, *heads_files]) == before

    # A changed config redoes the heads, and the poses that depend on them; then the old
    # config redoes them again (the fingerprint is of the config, not of "has run once").
    changed = dataclasses.replace(tiny_pose_run.heads_cfg, max_epochs=50)
    pipeline.train_heads(run, o, changed)
    assert json.loads((run_layout.heads_dir(run, o) / "heads_config.json").read_text())["heads"]["max_epochs"] == 50
    pipeline.predict_split(run, o, "test")
    assert poses.stat().st_mtime_ns != before[poses]
    pipeline.train_heads(run, o, tiny_pose_run.heads_cfg)
    again = pipeline.predict_split(run, o, "test")
    for r in readout.READOUTS:  # same seeds, same inputs -> the same poses
        np.testing.assert_allclose(again.R[r], first.R[r], atol=1e-6)
    np.testing.assert_allclose(again.t, first.t, rtol=1e-6)


def test_predict_split_gives_every_readout_with_one_translation(tiny_pose_run):
    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    poses = pipeline.predict_split(run, o, "test_lmo")
    n = len(ae_latents.load_latents(run, o, "test_lmo"))
    assert set(poses.R) == set(readout.READOUTS)
    for r in readout.READOUTS:
        assert poses.R[r].shape == (n, 3, 3) and _is_rotation(poses.R[r])
    assert poses.t.shape == (n, 3) and np.all(np.isfinite(poses.t)) and np.all(poses.t[:, 2] > 0)
    assert np.allclose(poses.R["mean_rotation"], poses.R["mean_rotation"][0])
    assert not np.allclose(poses.R["chance"], poses.R["cvml"])
    # The codebook answers with training rotations only.
    train = ae_latents.load_latents(run, o, "train_pbr")
    R_train = train.meta["cam_R_m2c"][~train.is_val]
    for R in poses.R["codebook"]:
        assert np.min(np.abs(R_train - R).max(axis=(1, 2))) < 1e-5


def test_translation_uses_the_test_camera(tiny_pose_run):
    """Eq. 5-6 with the sample's own K, and t_z scaled by the focal-length ratio (docs/method.md, Heads and KNN)."""
    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    lat = ae_latents.load_latents(run, o, "test")
    fitted = pipeline.load_heads(run, o)
    base = readout.estimate_poses(lat, fitted, o, "test")
    K2 = lat.meta["K"].copy()
    K2[:, 0, 0] *= 2.0
    K2[:, 1, 1] *= 2.0
    other = readout.estimate_poses(dataclasses.replace(lat, meta={**lat.meta, "K": K2}), fitted, o, "test")
    ratio = geometry.depth_camera_ratio(K2, fitted.K_train) / geometry.depth_camera_ratio(lat.meta["K"], fitted.K_train)
    np.testing.assert_allclose(ratio, 2.0)
    np.testing.assert_allclose(other.t[:, 2], 2.0 * base.t[:, 2], rtol=1e-9)
    # The centre MLP's pixels do not depend on K, so the back-projected centre must be the same.
    np.testing.assert_allclose(
        geometry.centre_from_translation(other.t, K2),
        geometry.centre_from_translation(base.t, lat.meta["K"]),
        atol=1e-6,
    )


def test_symmetry_rotations_follow_models_info(tiny_pose_run):
    info = bop.load_models_info(tiny_pose_run.root / "models" / "models_info.json")
    assert readout.symmetry_rotations(info[2]).shape == (0, 3, 3)  # mug: none
    crate = readout.symmetry_rotations(info[4])  # 180 deg about z
    np.testing.assert_allclose(crate, np.diag([-1.0, -1.0, 1.0])[None], atol=1e-12)
    bottle = readout.symmetry_rotations(info[5])  # continuous about z: ceil(pi / 0.01) - identity
    assert bottle.shape == (314, 3, 3) and _is_rotation(bottle)


def test_symmetry_aware_heads_on_a_symmetric_object(tiny_pose_run, tmp_path):
    """Object 2's training latents relabelled as the crate (obj 4, 180 deg about z), so that the
    crate's symmetry enters the rotation loss: the option runs end to end."""
    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    import shutil

    other = tmp_path / "run"
    shutil.copytree(run_layout.obj_dir(run, o), run_layout.obj_dir(other, 4))
    lat_path = run_layout.latents_path(other, 4, "train_pbr")
    from cvmljax.training import encode

    mu, meta = encode.load_latents(lat_path)
    meta["obj_id"] = np.full(len(mu), 4)
    encode.save_latents(lat_path, mu, meta)
    info = json.loads(lat_path.with_suffix(".json").read_text())
    atomic.write_json(lat_path.with_suffix(".json"), {**info, "obj_id": 4})
    cfg = dataclasses.replace(tiny_pose_run.heads_cfg, symmetry_aware=True, max_epochs=20)
    folder = pipeline.train_heads(other, 4, cfg, train_split="train_pbr")
    summary = json.loads((folder / "heads_config.json").read_text())
    assert summary["symmetry_rotations"] == 1 and summary["heads"]["symmetry_aware"] is True


def test_heads_on_augmented_copies(tiny_pose_run, tmp_path):
    """heads.augmented_copies: the copies are a stage of their own, in the latents' row order."""
    import shutil

    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    other = tmp_path / "run"
    shutil.copytree(run_layout.obj_dir(run, o), run_layout.obj_dir(other, o))
    cfg = dataclasses.replace(tiny_pose_run.heads_cfg, augmented_copies=2, max_epochs=20)
    folder = pipeline.train_heads(other, o, cfg, train_split="train_pbr")
    path = run_layout.augmented_latents_path(other, o, "train_pbr", 2, 0)
    lat = ae_latents.load_latents(other, o, "train_pbr")
    mu = run_layout.load_npz(path, "augmented latents")["mu"]
    assert mu.shape == (2, len(lat), 128) and mu.dtype == np.float32
    # The fixture's autoencoder trained without augmentation, so each copy is the clean latent.
    np.testing.assert_allclose(mu, np.stack([lat.mu, lat.mu]), rtol=1e-5, atol=1e-5)
    summary = json.loads((folder / "heads_config.json").read_text())
    assert summary["augmented_copies"] == 2 and summary["heads"]["augmented_copies"] == 2
    assert pipeline.load_heads(other, o).codebook.latents_NxL.shape[0] == summary["n_train"]  # clean only
    before = _mtimes([path, folder / "rotation.npz"])
    pipeline.train_heads(other, o, cfg, train_split="train_pbr")
    assert _mtimes([path, folder / "rotation.npz"]) == before
    # Another number of copies is another file (the first one kept) and redoes the heads.
    pipeline.train_heads(other, o, dataclasses.replace(cfg, augmented_copies=1), train_split="train_pbr")
    one = run_layout.augmented_latents_path(other, o, "train_pbr", 1, 0)
    assert run_layout.load_npz(one, "augmented latents")["mu"].shape[0] == 1
    assert _mtimes([path]) == {path: before[path]}
    assert json.loads((folder / "heads_config.json").read_text())["augmented_copies"] == 1
    # load_augmented reuses the current file.
    again, mu_again = heads_copies.load_augmented(other, o, "train_pbr", 2, 0)
    assert again == path and _mtimes([path]) == {path: before[path]}
    np.testing.assert_array_equal(mu_again, mu)
    # Copies over photo patches (heads.augmented_background_prob): a file of their own, latents
    # that move off the clean ones (the background is all that changed), the record says so.
    bg_cfg = dataclasses.replace(cfg, augmented_background_prob=1.0)
    pipeline.train_heads(other, o, bg_cfg, train_split="train_pbr")
    bg_path = run_layout.augmented_latents_path(other, o, "train_pbr", 2, 0, 1.0)
    assert bg_path.name == "train_pbr_c2_s0_bg1.npz" and _mtimes([path]) == {path: before[path]}
    mu_bg = run_layout.load_npz(bg_path, "augmented latents")["mu"]
    assert mu_bg.shape == mu.shape and np.abs(mu_bg - mu).max() > 1e-3
    summary = json.loads((folder / "heads_config.json").read_text())
    assert summary["augmented_background_prob"] == 1.0 and summary["augmented_copies"] == 2
    # heads.augmented_translation: copies that kept their boxes, a file of their own (the fixture's
    # autoencoder has no window step to leave out, so they equal the copies above), the depth KNN
    # on the clean training rows and theirs, the record says so; a second call reuses it all.
    box_cfg = dataclasses.replace(bg_cfg, augmented_translation=True)
    pipeline.train_heads(other, o, box_cfg, train_split="train_pbr")
    box_path = run_layout.augmented_latents_path(other, o, "train_pbr", 2, 0, 1.0, keep_window=True)
    assert box_path.name == "train_pbr_c2_s0_bg1_box.npz"
    np.testing.assert_array_equal(run_layout.load_npz(box_path, "augmented latents")["mu"], mu_bg)
    assert json.loads(stages.stage_path(box_path).read_text())["inputs"]["keep_window"] is True
    summary = json.loads((folder / "heads_config.json").read_text())
    assert summary["augmented_translation"] is True
    assert pipeline.load_heads(other, o).depth.features.shape[0] == 3 * summary["n_train"]
    before = _mtimes([box_path, folder / "knn.npz"])
    pipeline.train_heads(other, o, box_cfg, train_split="train_pbr")
    assert _mtimes([box_path, folder / "knn.npz"]) == before
    # heads.augmented_occluded_copies: copies whose visible box an occluder shrank, a file of their
    # own with those boxes (inside the crops' boxes), the depth KNN holds them too, with targets
    # t_z * their own diagonals; the record says so and a second call reuses it all.
    occl_cfg = dataclasses.replace(box_cfg, augmented_occluded_copies=1)
    pipeline.train_heads(other, o, occl_cfg, train_split="train_pbr")
    occl_path = run_layout.occluded_latents_path(other, o, "train_pbr", 1, 0)
    assert occl_path.name == "train_pbr_c1_s0_occl.npz" and _mtimes([box_path]) == {box_path: before[box_path]}
    occl = run_layout.load_npz(occl_path, "occluded copies")
    assert occl["mu"].shape == (1, len(lat), 128) and occl["crop_box"].shape == (1, len(lat), 4)
    clean_box = lat.meta["crop_box"]
    assert (occl["crop_box"][0, :, :2] >= clean_box[:, :2] - 1e-3).all()
    assert (occl["crop_box"][0, :, :2] + occl["crop_box"][0, :, 2:] <= clean_box[:, :2] + clean_box[:, 2:] + 1e-3).all()
    assert (occl["crop_box"][0, :, 2:] < clean_box[:, 2:] - 1e-3).any(axis=1).mean() > 0.5  # most cuts made
    record = json.loads(stages.stage_path(folder / "heads_config.json").read_text())["inputs"]
    assert record["heads"]["augmented_occluded_copies"] == 1 and "augmented_occluded_latents" in record
    summary = json.loads((folder / "heads_config.json").read_text())
    assert summary["augmented_occluded_copies"] == 1
    depth = pipeline.load_heads(other, o).depth
    n_train = summary["n_train"]
    assert depth.features.shape[0] == 4 * n_train
    tr = ~lat.is_val
    occl_boxes = occl["crop_box"][0][tr]
    expected = lat.meta["cam_t_m2c"][tr, 2] * readout.depth_target_scale(depth.readout, occl_boxes)
    np.testing.assert_allclose(depth.targets[3 * n_train :], expected, rtol=1e-9)  # one camera: no rescaling
    if depth.readout == "reference":  # [mu, w, h, s]: the copies' own box sizes
        np.testing.assert_allclose(depth.features[3 * n_train :, 128:130], occl_boxes[:, 2:], rtol=1e-12)
    before = _mtimes([occl_path, folder / "knn.npz"])
    pipeline.train_heads(other, o, occl_cfg, train_split="train_pbr")
    assert _mtimes([occl_path, folder / "knn.npz"]) == before


def test_heads_with_more_knn_rows(tiny_pose_run, tmp_path, capsys):
    """knn_splits: another encoded split's crops (here the training shards encoded again under
    another name) join the depth KNN's rows with their box-keeping copies; the MLPs are the same
    bit for bit, the stage is reused, and dropping the split refits."""
    import shutil

    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    other = tmp_path / "run"
    shutil.copytree(run_layout.obj_dir(run, o), run_layout.obj_dir(other, o))
    ae_latents.encode_split(other, o, tiny_pose_run.shard["train_pbr", o], "more_pbr", batch_size=2)
    cfg = dataclasses.replace(tiny_pose_run.heads_cfg, augmented_copies=1, augmented_translation=True, max_epochs=20)
    plain = pipeline.train_heads(other, o, cfg, train_split="train_pbr")
    rotation = (plain / "rotation.npz").read_bytes()
    n_train = json.loads((plain / "heads_config.json").read_text())["n_train"]
    folder = pipeline.train_heads(other, o, cfg, train_split="train_pbr", knn_splits=("more_pbr",))
    summary = json.loads((folder / "heads_config.json").read_text())
    extra = ae_latents.load_latents(other, o, "more_pbr")
    assert summary["knn"]["extra_splits"] == ["more_pbr"]
    assert summary["knn"]["rows"] == 2 * n_train + 2 * len(extra)  # clean + one copy, of each
    depth = pipeline.load_heads(other, o).depth
    expected = extra.meta["cam_t_m2c"][:, 2] * readout.depth_target_scale(depth.readout, extra.meta["crop_box"])
    np.testing.assert_allclose(depth.targets[2 * n_train : 2 * n_train + len(extra)], expected, rtol=1e-9)
    assert (folder / "rotation.npz").read_bytes() == rotation  # only the KNN changed
    record = json.loads(stages.stage_path(folder / "heads_config.json").read_text())["inputs"]
    assert set(record["knn_splits"]["more_pbr"]) == {"latents", "augmented_box_latents"}
    before = _mtimes([folder / "knn.npz"])
    pipeline.train_heads(other, o, cfg, train_split="train_pbr", knn_splits=("more_pbr",))
    assert _mtimes([folder / "knn.npz"]) == before
    pipeline.train_heads(other, o, cfg, train_split="train_pbr")
    assert json.loads((folder / "heads_config.json").read_text())["knn"]["rows"] == 2 * n_train
    with pytest.raises(run_layout.PipelineError, match="no latents of knn split 'nope'"):
        pipeline.train_heads(other, o, cfg, train_split="train_pbr", knn_splits=("nope",))
    with pytest.raises(run_layout.PipelineError, match="is the training split itself"):
        pipeline.train_heads(other, o, cfg, train_split="train_pbr", knn_splits=("train_pbr",))
    # The command line: `cvml train-heads --knn-split` (no copies in the tiny preset's heads).
    from cvmljax import cli

    argv = ["train-heads", str(other), "--preset", "tiny", "--set", "heads.max_epochs=20", "--no-progress"]
    assert cli.main([*argv, "--train-split", "train_pbr", "--knn-split", "more_pbr"]) == 0
    assert f"of {n_train + len(extra)} rows ->" in capsys.readouterr().out


def test_copies_over_photo_patches_refuse_shards_without_masks(tiny_pose_run, tmp_path):
    """Shards made before masks existed: a one-line PipelineError naming the folder, no file written."""
    import shutil

    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    other = tmp_path / "run"
    shutil.copytree(run_layout.obj_dir(run, o), run_layout.obj_dir(other, o))
    old_shards = tmp_path / "old_shards"
    shutil.copytree(tiny_pose_run.shard[("train_pbr", o)], old_shards)
    manifest = json.loads((old_shards / shards.MANIFEST).read_text())
    manifest["has_masks"] = False
    (old_shards / shards.MANIFEST).write_text(json.dumps(manifest))
    for p in old_shards.glob("*.masks.npy"):
        p.unlink()
    info_path = run_layout.latents_path(other, o, "train_pbr").with_suffix(".json")
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "shard_dir": str(old_shards)}))
    assert heads_copies.encode_augmented(other, o, "train_pbr", 1, 0).is_file()  # plain copies need no masks
    with pytest.raises(
        run_layout.PipelineError, match=r"old_shards: heads.augmented_background_prob needs shards with masks"
    ):
        heads_copies.encode_augmented(other, o, "train_pbr", 1, 0, background_prob=1.0, keep_window=True)
    assert not run_layout.augmented_latents_path(other, o, "train_pbr", 1, 0, 1.0, keep_window=True).exists()


def test_a_run_with_its_shards_inside_can_be_moved(tiny_pose_run, tmp_path):
    """Paths inside the run folder are recorded relative to it, so a moved run still evaluates."""
    import shutil

    from cvmljax.run import evaluate

    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    first = tmp_path / "first" / "run"
    shutil.copytree(run, first)
    for split in ("train_pbr", "test"):
        inside = first / "shards" / split
        shutil.copytree(tiny_pose_run.shard[(split, o)], inside)
        ae_latents.encode_split(first, o, inside, split, batch_size=2, force=True)
    recorded = json.loads(run_layout.latents_path(first, o, "test").with_suffix(".json").read_text())
    assert recorded["shard_dir"] == "shards/test"  # the dataset outside stays absolute
    assert Path(recorded["source_root"]).is_absolute()
    assert json.loads((first / "run.json").read_text())["shard_dirs"]["test"][str(o)] == "shards/test"
    moved = tmp_path / "elsewhere" / "run"
    shutil.move(first, moved)
    assert ae_latents.load_latents(moved, o, "test").info["shard_dir"] == str((moved / "shards" / "test").resolve())
    assert run_layout.read_run(moved)["shard_dirs"]["train_pbr"][str(o)] == str(
        (moved / "shards" / "train_pbr").resolve()
    )
    report = evaluate.evaluate_run(moved, "test", overlays=True, crops_per_object=2, images=1)
    assert report["linemod"]["mean"]["instances"] > 0 and report["overlays"]


def test_stage_errors_name_the_missing_file(tiny_pose_run, tmp_path):
    shard = tiny_pose_run.shard[("test", tiny_pose_run.obj_id)]
    with pytest.raises(run_layout.PipelineError, match="no trained autoencoder"):
        ae_latents.encode_split(tmp_path / "empty_run", tiny_pose_run.obj_id, shard, "test")
    with pytest.raises(run_layout.PipelineError, match="holds object"):
        # The AE of object 2 asked to encode object 4's shards.
        run = tmp_path / "wrong"
        import shutil

        shutil.copytree(run_layout.ae_dir(tiny_pose_run.run_dir, tiny_pose_run.obj_id), run_layout.ae_dir(run, 2))
        ae_latents.encode_split(run, 2, tiny_pose_run.shard[("test", tiny_pose_run.other_obj)], "test")
    with pytest.raises(run_layout.PipelineError, match="no latents"):
        pipeline.predict_split(tmp_path / "empty_run", 2, "test")


def test_random_rotations_are_uniform_and_seeded():
    R = readout.random_rotations(4000, 0)
    assert _is_rotation(R)
    np.testing.assert_array_equal(R, readout.random_rotations(4000, 0))
    # Uniform on SO(3): the mean matrix vanishes and the angle has density (1 - cos a) / pi.
    np.testing.assert_allclose(R.mean(axis=0), np.zeros((3, 3)), atol=0.05)
    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(np.mean(angle), np.pi / 2 + 2 / np.pi, atol=0.03)


def test_commands_encode_and_train_heads(tiny_pose_run, capsys):
    from cvmljax import cli

    run, o = tiny_pose_run.run_dir, tiny_pose_run.obj_id
    assert cli.main(["encode", str(run), str(tiny_pose_run.shard[("test", o)]), "--batch-size", "2"]) == 0
    assert "split test" in capsys.readouterr().out
    assert (
        cli.main(
            [
                "train-heads",
                str(run),
                "--preset",
                "tiny",
                "--set",
                "heads.max_epochs=300",
                "--set",
                "heads.epochs_per_chunk=300",
                "--no-progress",
            ]
        )
        == 0
    )
    assert "KNN K =" in capsys.readouterr().out
    assert cli.main(["train-heads", str(run), "--set", "heads.max_epochs=many"]) == 2
    assert "heads.max_epochs: expected int, got 'many'" in capsys.readouterr().err


def test_refined_split_is_scored_cached_and_drawn(tiny_pose_run, tmp_path, capsys):
    run, models = tiny_pose_run.run_dir, tiny_pose_run.root / "models"
    report = refine_run.evaluate_refined(run, "test_lmo", models_dir=models, progress=False)
    rows = report["rows"]
    model_free = rows["model-free cvml"]
    evaluated = json.loads((run_layout.eval_dir(run, "test_lmo") / "report.json").read_text())
    # the model-free row is the evaluation's own figure
    assert model_free["ap_adds"] == evaluated["linemod"]["mean"]["ap_adds"]["cvml"]
    for name in ("refined cvml", "refined codebook", "refined both", "refined hypotheses"):
        assert 0.0 <= rows[name]["ap_adds"] <= 1.0 and rows[name]["ms_per_instance_median"] > 0
        assert 0.0 <= rows[name]["ar_mspd"] <= 1.0
    # the oracle's depth is the truth: its relative depth error is zero
    assert rows["true-depth oracle cvml"]["depth_error_relative_median"] < 1e-9
    md = (run_layout.eval_dir(run, "test_lmo") / "refined.md").read_text()
    assert "| refined hypotheses |" in md and "## Basin" in md
    cached = refine_run.refined_path(run, tiny_pose_run.obj_id, "test_lmo")
    before = cached.stat().st_mtime_ns
    again = refine_run.refine_split(run, tiny_pose_run.obj_id, "test_lmo", models, progress=False)
    assert cached.stat().st_mtime_ns == before  # reused
    assert np.all(again["score_hypotheses"] >= again["start_score_hypotheses"])
    sheet = refine_run.refinement_sheet(run, "test_lmo", models, tmp_path / "sheet.png", per_object=2)
    assert sheet.is_file() and sheet.stat().st_size > 1000
    # The command line, on a copy of the run (the cached refinements come along): `cvml evaluate
    # --run --refine` prints the refined table; --refine without a run is refused in one line.
    import shutil

    from cvmljax import cli

    other = tmp_path / "run_copy"
    shutil.copytree(run, other)
    argv = ["evaluate", "--run", str(other), "--split", "test_lmo", "--no-overlays"]
    assert cli.main([*argv, "--refine", "--models", str(models)]) == 0
    out = capsys.readouterr().out
    assert "| refined hypotheses |" in out and f"refined -> {other}" in out
    assert cli.main(["evaluate", "--results", "r.csv", "--bop-root", str(tiny_pose_run.root), "--refine"]) == 2
    assert "--refine and --models only apply with --run" in capsys.readouterr().err
