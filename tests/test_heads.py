"""Pose heads: sizes, init, the jitted training loop (plateau controller, early stop, best weights),
the symmetry-aware loss, saving."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cvmljax.core import geometry
from cvmljax.pose import heads, readout

# Every training test uses 800 training and 200 validation rows and max_epochs = EPOCHS, so the
# jitted loop compiles once per loss kind (its shapes are the compile key).
N_TRAIN, N_VAL, EPOCHS = 800, 200, 1000


def rotation_problem(n, seed=0, noise=0.01):
    """Latents = a random linear map of the 6D rotation plus noise."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix().astype(np.float32)
    A = rng.normal(size=(6, 128)).astype(np.float32)
    mu = geometry.matrix_to_rot6d(R) @ A + noise * rng.normal(size=(n, 128)).astype(np.float32)
    return mu.astype(np.float32), R


def test_parameter_counts_match_the_paper():
    assert heads.count_params(heads.init_rotation_head(jax.random.key(0))) == 10_966
    assert heads.count_params(heads.init_centre_head(jax.random.key(0))) == 11_338


def test_init_is_pytorch_linear_default():
    head = heads.init_centre_head(jax.random.key(3))
    for layer, fan_in in zip(head.layers, heads.CENTRE_SIZES[:-1]):
        bound = 1.0 / math.sqrt(fan_in)
        for leaf in (layer["kernel"], layer["bias"]):
            leaf = np.asarray(leaf)
            assert np.all(np.abs(leaf) <= bound)
        # Uniform over the whole interval, not a narrower one (checked where there are enough draws).
        if layer["kernel"].size >= 128:
            assert np.abs(np.asarray(layer["kernel"])).max() > 0.9 * bound
    assert not np.allclose(head.layers[0]["kernel"], heads.init_centre_head(jax.random.key(4)).layers[0]["kernel"])


def test_rotation_head_learns_a_synthetic_latent_problem():
    mu, R = rotation_problem(N_TRAIN + N_VAL)
    cfg = dataclasses.replace(heads.tiny(), max_epochs=EPOCHS)
    head, hist = heads.train_rotation_head(mu[:800], R[:800], mu[800:], R[800:], cfg, jax.random.key(0))
    assert hist["epochs"] <= EPOCHS
    R_pred = heads.predict_rotation(head, mu[800:])
    err = np.abs(R_pred - R[800:]).mean()
    # A constant prediction scores ~0.5 here; the latent holds the rotation almost linearly.
    assert err < 0.05, err
    np.testing.assert_allclose(err, hist["best_val_loss"], rtol=1e-4)
    assert hist["train_loss"].shape == hist["val_loss"].shape == hist["lr"].shape == (hist["epochs"],)
    np.testing.assert_allclose(
        np.einsum("nij,nkj->nik", R_pred, R_pred), np.broadcast_to(np.eye(3), R_pred.shape), atol=1e-5
    )


def centre_problem(n, seed=0):
    rng = np.random.default_rng(seed)
    mu = rng.normal(size=(n, 128)).astype(np.float32)
    wh = rng.uniform(40, 160, size=(n, 2))
    xy = rng.uniform(0, 480, size=(n, 2))
    boxes = np.concatenate([xy, wh], axis=1).astype(np.float32)
    # The centre sits inside the box, offset by a latent-dependent fraction of its size.
    offset = np.tanh(mu[:, :2]) * 0.2
    centre = (xy + wh * (0.5 + offset)).astype(np.float32)
    return readout.centre_features(mu, boxes), centre


# The paper's lr: raw box pixels (~100s) make larger steps erratic.
CENTRE_CFG = dataclasses.replace(heads.tiny(), max_epochs=EPOCHS, learning_rate=1e-3, lr_floor=1e-5)


@pytest.fixture(scope="module")
def centre_run():
    x, c = centre_problem(N_TRAIN + N_VAL)
    head, hist = heads.train_centre_head(x[:800], c[:800], x[800:], c[800:], CENTRE_CFG, jax.random.key(1))
    return x, c, head, hist


def test_centre_head_learns_on_raw_pixel_inputs(centre_run):
    x, c, head, hist = centre_run
    assert x.shape == (1000, 133)
    err = np.abs(heads.predict_centre(head, x[800:]) - c[800:]).mean()
    baseline = np.abs(c[800:] - c[:800].mean(0)).mean()
    assert err < 0.1 * baseline, (err, baseline)


def test_standardized_inputs_option_keeps_training_statistics(centre_run):
    x, c, raw_head, _ = centre_run
    cfg = dataclasses.replace(CENTRE_CFG, standardize_inputs=True)
    head, _ = heads.train_centre_head(x[:800], c[:800], x[800:], c[800:], cfg, jax.random.key(1))
    np.testing.assert_allclose(head.in_shift, x[:800].astype(np.float64).mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(head.in_scale, x[:800].astype(np.float64).std(0), rtol=1e-4)
    np.testing.assert_array_equal(raw_head.in_shift, 0.0)
    np.testing.assert_array_equal(raw_head.in_scale, 1.0)


def reference_schedule(val_losses, cfg):
    """The reference loop's controller in plain Python (torch ReduceLROnPlateau + mlp_r.py's stop rule),
    replayed on a validation-loss sequence -> (lr used per epoch, best epoch, stop epoch or None)."""
    lr, sched_best, num_bad = cfg.learning_rate, math.inf, 0
    best, best_epoch, no_improve = math.inf, -1, 0
    lrs = []
    for epoch, val in enumerate(val_losses):
        lrs.append(lr)
        if val < sched_best * (1 - cfg.plateau_threshold):
            sched_best, num_bad = val, 0
        else:
            num_bad += 1
        if num_bad > cfg.plateau_patience:
            new_lr = max(lr * cfg.plateau_factor, cfg.lr_floor)
            if lr - new_lr > cfg.plateau_min_delta:
                lr = new_lr
            num_bad = 0
        if best > val:
            best, best_epoch, no_improve = val, epoch, 0
        elif best < val and np.float32(lr) == np.float32(cfg.lr_floor):
            no_improve += 1
        if no_improve == cfg.early_stop_patience:
            return np.array(lrs), best_epoch, epoch
    return np.array(lrs), best_epoch, None


def test_early_stop_fires_and_the_controller_matches_the_reference_loop():
    # Validation targets unrelated to the inputs: the validation loss soon stops improving.
    mu, R = rotation_problem(N_TRAIN, seed=5)
    mu_val, _ = rotation_problem(N_VAL, seed=6)
    _, R_other = rotation_problem(N_VAL, seed=7)
    cfg = dataclasses.replace(
        heads.tiny(),
        learning_rate=1e-2,
        plateau_patience=5,
        early_stop_patience=15,
        lr_floor=1e-3,
        max_epochs=EPOCHS,
        epochs_per_chunk=64,
    )
    head, hist = heads.train_rotation_head(mu, R, mu_val, R_other, cfg, jax.random.key(0))
    assert hist["stopped_early"]
    assert hist["epochs"] < cfg.max_epochs
    lrs, best_epoch, stop_epoch = reference_schedule(hist["val_loss"].astype(np.float64), cfg)
    assert stop_epoch == hist["epochs"] - 1
    assert best_epoch == hist["best_epoch"] == int(np.argmin(hist["val_loss"]))
    np.testing.assert_allclose(hist["lr"], lrs, rtol=1e-6)
    assert hist["lr"][-1] == pytest.approx(cfg.lr_floor)
    assert hist["lr"][0] == pytest.approx(cfg.learning_rate)
    # The returned weights are those of the best validation epoch, not the last.
    assert hist["best_epoch"] < hist["epochs"] - 1
    best_loss = np.abs(heads.predict_rotation(head, mu_val) - R_other).mean()
    np.testing.assert_allclose(best_loss, hist["val_loss"][hist["best_epoch"]], rtol=1e-5)
    assert best_loss < hist["val_loss"][-1]

    # Chunking (the progress granularity) changes nothing: same epochs, losses and weights.
    head_b, hist_b = heads.train_rotation_head(
        mu, R, mu_val, R_other, dataclasses.replace(cfg, epochs_per_chunk=7), jax.random.key(0)
    )
    assert hist_b["epochs"] == hist["epochs"]
    np.testing.assert_array_equal(hist_b["val_loss"], hist["val_loss"])
    for a, b in zip(jax.tree.leaves(head), jax.tree.leaves(head_b)):
        np.testing.assert_array_equal(a, b)

    # Without the early stop, max_epochs ends the run (same compiled loop: the schedule is traced).
    capped = dataclasses.replace(cfg, early_stop_patience=10**6, epochs_per_chunk=400)
    _, hist_c = heads.train_rotation_head(mu, R, mu_val, R_other, capped, jax.random.key(0))
    assert hist_c["epochs"] == EPOCHS and not hist_c["stopped_early"]
    np.testing.assert_array_equal(hist_c["val_loss"][: hist["epochs"]], hist["val_loss"])


def test_symmetric_loss_is_zero_for_a_symmetric_equivalent_prediction():
    _, R = rotation_problem(50, seed=8)
    # A 180-degree flip about z and a 90-degree turn about x: a discrete symmetry set.
    sym = np.stack(
        [
            Rotation.from_euler("z", 180, degrees=True).as_matrix(),
            Rotation.from_euler("x", 90, degrees=True).as_matrix(),
        ]
    ).astype(np.float32)
    which = np.arange(50) % 3  # identity, the flip or the turn per sample
    S_all = np.concatenate([np.eye(3, dtype=np.float32)[None], sym])[which]
    pred6 = geometry.matrix_to_rot6d(R @ S_all)
    plain = float(heads.rotation_l1_loss(pred6, R))
    symmetric = float(heads.symmetric_rotation_l1_loss(pred6, R, sym))
    assert plain > 0.1
    assert symmetric < 1e-6
    # Without its symmetry a sample keeps its error: the min runs over the given set only.
    only_flip = float(heads.symmetric_rotation_l1_loss(pred6, R, sym[:1]))
    assert only_flip > 1e-2


def test_symmetry_aware_training_on_a_symmetric_problem():
    # The object looks the same under a 180-degree flip about z: latents see R and R Rz(pi) alike.
    n = N_TRAIN + N_VAL
    _, R = rotation_problem(n, seed=9)
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix().astype(np.float32)
    rng = np.random.default_rng(9)
    # Canonical representative: the one of {R, R flip} whose (0, 0) entry is larger; latents see only it.
    canon = np.where((R[:, 0, 0] >= (R @ flip)[:, 0, 0])[:, None, None], R, R @ flip)
    mu = geometry.matrix_to_rot6d(canon) @ rng.normal(size=(6, 128)).astype(np.float32)
    R_gt = np.where(rng.random(n)[:, None, None] < 0.5, canon, canon @ flip).astype(np.float32)
    cfg = dataclasses.replace(heads.tiny(), max_epochs=EPOCHS, symmetry_aware=True)
    head, hist = heads.train_rotation_head(
        mu[:800], R_gt[:800], mu[800:], R_gt[800:], cfg, jax.random.key(0), symmetries=flip[None]
    )
    R_pred = heads.predict_rotation(head, mu[800:])
    sym_err = np.minimum(np.abs(R_pred - R_gt[800:]).mean((1, 2)), np.abs(R_pred - R_gt[800:] @ flip).mean((1, 2)))
    assert sym_err.mean() < 0.1, sym_err.mean()


def test_config_and_input_errors_are_clear():
    mu, R = rotation_problem(20)
    with pytest.raises(heads.HeadsError, match="symmetry_aware is False"):
        heads.train_rotation_head(mu, R, mu, R, heads.tiny(), jax.random.key(0), symmetries=np.eye(3)[None])
    with pytest.raises(heads.HeadsError, match="no symmetries"):
        heads.train_rotation_head(
            mu, R, mu, R, dataclasses.replace(heads.tiny(), symmetry_aware=True), jax.random.key(0)
        )
    # the head takes the latent width of its training latents (128 in the paper); others must match
    with pytest.raises(heads.HeadsError, match=r"mu_val: expected shape \(N>0, 64\), got \(20, 128\)"):
        heads.train_rotation_head(mu[:, :64], R, mu, R, heads.tiny(), jax.random.key(0))
    with pytest.raises(heads.HeadsError, match="differ in rows"):
        heads.train_rotation_head(mu[:10], R, mu, R, heads.tiny(), jax.random.key(0))
    bad = mu.copy()
    bad[3, 4] = np.nan
    with pytest.raises(heads.HeadsError, match="non-finite"):
        heads.train_rotation_head(bad, R, mu, R, heads.tiny(), jax.random.key(0))
    with pytest.raises(heads.HeadsError, match="max\\(w, h\\) <= 0"):
        readout.centre_features(mu[:1], np.zeros((1, 4)))
    with pytest.raises(heads.HeadsError, match="plateau_factor"):
        heads.HeadsConfig(plateau_factor=1.5)


def test_diverging_training_raises_with_the_epoch():
    x, c = centre_problem(N_TRAIN + N_VAL)
    cfg = dataclasses.replace(heads.tiny(), learning_rate=1e30, lr_floor=1e29, max_epochs=EPOCHS)
    with pytest.raises(heads.HeadsError, match="non-finite loss at epoch 0"):
        heads.train_centre_head(x[:800] * 1e30, c[:800], x[800:], c[800:], cfg, jax.random.key(0))


def test_save_and_load_round_trip(tmp_path):
    head = heads.init_rotation_head(jax.random.key(0))
    meta = {"obj_id": 5, "config": heads.config_dict(heads.paper())}
    path = heads.save_head(tmp_path / "rotation.npz", head, meta)
    loaded, meta_back = heads.load_head(path)
    assert meta_back == meta
    for a, b in zip(jax.tree.leaves(head), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(a, b)
    assert not list(tmp_path.glob("*.tmp"))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(heads.HeadsError, match="junk.npz"):
        heads.load_head(tmp_path / "junk.npz")


def fake_meta(n, seed=0):
    rng = np.random.default_rng(seed)
    K = np.tile(np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]]), (n, 1, 1))
    K[1::2, 0, 0] = 600.0  # per-row cameras
    t = np.column_stack([rng.uniform(-80, 80, n), rng.uniform(-80, 80, n), rng.uniform(500, 1200, n)])
    box = np.column_stack([rng.uniform(0, 400, (n, 2)), rng.uniform(30, 150, (n, 2))])
    return {
        "cam_R_m2c": Rotation.random(n, random_state=seed).as_matrix(),
        "cam_t_m2c": t,
        "K": K,
        "crop_box": box,
        "crop_scale": 128.0 / box[:, 2:].max(axis=1),
        "inst_idx": np.arange(n),
    }


class _Latents:
    """What readout.fit_heads reads of a ae_latents.Latents: mu, the shard metadata, the info."""

    def __init__(self, mu, meta, info):
        self.mu, self.meta, self.info = mu, meta, info

    def __len__(self):
        return len(self.mu)


def test_fit_heads_builds_the_reference_inputs_and_targets():
    """The heads' inputs and targets as readout.fit_heads builds them (the one feature builder)."""
    meta = fake_meta(6)
    mu = np.random.default_rng(0).normal(size=(6, 128)).astype(np.float32)
    features = readout.centre_features(mu, meta["crop_box"], crop_size=128)
    centre = geometry.centre_from_translation(meta["cam_t_m2c"], meta["K"])
    assert features.shape == (6, 133)
    np.testing.assert_allclose(features[:, 128:132], meta["crop_box"], rtol=1e-6)
    np.testing.assert_allclose(features[:, 132], meta["crop_scale"], rtol=1e-6)
    # Row 1 has fx = 600: x_c = 600 t_x / t_z + 325.3.
    t = meta["cam_t_m2c"][1]
    np.testing.assert_allclose(centre[1], [600.0 * t[0] / t[2] + 325.3, 573.6 * t[1] / t[2] + 242.0], rtol=1e-6)
    cfg = heads.tiny()
    bad = dict(meta, inst_idx=np.array([0, 1, -1, 3, 4, 5]))
    with pytest.raises(readout.ReadoutError, match="inst_idx -1"):
        readout.fit_heads(_Latents(mu, bad, {"image_size": 128}), np.arange(4), np.arange(4, 6), cfg, obj_id=1)
    with pytest.raises(readout.ReadoutError, match="lacks field 'K'"):
        no_K = {k: v for k, v in meta.items() if k != "K"}
        readout.fit_heads(_Latents(mu, no_K, {"image_size": 128}), np.arange(4), np.arange(4, 6), cfg, obj_id=1)


def test_fit_heads_trains_both():
    n = N_TRAIN + N_VAL
    meta = fake_meta(n, seed=1)
    mu = np.random.default_rng(1).normal(size=(n, 128)).astype(np.float32)
    # Targets unrelated to random latents: both stop early, after a few dozen epochs.
    cfg = dataclasses.replace(heads.tiny(), max_epochs=EPOCHS)
    out = readout.fit_heads(
        _Latents(mu, meta, {"image_size": 128}), np.arange(N_TRAIN), np.arange(N_TRAIN, n), cfg, obj_id=1, seed=0
    )
    assert heads.count_params(out.heads.rotation) == 10_966 and heads.count_params(out.heads.centre) == 11_338
    assert out.rotation_history["stopped_early"] and out.centre_history["stopped_early"]


def test_fit_heads_on_augmented_copies():
    """augmented_copies: the rotation MLP sees the copies; the codebook, centre and depth do not."""
    n, n_tr = 120, 100
    meta = fake_meta(n, seed=2)
    mu = np.random.default_rng(2).normal(size=(n, 128)).astype(np.float32)
    lat, tr, va = _Latents(mu, meta, {"image_size": 128}), np.arange(n_tr), np.arange(n_tr, n)
    cfg = dataclasses.replace(heads.tiny(), max_epochs=200, epochs_per_chunk=200)
    clean = readout.fit_heads(lat, tr, va, cfg, obj_id=1, seed=0)
    two = dataclasses.replace(cfg, augmented_copies=2)
    with pytest.raises(readout.ReadoutError, match=r"augmented latents of shape \(2, 120, 128\), got None"):
        readout.fit_heads(lat, tr, va, two, obj_id=1, seed=0)
    with pytest.raises(readout.ReadoutError, match=r"got \(1, 120, 128\)"):
        readout.fit_heads(lat, tr, va, two, obj_id=1, seed=0, augmented_mu=mu[None])
    # Copies equal to the clean latents: the same full-batch mean losses from the same start (the
    # first epochs agree up to float summation order; lr 1e-2 on random targets is chaotic after
    # that), and the same codebook, centre MLP and KNN as without copies.
    same = readout.fit_heads(lat, tr, va, two, obj_id=1, seed=0, augmented_mu=np.stack([mu, mu]))
    for k in ("train_loss", "val_loss"):
        np.testing.assert_allclose(same.rotation_history[k][:2], clean.rotation_history[k][:2], atol=1e-5)
    np.testing.assert_array_equal(same.heads.codebook.latents_NxL, clean.heads.codebook.latents_NxL)
    for a, b in zip(jax.tree_util.tree_leaves(same.heads.centre), jax.tree_util.tree_leaves(clean.heads.centre)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert same.heads.depth.k == clean.heads.depth.k
    # Other copies move the rotation MLP, not the codebook.
    moved = mu + np.random.default_rng(4).normal(scale=0.5, size=mu.shape).astype(np.float32)
    other = readout.fit_heads(lat, tr, va, two, obj_id=1, seed=0, augmented_mu=np.stack([moved, moved]))
    np.testing.assert_array_equal(other.heads.codebook.latents_NxL, clean.heads.codebook.latents_NxL)
    for k in ("train_loss", "val_loss"):  # the MLP trains and early-stops on them
        assert abs(other.rotation_history[k][0] - clean.rotation_history[k][0]) > 1e-4
    for a, b in zip(jax.tree_util.tree_leaves(other.heads.centre), jax.tree_util.tree_leaves(clean.heads.centre)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A negative count is refused where the config is made, and so are background copies
    # without copies or a probability outside [0, 1].
    with pytest.raises(heads.HeadsError, match="augmented_copies"):
        dataclasses.replace(cfg, augmented_copies=-1)
    with pytest.raises(heads.HeadsError, match="needs augmented_copies > 0"):
        dataclasses.replace(cfg, augmented_background_prob=0.5)
    with pytest.raises(heads.HeadsError, match=r"augmented_background_prob: expected a probability in \[0, 1\]"):
        dataclasses.replace(two, augmented_background_prob=1.5)
    assert dataclasses.replace(two, augmented_background_prob=1.0).augmented_background_prob == 1.0


def test_fit_heads_translation_on_copies_that_kept_their_boxes():
    """augmented_translation: the centre MLP and the depth KNN fit on the box-keeping copies too;
    the rotation MLP (its own copies) and the codebook are what they are without it."""
    n, n_tr = 120, 100
    meta = fake_meta(n, seed=5)
    mu = np.random.default_rng(5).normal(size=(n, 128)).astype(np.float32)
    lat, tr, va = _Latents(mu, meta, {"image_size": 128}), np.arange(n_tr), np.arange(n_tr, n)
    cfg = dataclasses.replace(heads.tiny(), max_epochs=200, epochs_per_chunk=200, depth_readout="size_ratio")
    two = dataclasses.replace(cfg, augmented_copies=2)
    both = dataclasses.replace(two, augmented_translation=True)
    rot_copies = np.stack([mu + 0.1, mu - 0.1])
    with pytest.raises(readout.ReadoutError, match=r"copies that kept their boxes, of shape \(2, 120, 128\), got None"):
        readout.fit_heads(lat, tr, va, both, obj_id=1, seed=0, augmented_mu=rot_copies)
    with pytest.raises(heads.HeadsError, match="augmented_translation: needs augmented_copies > 0"):
        dataclasses.replace(cfg, augmented_translation=True)
    moved = [mu + np.random.default_rng(6 + c).normal(scale=0.5, size=mu.shape).astype(np.float32) for c in range(2)]
    plain = readout.fit_heads(lat, tr, va, two, obj_id=1, seed=0, augmented_mu=rot_copies)
    out = readout.fit_heads(
        lat, tr, va, both, obj_id=1, seed=0, augmented_mu=rot_copies, augmented_box_mu=np.stack(moved)
    )
    for a, b in zip(jax.tree_util.tree_leaves(out.heads.rotation), jax.tree_util.tree_leaves(plain.heads.rotation)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(out.heads.codebook.latents_NxL, plain.heads.codebook.latents_NxL)
    # The depth KNN holds the clean training rows, then each copy's: the same boxes, depths and
    # latent scaling (from the clean latents), so a copy's neighbour entry differs only in mu.
    depth, clean_depth = out.heads.depth, plain.heads.depth
    assert depth.features.shape == (3 * n_tr, 129) and clean_depth.features.shape == (n_tr, 129)
    np.testing.assert_array_equal(depth.mu_scale, clean_depth.mu_scale)
    np.testing.assert_array_equal(depth.targets, np.tile(clean_depth.targets, 3))
    np.testing.assert_array_equal(depth.features[:n_tr], clean_depth.features)
    np.testing.assert_allclose(depth.features[n_tr : 2 * n_tr, :128], moved[0][:n_tr] / depth.mu_scale, rtol=1e-12)
    np.testing.assert_array_equal(depth.features[n_tr:, 128], np.tile(clean_depth.features[:, 128], 2))
    # The centre MLP trains and early-stops on the clean rows and the copies of the same rows.
    for k in ("train_loss", "val_loss"):
        assert not np.array_equal(out.centre_history[k], plain.centre_history[k]), k
    moved_kernel = out.heads.centre.layers[0]["kernel"]
    assert np.abs(np.asarray(moved_kernel) - np.asarray(plain.heads.centre.layers[0]["kernel"])).max() > 1e-4
    # Copies equal to the clean latents: the same centre losses from the same start.
    same = readout.fit_heads(
        lat, tr, va, both, obj_id=1, seed=0, augmented_mu=rot_copies, augmented_box_mu=np.stack([mu, mu])
    )
    for k in ("train_loss", "val_loss"):
        np.testing.assert_allclose(same.centre_history[k][:2], plain.centre_history[k][:2], atol=1e-5)


def test_stack_copies_layout():
    """Copy after copy, each with the chosen rows in order; labels tiled the same way."""
    copies = np.arange(2 * 5 * 3, dtype=np.float32).reshape(2, 5, 3)
    labels = np.arange(5) * 10
    x, lab = readout.stack_copies(copies, np.array([4, 1]), labels)
    np.testing.assert_array_equal(x, np.stack([copies[0, 4], copies[0, 1], copies[1, 4], copies[1, 1]]))
    np.testing.assert_array_equal(lab, [40, 10, 40, 10])
    mask = np.array([True, False, True, False, False])  # boolean rows as fit_heads passes them
    x_clean, lab_clean = readout._with_copies(copies[0], copies[1:], mask, labels)
    np.testing.assert_array_equal(x_clean, np.stack([copies[0, 0], copies[0, 2], copies[1, 0], copies[1, 2]]))
    np.testing.assert_array_equal(lab_clean, [0, 20, 0, 20])


def test_fit_heads_translation_on_occluded_copies_with_their_own_boxes():
    """augmented_occluded_copies: the centre MLP and the depth KNN also fit on copies whose boxes an
    occluder shrank, each neighbour with its own box; the box-keeping copies and the rotation MLP
    are what they are without them."""
    n, n_tr = 120, 100
    meta = fake_meta(n, seed=7)
    mu = np.random.default_rng(7).normal(size=(n, 128)).astype(np.float32)
    lat, tr, va = _Latents(mu, meta, {"image_size": 128}), np.arange(n_tr), np.arange(n_tr, n)
    cfg = dataclasses.replace(
        heads.tiny(), max_epochs=200, epochs_per_chunk=200, depth_readout="size_ratio", augmented_copies=1,
        augmented_translation=True,
    )  # fmt: skip
    occl = dataclasses.replace(cfg, augmented_occluded_copies=2)
    rot, box = mu[None] + 0.1, mu[None] - 0.1
    with pytest.raises(heads.HeadsError, match="augmented_occluded_copies: expected an integer >= 0"):
        dataclasses.replace(cfg, augmented_occluded_copies=-1)
    with pytest.raises(readout.ReadoutError, match=r"augmented_occluded_copies=2 needs occluded latents and boxes"):
        readout.fit_heads(lat, tr, va, occl, obj_id=1, seed=0, augmented_mu=rot, augmented_box_mu=box)
    shrunk = np.array(meta["crop_box"], np.float64)
    shrunk[:, 2] *= 0.6  # cut from the right: the box is 60 % as wide
    occ_mu = np.stack([mu + 0.2, mu - 0.2])
    occ_boxes = np.stack([shrunk, meta["crop_box"]])  # the second copy's cut was not made
    plain = readout.fit_heads(lat, tr, va, cfg, obj_id=1, seed=0, augmented_mu=rot, augmented_box_mu=box)
    out = readout.fit_heads(
        lat, tr, va, occl, obj_id=1, seed=0, augmented_mu=rot, augmented_box_mu=box, occluded_mu=occ_mu,
        occluded_boxes=occ_boxes,
    )  # fmt: skip
    for a, b in zip(jax.tree_util.tree_leaves(out.heads.rotation), jax.tree_util.tree_leaves(plain.heads.rotation)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    depth, before = out.heads.depth, plain.heads.depth
    assert depth.features.shape == (4 * n_tr, 129) and before.features.shape == (2 * n_tr, 129)
    np.testing.assert_array_equal(depth.features[: 2 * n_tr], before.features)  # clean and box copies as before
    np.testing.assert_array_equal(depth.targets[: 2 * n_tr], before.targets)
    # The occluded copies: their own boxes' shape feature, and targets t_z (in the training camera)
    # times their own diagonals, where the clean rows' are times the crops'.
    ratio = readout.box_diagonal(shrunk[:n_tr]) / readout.box_diagonal(meta["crop_box"][:n_tr])
    np.testing.assert_allclose(depth.targets[2 * n_tr : 3 * n_tr], before.targets[:n_tr] * ratio, rtol=1e-12)
    np.testing.assert_allclose(depth.targets[3 * n_tr :], before.targets[:n_tr], rtol=1e-12)
    aspect = readout.ASPECT_WEIGHT * np.log(shrunk[:n_tr, 2] / shrunk[:n_tr, 3])
    np.testing.assert_allclose(depth.features[2 * n_tr : 3 * n_tr, 128], aspect, rtol=1e-12)
    np.testing.assert_allclose(depth.features[2 * n_tr : 3 * n_tr, :128], (mu[:n_tr] + 0.2) / depth.mu_scale, rtol=1e-6)
    # The centre MLP trains on them too.
    assert not np.array_equal(out.centre_history["train_loss"], plain.centre_history["train_loss"])
