"""The depth read-outs (cvmljax.pose.knn.DEPTH_READOUTS): the reference's KNN and the size-ratio one."""

from __future__ import annotations

import numpy as np
import pytest

from cvmljax.core import crop, geometry
from cvmljax.pose import heads, knn, readout

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _pinhole_samples(rng, n, depths, views=8, latent_dim=6):
    """Crops of `views` distinct views (a latent code per view, a box whose size is f * extent / t_z):
    the pinhole case where t_z times the box diagonal is one number per view."""
    codes = rng.normal(size=(views, latent_dim)) * 3.0
    extents = rng.uniform(60.0, 140.0, (views, 2))  # mm: the object's width and height in that view
    view = rng.integers(0, views, n)
    t_z = rng.choice(depths, n) if np.ndim(depths) else np.full(n, float(depths))
    wh = extents[view] * K[0, 0] / t_z[:, None]
    boxes = np.concatenate([np.full((n, 2), 100.0), wh], axis=1)
    centres = np.full((n, 2), 300.0)
    t = geometry.translation_from_centre_depth(centres, t_z, K)
    meta = {
        "cam_t_m2c": t,
        "K": np.repeat(K[None], n, axis=0),
        "crop_box": boxes,
        "crop_scale": crop.crop_scale(boxes, 64),
    }
    return codes[view] + rng.normal(0.0, 0.01, (n, latent_dim)), meta, t_z


def test_size_ratio_reads_the_depth_of_a_view_seen_at_other_distances():
    """Trained at 600-1000 mm, queried at 1400 mm: the size ratio is exact, the reference KNN
    (neighbours in [mu, w, h, s]) cannot go beyond its training depths."""
    rng = np.random.default_rng(0)
    mu, meta, _ = _pinhole_samples(rng, 400, np.array([600.0, 700.0, 800.0, 900.0, 1000.0]))
    rows = np.arange(400)
    tr, va = rows < 300, rows >= 300
    q_rng = np.random.default_rng(0)  # the same view codes and extents as training
    mu_q, meta_q, t_q = _pinhole_samples(q_rng, 50, 1400.0)
    ratio_model, _, _ = readout.fit_depth(mu, meta, tr, va, "size_ratio")
    ref_model, _, _ = readout.fit_depth(mu, meta, tr, va, "reference")
    assert ratio_model.readout == "size_ratio" and ref_model.readout == "reference"
    z_ratio = readout.predict_depth(ratio_model, mu_q, meta_q["crop_box"], meta_q["crop_scale"])
    z_ref = readout.predict_depth(ref_model, mu_q, meta_q["crop_box"], meta_q["crop_scale"])
    np.testing.assert_allclose(z_ratio, t_q, rtol=1e-3)
    assert np.all(z_ref <= 1000.0 + 1e-9)  # a weighted mean of training depths


def test_size_ratio_features_ignore_box_size_but_not_shape():
    mu = np.random.default_rng(1).normal(size=(3, 4))
    scale = np.full(4, 2.0)
    boxes = np.array([[0.0, 0.0, 40.0, 20.0], [5.0, 5.0, 80.0, 40.0], [0.0, 0.0, 20.0, 40.0]])
    f = readout.depth_features("size_ratio", mu, boxes, crop.crop_scale(boxes, 64), scale)
    np.testing.assert_allclose(f[:, :4], mu / 2.0)
    assert f[0, 4] == pytest.approx(f[1, 4]) and f[0, 4] == pytest.approx(-f[2, 4])
    assert f[0, 4] == pytest.approx(readout.ASPECT_WEIGHT * np.log(2.0))
    ref = readout.depth_features("reference", mu, boxes, crop.crop_scale(boxes, 64))
    np.testing.assert_array_equal(ref, readout.knn_features(mu, boxes, crop.crop_scale(boxes, 64)))
    with pytest.raises(readout.ReadoutError, match="expected one of"):
        readout.depth_features("box", mu, boxes, crop.crop_scale(boxes, 64))
    with pytest.raises(readout.ReadoutError, match="needs mu_scale"):
        readout.depth_features("size_ratio", mu, boxes, crop.crop_scale(boxes, 64))


def test_a_size_ratio_model_saves_and_loads_with_its_kind(tmp_path):
    rng = np.random.default_rng(2)
    model = knn.KnnDepthModel(
        rng.normal(size=(30, 5)), rng.uniform(1e4, 5e4, 30), k=4, readout="size_ratio", mu_scale=np.full(4, 0.5)
    )
    model.save(tmp_path / "knn.npz")
    loaded = knn.KnnDepthModel.load(tmp_path / "knn.npz")
    assert loaded.readout == "size_ratio" and loaded.k == 4
    np.testing.assert_array_equal(loaded.mu_scale, model.mu_scale)
    q = rng.normal(size=(6, 5))
    np.testing.assert_array_equal(loaded.predict(q), model.predict(q))


def test_a_version_1_file_loads_as_the_reference_readout(tmp_path):
    """Models saved before the read-out had a kind still load, as what they were."""
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(20, 7)), rng.uniform(400, 1500, 20)
    np.savez(tmp_path / "old.npz", features=x, targets=y, k=np.int64(3), format_version=np.int64(1))
    model = knn.KnnDepthModel.load(tmp_path / "old.npz")
    assert model.readout == "reference" and model.mu_scale is None
    np.testing.assert_array_equal(model.predict(x[:4]), knn.knn_predict(x, y, x[:4], 3))


def test_bad_models_and_configs_are_refused():
    x, y = np.zeros((5, 3)), np.ones(5)
    with pytest.raises(knn.KnnError, match="readout: expected one of"):
        knn.KnnDepthModel(x, y, k=1, readout="box")
    with pytest.raises(knn.KnnError, match="has no mu_scale"):
        knn.KnnDepthModel(x, y, k=1, readout="size_ratio")
    with pytest.raises(knn.KnnError, match="takes no mu_scale"):
        knn.KnnDepthModel(x, y, k=1, mu_scale=np.ones(2))
    with pytest.raises(knn.KnnError, match="finite positive"):
        knn.KnnDepthModel(x, y, k=1, readout="size_ratio", mu_scale=np.zeros(2))
    with pytest.raises(heads.HeadsError, match="depth_readout"):
        heads.HeadsConfig(depth_readout="box")


def test_heads_overrides_parse_each_fields_type():
    items = ("heads.depth_readout=size_ratio", "heads.max_epochs=77", "heads.symmetry_aware=yes")
    cfg = heads.with_overrides(heads.demo(), *items)
    assert (cfg.depth_readout, cfg.max_epochs, cfg.symmetry_aware) == ("size_ratio", 77, True)
    assert cfg.plateau_patience == heads.demo().plateau_patience
    with pytest.raises(heads.HeadsError, match=r"unknown field heads.depth \(known: learning_rate, "):
        heads.with_overrides(heads.demo(), "heads.depth=size_ratio")
    with pytest.raises(heads.HeadsError, match="expected SECTION.FIELD=VALUE, e.g. heads."):
        heads.with_overrides(heads.demo(), "depth_readout=size_ratio")  # the section is part of the grammar
    with pytest.raises(heads.HeadsError, match="heads.max_epochs: expected int, got 'many'"):
        heads.with_overrides(heads.demo(), "heads.max_epochs=many")


def test_extra_rows_join_the_neighbours_and_change_nothing_else():
    """readout.DepthRows: other crops' rows are training rows of the KNN (the reference KNN fitted on
    them as training rows is the same model), K is chosen on the same validation rows, and the
    size-ratio scaling stays the training rows'."""
    rng = np.random.default_rng(3)
    mu, meta, _ = _pinhole_samples(rng, 300, np.array([600.0, 800.0, 1000.0]))
    rows = np.arange(300)
    tr, va, extra = rows < 150, (rows >= 150) & (rows < 200), rows >= 200
    sub = lambda m: {k: v[extra] for k, v in m.items()}  # noqa: E731
    more = readout.DepthRows(mu=mu[extra], meta=sub(meta))
    joined, errors, _ = readout.fit_depth(mu, meta, tr, va, "reference", extra_rows=(more,))
    order = np.concatenate([rows[tr | va], rows[extra]])  # the extra rows after the split's own
    alone, alone_errors, _ = readout.fit_depth(
        mu[order], {k: v[order] for k, v in meta.items()}, tr[order] | extra[order], va[order], "reference"
    )
    np.testing.assert_array_equal(joined.features, alone.features)
    np.testing.assert_array_equal(joined.targets, alone.targets)
    np.testing.assert_array_equal(errors, alone_errors)
    assert joined.k == alone.k and len(joined.features) == tr.sum() + extra.sum()
    without, _, _ = readout.fit_depth(mu, meta, tr, va, "size_ratio")
    with_rows, _, _ = readout.fit_depth(mu, meta, tr, va, "size_ratio", extra_rows=(more,))
    np.testing.assert_array_equal(with_rows.mu_scale, without.mu_scale)
    np.testing.assert_array_equal(with_rows.features[: tr.sum()], without.features)
    # Copies of the extra rows with their own boxes: targets t_z times their own diagonals.
    boxes = meta["crop_box"][extra] * np.array([1.0, 1.0, 0.5, 0.5])
    copied = readout.DepthRows(mu=mu[extra], meta=sub(meta), copies=mu[extra][None], copy_boxes=boxes[None])
    model, _, _ = readout.fit_depth(mu, meta, tr, va, "size_ratio", extra_rows=(copied,))
    assert len(model.features) == tr.sum() + 2 * extra.sum()
    t_z = meta["cam_t_m2c"][extra, 2]
    np.testing.assert_allclose(model.targets[-extra.sum() :], t_z * readout.depth_target_scale("size_ratio", boxes))
    with pytest.raises(readout.ReadoutError, match="extra rows need latents of 6 numbers"):
        readout.fit_depth(mu, meta, tr, va, "reference", extra_rows=(readout.DepthRows(mu[extra, :4], sub(meta)),))
