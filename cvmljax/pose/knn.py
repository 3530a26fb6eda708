"""Distance-weighted KNN regression of the depth t_z, in NumPy (docs/method.md, Heads and KNN).

The semantics are scikit-learn's `KNeighborsRegressor(weights="distance")` (what the reference
fits): Euclidean distances, weights 1/d, and where a query has neighbours at distance exactly 0
only those count, equally. The neighbours of a query are its k nearest training points ordered
by (distance, training index): among training points at the same distance the lower index wins,
which is what scikit-learn's brute-force search does (its heap admits a later point only when
strictly closer), and a prefix of the 19-nearest list is therefore exactly the k-nearest list
for every k <= 19. One search for 19 neighbours gives the predictions of every K in 1..19; the
reference refits and searches 19 times.

Distances are computed block by block (bounded memory) with the squared-norm expansion
|q|^2 + |t|^2 - 2 q.t in float64 (one GEMM per block), which only picks candidates: the k
selected distances are recomputed exactly from the differences, so an exact match gives
distance 0 and ties are decided on exact values. A block row whose candidate margin cannot
exclude the expansion's rounding error (many duplicates at the k-th distance) falls back to an
exact search of the whole training set, so the result never depends on that rounding.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from cvmljax.core import atomic
from cvmljax.core.geometry import translation_from_centre_depth
from cvmljax.core.heads_config import DEPTH_READOUTS

# The reference's search range for K (mlp_t.py: range(1, 20)).
K_MAX = 19
# What a depth KNN regresses, by DEPTH_READOUTS (cvmljax.core.heads_config; cvmljax.pose.readout
# defines the features and targets of each):
#   reference   the paper's: features [mu, w, h, s] as they are, target t_z;
#   size_ratio  ours: features [mu / mu_scale, aspect], target t_z * box diagonal, so that a
#               neighbour of the same view at another distance gives the right depth.
_FORMAT_VERSION = 2  # 2 added readout and mu_scale; version-1 files are "reference" models


class KnnError(ValueError):
    """Bad KNN input or a bad saved model, in one line."""


def _as_features(x, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise KnnError(f"{name}: expected a non-empty 2-D feature array (N, F), got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise KnnError(f"{name}: {int(np.sum(~np.isfinite(x)))} non-finite feature value(s)")
    return x


def _as_targets(y, n: int, name: str) -> np.ndarray:
    y = np.asarray(y, dtype=np.float64)
    if y.shape != (n,):
        raise KnnError(f"{name}: expected targets of shape ({n},), got {y.shape}")
    if not np.all(np.isfinite(y)):
        raise KnnError(f"{name}: {int(np.sum(~np.isfinite(y)))} non-finite target value(s)")
    return y


def _merge_smallest(best_BxK: np.ndarray, rows: np.ndarray, vals: np.ndarray, k: int) -> np.ndarray:
    """Per row, the k smallest of best and of the (row, value) pairs."""
    if rows.size == 0:
        return best_BxK
    order = np.argsort(rows, kind="stable")
    rows, vals = rows[order], vals[order]
    b = best_BxK.shape[0]
    counts = np.bincount(rows, minlength=b)
    new = np.full((b, int(counts.max())), np.inf)
    new[rows, np.arange(rows.size) - (np.cumsum(counts) - counts)[rows]] = vals
    return np.partition(np.concatenate([best_BxK, new], axis=1), k - 1, axis=1)[:, :k]


def _select(rows_C, cols_C, d2_C, n_rows: int, k: int):
    """Per row, the k candidates with the smallest (d2, index): (d2 (n_rows, k), idx (n_rows, k)).

    Candidates come as flat (row, column, squared distance) triples, at least k per row.
    """
    order = np.lexsort((cols_C, d2_C, rows_C))
    counts = np.bincount(rows_C, minlength=n_rows)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    take = order[first[:, None] + np.arange(k)[None, :]]
    return d2_C[take], cols_C[take]


def _search_block(
    q_BxF: np.ndarray,
    q_centred: np.ndarray,
    train: np.ndarray,
    train_aug: np.ndarray,
    k: int,
    chunk: int,
    tol_scale: float,
    train_sq_max: float,
):
    """Exact k nearest (d2 (B, k), idx (B, k)) of one block of queries; see nearest_neighbours.

    `train_aug` is [t, |t|^2] of the centred training points, in the candidate dtype, padded
    to whole chunks with rows [0, .., 0, inf], so one GEMM with [-2 q, 1] gives |t|^2 - 2 q.t
    (the squared distance less |q|^2, which changes no order) for a whole (B, chunk) tile,
    written into one reused buffer.
    """
    b = q_BxF.shape[0]
    dtype = train_aug.dtype
    q_aug = np.concatenate([-2.0 * q_centred, np.ones((b, 1))], axis=1).astype(dtype)
    q_sq = np.einsum("bf,bf->b", q_centred, q_centred)
    # Twice the rounding bound of the tile's values (inputs rounded to dtype, then a dot
    # product of F + 1 terms): a point left out is provably farther than the k-th nearest, so
    # the candidates hold the exact k nearest and every tie at the k-th distance.
    slack = (2.0 * tol_scale * (q_sq + 2.0 * train_sq_max)).astype(dtype)
    tile = np.empty((b, chunk), dtype=dtype)
    below = np.empty((b, chunk), dtype=bool)
    best = None  # (b, k) values of actual points: their row maximum bounds the k-th smallest
    tau = None
    found_rows, found_cols, found_vals = [], [], []
    pending = 0  # found entries not yet merged into best
    for tile_index, start in enumerate(range(0, train_aug.shape[0], chunk)):
        np.matmul(q_aug, train_aug[start : start + chunk].T, out=tile)
        if best is None:
            best = np.partition(tile, k - 1, axis=1)[:, :k]
            tau = best.max(axis=1) + slack
        np.less_equal(tile, tau[:, None], out=below)
        flat = np.flatnonzero(below)
        rows, cols = np.divmod(flat, chunk)
        found_rows.append(rows)
        found_cols.append(cols + start)
        found_vals.append(tile.ravel()[flat])
        if tile_index & (tile_index - 1) == 0 and tile_index > 0:
            # Tighten the bound on tiles 1, 2, 4, 8, ...: the k smallest of best and what was
            # found since (a looser bound in between only adds candidates, never drops one).
            rows = np.concatenate(found_rows[-pending - 1 :]) if pending else rows
            vals = np.concatenate(found_vals[-pending - 1 :]) if pending else found_vals[-1]
            best = _merge_smallest(best, rows, vals, k)
            tau = best.max(axis=1) + slack
            pending = 0
        elif tile_index > 0:
            pending += 1
    rows, cols, vals = (np.concatenate(a) for a in (found_rows, found_cols, found_vals))
    keep = vals <= tau[rows]
    rows, cols = rows[keep], cols[keep]
    diff = train[cols]
    diff -= q_BxF[rows]
    return _select(rows, cols, np.einsum("cf,cf->c", diff, diff), b, k)


@dataclass(frozen=True, eq=False)
class NeighbourIndex:
    """The training side of nearest_neighbours, prepared once: centred points and the padded
    [t, |t|^2] matrix of the candidate GEMM. Reused by every search over the same points."""

    train: np.ndarray  # (N, F) float64, as given
    mean: np.ndarray  # (F,)
    train_aug: np.ndarray  # (padded N, F + 1) candidate dtype
    chunk: int
    tol_scale: float
    train_sq_max: float


def build_index(train_NxF, *, chunk: int = 1024, k_max: int = K_MAX, candidate_dtype=np.float32) -> NeighbourIndex:
    """Prepare training points for searches of up to k_max neighbours (see nearest_neighbours)."""
    train = _as_features(train_NxF, "nearest_neighbours train")
    n, f = train.shape
    # Centring changes no distance but shrinks the norms, and with them the rounding bound.
    mean = train.mean(axis=0)
    centred = train - mean
    train_sq = np.einsum("nf,nf->n", centred, centred)
    chunk = min(max(chunk, k_max), n)  # the first tile must hold k actual points
    padded = chunk * -(-n // chunk)
    train_aug = np.empty((padded, f + 1), dtype=candidate_dtype)
    train_aug[:n, :f] = centred
    train_aug[:n, f] = train_sq
    train_aug[n:, :f] = 0.0
    train_aug[n:, f] = np.inf
    return NeighbourIndex(
        train=train,
        mean=mean,
        train_aug=train_aug,
        chunk=chunk,
        tol_scale=4.0 * (f + 4) * float(np.finfo(candidate_dtype).eps),
        train_sq_max=float(train_sq.max()),
    )


def nearest_neighbours(
    train_NxF,
    queries_QxF,
    k: int,
    *,
    block_rows: int = 256,
    chunk: int = 1024,
    workers: int | None = None,
    candidate_dtype=np.float32,
):
    """The k nearest training points of every query, sorted by (distance, training index).

    Returns (dist_QxK float64 exact Euclidean distances, idx_QxK int64 training indices).
    train_NxF may be a NeighbourIndex (build_index) to skip preparing the same points again.
    Working memory: one (block_rows, chunk) tile of the distance matrix per worker
    (1 MiB by default, so it stays in cache). Blocks of queries run on `workers` threads
    (default: the CPU count) with single-threaded BLAS, as scikit-learn's brute search does.
    """
    index = (
        train_NxF
        if isinstance(train_NxF, NeighbourIndex)
        else build_index(train_NxF, chunk=chunk, k_max=k, candidate_dtype=candidate_dtype)
    )
    train = index.train
    queries = _as_features(queries_QxF, "nearest_neighbours queries")
    n, f = train.shape
    if queries.shape[1] != f:
        raise KnnError(f"nearest_neighbours: queries have {queries.shape[1]} features, training set {f}")
    if not 1 <= k <= min(n, index.chunk):
        raise KnnError(f"nearest_neighbours: k must be in 1..{min(n, index.chunk)} (training points), got {k}")
    starts = range(0, queries.shape[0], block_rows)
    dist = np.empty((queries.shape[0], k), dtype=np.float64)
    idx = np.empty((queries.shape[0], k), dtype=np.int64)

    def run(start: int) -> None:
        q = queries[start : start + block_rows]
        d2, sel = _search_block(
            q, q - index.mean, train, index.train_aug, k, index.chunk, index.tol_scale, index.train_sq_max
        )
        dist[start : start + d2.shape[0]] = np.sqrt(d2)
        idx[start : start + d2.shape[0]] = sel

    workers = min(len(starts), os.cpu_count() or 1) if workers is None else max(1, workers)
    # Multithreaded BLAS on these small tiles only adds contention: one BLAS thread per worker.
    with threadpool_limits(1, user_api="blas"):
        if workers == 1:
            for start in starts:
                run(start)
        else:
            with ThreadPoolExecutor(workers) as pool:
                list(pool.map(run, starts))
    return dist, idx


def distance_weighted_mean(dist_QxK, targets_QxK) -> np.ndarray:
    """scikit-learn's weights='distance' average: weights 1/d; rows with a zero distance use
    weight 1 for the zero-distance neighbours and 0 for the rest. Returns (Q,)."""
    dist = np.asarray(dist_QxK, dtype=np.float64)
    y = np.asarray(targets_QxK, dtype=np.float64)
    with np.errstate(divide="ignore"):
        weights = 1.0 / dist
    inf_mask = np.isinf(weights)
    inf_row = np.any(inf_mask, axis=1)
    weights[inf_row] = inf_mask[inf_row]
    return np.sum(y * weights, axis=1) / np.sum(weights, axis=1)


def knn_predict(train_NxF, targets_N, queries_QxF, k: int) -> np.ndarray:
    """Distance-weighted KNN regression with k neighbours: predicted targets (Q,)."""
    train = _as_features(train_NxF, "knn_predict train")
    targets = _as_targets(targets_N, train.shape[0], "knn_predict targets")
    dist, idx = nearest_neighbours(train, queries_QxF, k)
    return distance_weighted_mean(dist, targets[idx])


def predict_all_k(train_NxF, targets_N, queries_QxF, k_max: int = K_MAX) -> np.ndarray:
    """Predictions for every K in 1..k_max from one k_max-neighbour search: (k_max, Q)."""
    train = _as_features(train_NxF, "predict_all_k train")
    targets = _as_targets(targets_N, train.shape[0], "predict_all_k targets")
    dist, idx = nearest_neighbours(train, queries_QxF, k_max)
    neighbour_targets = targets[idx]
    return np.stack([distance_weighted_mean(dist[:, :k], neighbour_targets[:, :k]) for k in range(1, k_max + 1)])


def translation_mae_fn(centres_Vx2, K_3x3, cam_t_m2c_Vx3) -> Callable[[np.ndarray], float]:
    """The reference's K-selection error as a function of predicted depths t_z (V,) in mm.

    t_x, t_y follow from the GT 2D centres (px) and the predicted t_z with the camera K (Eq. 5-6);
    the error is the mean absolute difference to the GT translation over all V x 3 components
    (scikit-learn's mean_absolute_error on (V, 3) arrays, as mlp_t.py), in mm.
    """
    centres = np.asarray(centres_Vx2, dtype=np.float64)
    t_gt = np.asarray(cam_t_m2c_Vx3, dtype=np.float64)
    if centres.ndim != 2 or centres.shape[1] != 2 or t_gt.shape != (centres.shape[0], 3):
        raise KnnError(
            f"translation_mae_fn: expected centres (V, 2) and translations (V, 3), got {centres.shape} and {t_gt.shape}"
        )

    def error(t_z_V: np.ndarray) -> float:
        t = translation_from_centre_depth(centres, np.asarray(t_z_V, dtype=np.float64), K_3x3)
        return float(np.mean(np.abs(t - t_gt)))

    return error


def select_k(
    train_NxF, targets_N, val_QxF, error_fn: Callable[[np.ndarray], float], k_max: int = K_MAX
) -> tuple[int, np.ndarray]:
    """The K in 1..k_max whose validation predictions give the lowest `error_fn`.

    Ties go to the smallest K (the reference's `valid_err.index(min(valid_err)) + 1`).
    Returns (best K, errors (k_max,)).
    """
    predictions = predict_all_k(train_NxF, targets_N, val_QxF, k_max)
    errors = np.array([float(error_fn(p)) for p in predictions])
    if not np.all(np.isfinite(errors)):
        raise KnnError(f"select_k: the error function returned non-finite values {errors.tolist()}")
    return int(np.argmin(errors)) + 1, errors


@dataclass(frozen=True)
class KnnDepthModel:
    """A fitted depth KNN: the training features (N, F), their targets (N,) and the chosen K,
    with what they mean: `readout` (DEPTH_READOUTS; cvmljax.pose.readout.depth_features and
    predict_depth turn latents and boxes into features and targets into t_z) and `mu_scale`
    (L,), the latent scaling of a "size_ratio" model. Saved as a plain .npz (no pickle)."""

    features: np.ndarray
    targets: np.ndarray
    k: int
    readout: str = "reference"
    mu_scale: np.ndarray | None = None

    def __post_init__(self):
        features = _as_features(self.features, "KnnDepthModel features")
        targets = _as_targets(self.targets, features.shape[0], "KnnDepthModel targets")
        if not 1 <= int(self.k) <= features.shape[0]:
            raise KnnError(f"KnnDepthModel: k must be in 1..{features.shape[0]}, got {self.k}")
        if self.readout not in DEPTH_READOUTS:
            raise KnnError(f"KnnDepthModel readout: expected one of {DEPTH_READOUTS}, got {self.readout!r}")
        if (self.mu_scale is None) != (self.readout == "reference"):
            raise KnnError(
                f"KnnDepthModel: a {self.readout!r} model {'has no' if self.mu_scale is None else 'takes no'} mu_scale"
            )
        if self.mu_scale is not None:
            scale = np.asarray(self.mu_scale, np.float64)
            if scale.ndim != 1 or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
                raise KnnError(f"KnnDepthModel mu_scale: expected finite positive (L,) values, got shape {scale.shape}")
            object.__setattr__(self, "mu_scale", scale)
        object.__setattr__(self, "features", features)
        object.__setattr__(self, "targets", targets)
        object.__setattr__(self, "k", int(self.k))

    def predict(self, queries_QxF) -> np.ndarray:
        """The distance-weighted mean target (Q,) of each query's K neighbours: t_z in mm (training
        camera) for "reference"; cvmljax.pose.readout.predict_depth turns either kind into t_z."""
        # The prepared training matrix is built on the first call and kept (a predictor calls
        # this once per image: rebuilding 36,000 x 132 each time was most of its latency).
        index = self.__dict__.get("_index")
        if index is None:
            index = build_index(self.features, k_max=self.k)
            object.__setattr__(self, "_index", index)
        dist, idx = nearest_neighbours(index, queries_QxF, self.k)
        return distance_weighted_mean(dist, self.targets[idx])

    def save(self, path) -> None:
        """Write the model to `path` (.npz) atomically (a temporary name, then a rename)."""
        atomic.write_npz(
            path,
            {
                "features": self.features,
                "targets": self.targets,
                "k": np.int64(self.k),
                "readout": np.array(self.readout),
                **({} if self.mu_scale is None else {"mu_scale": self.mu_scale}),
                "format_version": np.int64(_FORMAT_VERSION),
            },
        )

    @classmethod
    def load(cls, path) -> KnnDepthModel:
        """Read a model written by `save` (np.load without pickle); validated."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = {"features", "targets", "k", "format_version"} - set(data.files)
                if missing:
                    raise KnnError(f"{path}: not a KnnDepthModel file, missing {sorted(missing)}")
                version = int(data["format_version"])
                if version not in (1, _FORMAT_VERSION):
                    raise KnnError(f"{path}: format_version {version}, expected 1 or {_FORMAT_VERSION}")
                readout = str(data["readout"]) if "readout" in data.files else "reference"
                mu_scale = data["mu_scale"] if "mu_scale" in data.files else None
                return cls(
                    features=data["features"],
                    targets=data["targets"],
                    k=int(data["k"]),
                    readout=readout,
                    mu_scale=mu_scale,
                )
        except (OSError, ValueError) as err:
            if isinstance(err, KnnError):
                raise
            raise KnnError(f"{path}: cannot read a KnnDepthModel .npz ({err})") from None


def fit_depth_knn(
    train_NxF,
    depths_N,
    val_QxF,
    error_fn: Callable[[np.ndarray], float],
    k_max: int = K_MAX,
    *,
    readout: str = "reference",
    mu_scale=None,
) -> tuple[KnnDepthModel, np.ndarray]:
    """Fit the depth KNN: choose K by `error_fn` of the validation predictions (see select_k).

    Returns (model, validation errors (k_max,) for K = 1..k_max).
    """
    k, errors = select_k(train_NxF, depths_N, val_QxF, error_fn, k_max)
    return KnnDepthModel(features=train_NxF, targets=depths_N, k=k, readout=readout, mu_scale=mu_scale), errors
