"""The NumPy depth KNN against scikit-learn's KNeighborsRegressor(weights='distance')."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.neighbors import KNeighborsRegressor

from cvmljax.pose import knn
from cvmljax.pose.knn import (
    KnnDepthModel,
    KnnError,
    distance_weighted_mean,
    fit_depth_knn,
    knn_predict,
    nearest_neighbours,
    predict_all_k,
    select_k,
    translation_mae_fn,
)

KS = (1, 3, 7, 19)


def _data(rng, n=600, q=120, f=131):
    """Features like the depth KNN's: [mu (128) ~ N(0, 1), w, h (px), s = 128 / max(w, h)],
    with duplicated training points (different depths) and queries that hit them exactly."""
    mu = rng.normal(size=(n, f - 3))
    wh = rng.uniform(20.0, 300.0, size=(n, 2))
    x = np.concatenate([mu, wh, 128.0 / wh.max(axis=1, keepdims=True)], axis=1)
    x[n // 2 : n // 2 + 40] = x[:40]  # 40 duplicated pairs
    x[n - 5 :] = x[7]  # one point six times
    y = rng.uniform(300.0, 1500.0, size=n)
    queries = np.concatenate(
        [
            x[rng.choice(n, q // 3, replace=False)],  # exact matches
            x[: q // 3] + rng.normal(scale=0.3, size=(q // 3, f)),  # near duplicated points
            x[rng.choice(n, q - 2 * (q // 3))] + rng.normal(scale=2.0, size=(q - 2 * (q // 3), f)),
        ]
    )
    return x, y, queries


def _exact_ties_at_boundary(x, queries, k):
    """Rows where points at exactly the k-th distance are both inside and outside the k set:
    there, which of them count is a free choice (see cvmljax.pose.knn's docstring)."""
    d = np.sqrt(((queries[:, None, :] - x[None, :, :]) ** 2).sum(-1))
    s = np.sort(d, axis=1)
    kth = s[:, k - 1 : k]
    return np.sum(d == kth, axis=1) > np.sum(s[:, :k] == kth, axis=1)


def _check_against_sklearn(x, y, queries, k, rtol):
    sk = KNeighborsRegressor(n_neighbors=k, weights="distance", algorithm="brute").fit(x, y)
    sk_dist, _ = sk.kneighbors(queries)
    dist, idx = nearest_neighbours(x, queries, k)
    ours = knn_predict(x, y, queries, k)
    free = _exact_ties_at_boundary(x, queries, k)
    # Same neighbour distances everywhere (the k-th nearest set is unique up to exact ties).
    np.testing.assert_allclose(dist, sk_dist, rtol=1e-9, atol=1e-5)
    np.testing.assert_allclose(ours[~free], sk.predict(queries)[~free], rtol=rtol)
    # Where the choice is free, ours keeps the lowest training indices of the tied points.
    for r in np.flatnonzero(free):
        d = np.sqrt(((x - queries[r]) ** 2).sum(1))
        expected = np.lexsort((np.arange(len(x)), d))[:k]
        np.testing.assert_array_equal(idx[r], expected)
    return free


@pytest.mark.parametrize("k", KS)
def test_matches_sklearn_on_continuous_features_with_duplicates(k):
    x, y, queries = _data(np.random.default_rng(k))
    # Exact matches: scikit-learn's expansion leaves ~1e-6 of rounding instead of 0, which
    # gives those neighbours a huge but finite weight; ours gives them exactly the weight rule.
    # How large that rounding is depends on the CPU's GEMM kernel: on an AMD EPYC host two
    # predictions differed by 1.3e-6 relative (under 1e-6 on the hosts before), hence 1e-5.
    _check_against_sklearn(x, y, queries, k, rtol=1e-5)


@pytest.mark.parametrize("k", KS)
def test_matches_sklearn_exactly_on_integer_features(k):
    # Small integers make every distance (and scikit-learn's GEMM) exact, with many ties.
    rng = np.random.default_rng(100 + k)
    x = rng.integers(0, 5, size=(400, 8)).astype(np.float64)
    y = rng.normal(size=400)
    queries = np.concatenate([x[:60], rng.integers(0, 5, size=(60, 8)).astype(np.float64)])
    free = _check_against_sklearn(x, y, queries, k, rtol=1e-12)
    assert np.sum(~free) > 25 and np.sum(free) > 0


def test_exact_match_gives_zero_distance_and_the_mean_of_the_matches():
    x, y, queries = _data(np.random.default_rng(5))
    copies = np.flatnonzero((x == x[7]).all(1))  # x[7]: a pair member, and 5 more
    assert len(copies) == 7
    dist, idx = nearest_neighbours(x, x[[7, 3]], 9)
    assert np.all(dist[0, :7] == 0.0) and dist[0, 7] > 0
    np.testing.assert_array_equal(idx[0, :7], copies)
    pred = knn_predict(x, y, x[[7]], 9)
    np.testing.assert_allclose(pred, [np.mean(y[copies])], rtol=1e-15)
    assert dist[1, 0] == 0.0 and idx[1, 0] == 3


def test_predict_all_k_equals_separate_searches():
    x, y, queries = _data(np.random.default_rng(11))
    all_k = predict_all_k(x, y, queries, 19)
    for k in KS:
        np.testing.assert_array_equal(all_k[k - 1], knn_predict(x, y, queries, k))


def test_blocking_does_not_change_the_result():
    x, y, queries = _data(np.random.default_rng(12))
    ref = nearest_neighbours(x, queries, 19)
    for kwargs in (dict(block_rows=7, chunk=64, workers=1), dict(block_rows=50, chunk=130, workers=3)):
        got = nearest_neighbours(x, queries, 19, **kwargs)
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])


def test_distance_weighted_mean_rules():
    dist = np.array([[1.0, 2.0, 4.0], [0.0, 0.0, 3.0]])
    y = np.array([[10.0, 20.0, 40.0], [1.0, 3.0, 100.0]])
    np.testing.assert_allclose(distance_weighted_mean(dist, y), [(10 + 10 + 10) / (1 + 0.5 + 0.25), 2.0])


def test_select_k_finds_the_constructed_best_k():
    # Depth = a smooth function of the first feature; the validation error is a function of
    # |K - 5| by construction of error_fn around the K=5 predictions.
    rng = np.random.default_rng(3)
    x = rng.normal(size=(500, 4))
    y = 800.0 + 100.0 * x[:, 0]
    val = rng.normal(size=(80, 4))
    per_k = predict_all_k(x, y, val, 19)
    target = per_k[4]
    k, errors = select_k(x, y, val, lambda p: float(np.mean(np.abs(p - target))), 19)
    assert k == 5 and errors[4] == 0.0 and errors.shape == (19,)


def test_translation_mae_fn_and_fit_depth_knn_pick_the_depth_that_fits():
    rng = np.random.default_rng(4)
    K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
    # One informative feature (the depth itself, noisy) and noise features: large K averages
    # the label noise away, K=1 copies it, so the error must fall from K=1 to its minimum.
    n = 3000
    depth = rng.uniform(400.0, 1200.0, size=n)
    x = np.stack([depth / 100.0 + rng.normal(scale=0.05, size=n)] + [rng.normal(scale=0.01, size=n)] * 2, 1)
    y = depth + rng.normal(scale=30.0, size=n)
    v = 200
    depth_v = rng.uniform(450.0, 1150.0, size=v)
    xv = np.stack([depth_v / 100.0] + [np.zeros(v)] * 2, 1)
    centres = rng.uniform([100, 100], [500, 400], size=(v, 2))
    t_gt = np.stack(
        [(centres[:, 0] - K[0, 2]) * depth_v / K[0, 0], (centres[:, 1] - K[1, 2]) * depth_v / K[1, 1], depth_v], 1
    )
    error_fn = translation_mae_fn(centres, K, t_gt)
    assert error_fn(depth_v) == pytest.approx(0.0, abs=1e-9)
    model, errors = fit_depth_knn(x, y, xv, error_fn)
    assert model.k == int(np.argmin(errors)) + 1
    assert model.k > 3 and errors[0] > errors[model.k - 1]


def test_model_save_load_round_trip(tmp_path):
    x, y, queries = _data(np.random.default_rng(6), n=200, q=30)
    model = KnnDepthModel(features=x, targets=y, k=4)
    path = tmp_path / "knn.npz"
    model.save(path)
    loaded = KnnDepthModel.load(path)
    assert loaded.k == 4
    np.testing.assert_array_equal(loaded.features, x)
    np.testing.assert_array_equal(loaded.predict(queries), model.predict(queries))
    assert [p.name for p in tmp_path.iterdir()] == ["knn.npz"]


def test_bad_inputs_raise_one_line_errors(tmp_path):
    x = np.zeros((5, 3))
    with pytest.raises(KnnError, match="k must be in 1..5"):
        nearest_neighbours(x, x, 6)
    with pytest.raises(KnnError, match="queries have 2 features"):
        nearest_neighbours(x, np.zeros((2, 2)), 1)
    with pytest.raises(KnnError, match="non-finite"):
        nearest_neighbours(np.full((3, 3), np.nan), x, 1)
    bad = tmp_path / "bad.npz"
    np.savez(bad, features=x)
    with pytest.raises(KnnError, match="missing"):
        KnnDepthModel.load(bad)
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(KnnError, match="cannot read"):
        KnnDepthModel.load(tmp_path / "junk.npz")


def test_a_prepared_index_gives_the_same_neighbours_and_the_model_reuses_it(monkeypatch):
    rng = np.random.default_rng(5)
    x, queries = rng.normal(size=(500, 7)), rng.normal(size=(30, 7))
    index = knn.build_index(x, k_max=19)
    for k in (1, 5, 19):
        d_ref, i_ref = nearest_neighbours(x, queries, k)
        d, i = nearest_neighbours(index, queries, k)
        np.testing.assert_array_equal(i, i_ref)
        np.testing.assert_array_equal(d, d_ref)
    model = knn.KnnDepthModel(features=x, targets=rng.uniform(400, 1500, 500), k=7)
    built = []
    real_build = knn.build_index
    monkeypatch.setattr(knn, "build_index", lambda *a, **kw: built.append(1) or real_build(*a, **kw))
    first = model.predict(queries)
    np.testing.assert_array_equal(model.predict(queries), first)
    assert len(built) == 1  # the second query reuses the index the first one prepared
    np.testing.assert_array_equal(first, knn.knn_predict(x, model.targets, queries, 7))
