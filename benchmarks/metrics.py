"""Benchmark: the depth KNN against scikit-learn, and BOP19 scoring of a published results file.

KNN (docs/method.md, Heads and KNN): 36,000 x 131 training features against 4,000 queries, every K in 1..19.
  - cvmljax.pose.knn.predict_all_k: one blocked 19-NN search, then every K from it;
  - scikit-learn KNeighborsRegressor(weights="distance"): one fit+predict (K = 19), and the
    reference's loop (refit and predict for each K in 1..19);
  and the largest difference between the two predictions over every K (they must agree).
  Features: clustered latents (like an AE's mu: 128 dims) plus box w, h (px) and scale s.

BOP19: cvmljax.bopkit.bop19.evaluate_results_file on ../shared/data/lmo/results/megapose-cnosfast_lmo-test.csv
  (AR_MSSD, AR_MSPD against the official 0.494118 / 0.606713) and its wall time; bop_toolkit's
  scripts are not installed here (their run time on this data is "tens of seconds" per the issue).

    .venv/bin/python benchmarks/metrics.py
    .venv/bin/python benchmarks/metrics.py --train 36000 --queries 4000 --lmo ../shared/data/lmo
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from cvmljax.pose import knn

OFFICIAL = {"bop19_average_recall_mssd": 0.494118, "bop19_average_recall_mspd": 0.606713}


def features(rng, n: int) -> np.ndarray:
    centres = rng.normal(0.0, 2.0, (64, 128))
    mu = centres[rng.integers(0, 64, n)] + rng.normal(0.0, 0.7, (n, 128))
    side = rng.uniform(40.0, 220.0, n)
    wh = side[:, None] * rng.uniform(0.6, 1.0, (n, 2))
    return np.concatenate([mu, wh, (128.0 / side)[:, None]], axis=1)


def timed(fn, repeat: int = 1):
    best, value = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        value = fn()
        best = min(best, time.perf_counter() - t)
    return best, value


def bench_knn(n_train: int, n_query: int, seed: int) -> None:
    from sklearn.neighbors import KNeighborsRegressor

    rng = np.random.default_rng(seed)
    train, queries = features(rng, n_train), features(rng, n_query)
    depth = rng.uniform(400.0, 1500.0, n_train)
    ours_s, ours = timed(lambda: knn.predict_all_k(train, depth, queries, knn.K_MAX), repeat=3)

    def sk(k):
        return KNeighborsRegressor(n_neighbors=k, weights="distance").fit(train, depth).predict(queries)

    one_s, _ = timed(lambda: sk(knn.K_MAX), repeat=3)
    loop_s, ref = timed(lambda: np.stack([sk(k) for k in range(1, knn.K_MAX + 1)]))  # (K, Q)
    diff = float(np.max(np.abs(np.asarray(ours) - ref)))
    print(f"KNN {n_train} x {train.shape[1]} train, {n_query} queries, K = 1..{knn.K_MAX}:")
    print(f"  cvmljax one 19-NN search, every K   {ours_s:8.2f} s")
    print(f"  scikit-learn one fit+predict (K=19) {one_s:8.2f} s")
    print(f"  scikit-learn 19 fits+predicts       {loop_s:8.2f} s   (the reference's loop)")
    print(f"  largest |difference| of the predicted depths over all K: {diff:.3g} mm")
    print(f"knn_speedup_vs_sklearn_loop {loop_s / ours_s:.1f} knn_speedup_vs_sklearn_one_fit {one_s / ours_s:.2f}")


def bench_bop19(lmo: Path) -> None:
    from cvmljax.bopkit import bop19

    csv = lmo / "results" / "megapose-cnosfast_lmo-test.csv"
    if not csv.is_file():
        print(f"(no {csv}: BOP19 scoring not measured)")
        return
    seconds, scores = timed(lambda: bop19.evaluate_results_file(lmo, csv).to_dict())
    print(f"BOP19 scoring of {csv.name}: {seconds:.1f} s (MSSD + MSPD, all targets, models_eval)")
    for key, official in OFFICIAL.items():
        print(f"  {key}: {scores[key]:.6f} (official {official:.6f}, difference {scores[key] - official:+.1e})")
    print(f"bop19_seconds {seconds:.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", type=int, default=36_000)
    parser.add_argument("--queries", type=int, default=4_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lmo", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared/data/lmo")
    args = parser.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.1f} at start")
    bench_knn(args.train, args.queries, args.seed)
    bench_bop19(args.lmo)
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
