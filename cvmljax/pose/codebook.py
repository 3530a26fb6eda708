"""AAE's pose read-out, the latent baseline of the paper (docs/method.md, Architectures).

A codebook of (unit-normalised training latent, its GT rotation cam_R_m2c) pairs; a query's
rotation is that of the entry with the highest cosine similarity. The search runs in jitted
blocks (query block x entry block similarities at a time), so memory stays bounded whatever the
codebook size; ties go to the lowest entry index, as a full argmax would.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cvmljax.core import atomic

_EPS = 1e-12  # a zero latent stays zero instead of becoming NaN


class CodebookError(ValueError):
    """Bad codebook input or file, in one line."""


class Codebook(NamedTuple):
    latents_NxL: np.ndarray  # float32, every row of unit norm (zero rows stay zero)
    rotations_Nx3x3: np.ndarray  # float32 cam_R_m2c of each entry


def _unit_rows(x: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return (x / np.maximum(norm, _EPS)).astype(np.float32)


def build_codebook(mu_NxL, R_Nx3x3) -> Codebook:
    """The codebook of training latents mu (N, L) and their GT rotations (N, 3, 3)."""
    mu = np.asarray(mu_NxL, dtype=np.float64)
    R = np.asarray(R_Nx3x3, dtype=np.float32)
    if mu.ndim != 2 or mu.shape[0] == 0 or R.shape != (mu.shape[0], 3, 3):
        raise CodebookError(f"build_codebook: expected mu (N>0, L) and R (N, 3, 3), got {mu.shape} and {R.shape}")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(R))):
        raise CodebookError("build_codebook: non-finite values in mu or R")
    return Codebook(_unit_rows(mu), R)


@jax.jit
def _best_entries(queries_BxL, entries_KxExL, valid_KxE):
    """Running max of cosine similarity over K entry blocks -> (best index (B,), best similarity (B,))."""
    block = entries_KxExL.shape[1]

    def step(carry, xs):
        best_sim, best_idx = carry
        k, entries_ExL, valid_E = xs
        sims = queries_BxL @ entries_ExL.T
        sims = jnp.where(valid_E[None, :], sims, -jnp.inf)
        idx = jnp.argmax(sims, axis=1)
        sim = jnp.take_along_axis(sims, idx[:, None], axis=1)[:, 0]
        better = sim > best_sim  # strict: an earlier block keeps a tie
        return (jnp.where(better, sim, best_sim), jnp.where(better, k * block + idx, best_idx)), None

    init = (jnp.full(queries_BxL.shape[:1], -jnp.inf, jnp.float32), jnp.zeros(queries_BxL.shape[:1], jnp.int32))
    ks = jnp.arange(entries_KxExL.shape[0], dtype=jnp.int32)
    (best_sim, best_idx), _ = jax.lax.scan(step, init, (ks, entries_KxExL, valid_KxE))
    return best_idx, best_sim


def query_codebook(
    codebook: Codebook, mu_QxL, query_block: int = 1024, entry_block: int = 8192
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotations (Q, 3, 3) of the most cosine-similar entries, their indices (Q,) int64 and
    similarities (Q,) float32. Memory: about query_block x entry_block floats at a time."""
    entries = np.asarray(codebook.latents_NxL, dtype=np.float32)
    q = np.asarray(mu_QxL, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != entries.shape[1]:
        raise CodebookError(f"query_codebook: expected queries (Q, {entries.shape[1]}), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise CodebookError("query_codebook: non-finite values in the queries")
    if query_block < 1 or entry_block < 1:
        raise CodebookError(f"query_codebook: block sizes must be >= 1, got {query_block}, {entry_block}")
    n, dim = entries.shape
    n_q = len(q)
    if n_q == 0:
        return np.zeros((0, 3, 3), np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32)
    entry_block = min(entry_block, n)
    k = -(-n // entry_block)
    padded = np.zeros((k * entry_block, dim), np.float32)
    padded[:n] = entries
    valid = np.arange(k * entry_block) < n
    entries_dev = jnp.asarray(padded.reshape(k, entry_block, dim))
    valid_dev = jnp.asarray(valid.reshape(k, entry_block))

    query_block = min(query_block, n_q)
    queries = _unit_rows(q)
    index = np.empty(n_q, np.int64)
    similarity = np.empty(n_q, np.float32)
    for start in range(0, n_q, query_block):
        block = queries[start : start + query_block]
        rows = len(block)
        if rows < query_block:  # one shape, one compile
            block = np.concatenate([block, np.zeros((query_block - rows, dim), np.float32)])
        idx, sim = _best_entries(jnp.asarray(block), entries_dev, valid_dev)
        index[start : start + rows] = np.asarray(idx)[:rows]
        similarity[start : start + rows] = np.asarray(sim)[:rows]
    return np.asarray(codebook.rotations_Nx3x3)[index], index, similarity


def save_codebook(path, codebook: Codebook) -> Path:
    """Write the codebook as .npz arrays (latents, rotations), atomically; no pickle."""
    return atomic.write_npz(path, {"latents": codebook.latents_NxL, "rotations": codebook.rotations_Nx3x3})


def load_codebook(path) -> Codebook:
    """Read a codebook written by `save_codebook`."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            latents, rotations = z["latents"], z["rotations"]
    except KeyError as err:
        raise CodebookError(f"{path}: not a codebook file (missing {err})") from None
    except (OSError, ValueError) as err:
        raise CodebookError(f"{path}: cannot read codebook file ({err})") from err
    if latents.ndim != 2 or latents.dtype != np.float32 or rotations.shape != (len(latents), 3, 3):
        raise CodebookError(
            f"{path}: expected float32 latents (N, L) and rotations (N, 3, 3), got {latents.shape}, {rotations.shape}"
        )
    return Codebook(latents, rotations.astype(np.float32))


def rotation_hypotheses(codebook: Codebook, mu_L, k: int, min_angle_deg: float = 10.0) -> np.ndarray:
    """Up to k rotations (k, 3, 3) of the most cosine-similar entries for one query latent,
    best first, each at least min_angle_deg from those before it (near-duplicates add nothing)."""
    q = _unit_rows(np.asarray(mu_L, np.float64).reshape(1, -1))[0]
    sims = codebook.latents_NxL @ q
    chosen: list[np.ndarray] = []
    cos_limit = np.cos(np.radians(min_angle_deg))
    for i in np.argsort(-sims, kind="stable"):
        R = np.asarray(codebook.rotations_Nx3x3[i], np.float64)
        # cos(angle) between rotations: (trace(Ra^T Rb) - 1) / 2
        if all((np.sum(R * c) - 1.0) / 2.0 < cos_limit for c in chosen):
            chosen.append(R)
            if len(chosen) == k:
                break
    return np.stack(chosen) if chosen else np.zeros((0, 3, 3))
