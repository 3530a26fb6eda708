"""AAE-style codebook: cosine nearest neighbour on a constructed problem, blocking, ties, files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cvmljax.pose import codebook


def embed(R_Nx3x3, dim=64, seed=0):
    """Latents whose cosine similarity is tr(Ri^T Rj) / 3: flattened R through an orthonormal map."""
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(dim, 9)))
    return R_Nx3x3.reshape(len(R_Nx3x3), 9) @ Q.T


def angle_deg(Ra, Rb):
    cos = (np.einsum("nij,nij->n", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_query_returns_the_nearest_rotation_of_a_constructed_codebook():
    R_book = Rotation.random(3000, random_state=0).as_matrix()
    R_query = Rotation.random(200, random_state=1).as_matrix()
    book = codebook.build_codebook(embed(R_book), R_book)
    # Cosine similarity ignores the latent's length: scale the queries arbitrarily.
    scale = np.random.default_rng(2).uniform(0.1, 10.0, size=(200, 1))
    R_found, index, sim = codebook.query_codebook(book, embed(R_query) * scale, query_block=64, entry_block=500)
    # Brute force: the entry closest in rotation angle is the most similar one.
    trace = np.einsum("qij,nij->qn", R_query, R_book)
    np.testing.assert_array_equal(index, np.argmax(trace, axis=1))
    np.testing.assert_allclose(sim, trace.max(axis=1) / 3.0, atol=1e-5)
    np.testing.assert_allclose(R_found, R_book[index].astype(np.float32))
    # 3000 entries cover SO(3) to a few tens of degrees.
    assert np.median(angle_deg(R_found, R_query)) < 25.0


def test_blocking_does_not_change_the_answer_and_entries_find_themselves():
    rng = np.random.default_rng(3)
    mu = rng.normal(size=(257, 16))
    R = Rotation.random(257, random_state=3).as_matrix()
    book = codebook.build_codebook(mu, R)
    queries = rng.normal(size=(40, 16))
    full = codebook.query_codebook(book, queries)
    small = codebook.query_codebook(book, queries, query_block=3, entry_block=7)
    np.testing.assert_array_equal(full[1], small[1])
    np.testing.assert_allclose(full[2], small[2], atol=1e-6)
    sims = (queries / np.linalg.norm(queries, axis=1, keepdims=True)) @ book.latents_NxL.T
    np.testing.assert_array_equal(full[1], np.argmax(sims, axis=1))
    _, self_index, self_sim = codebook.query_codebook(book, mu[:50] * 3.0, entry_block=10)
    np.testing.assert_array_equal(self_index, np.arange(50))
    np.testing.assert_allclose(self_sim, 1.0, atol=1e-5)


def test_ties_go_to_the_lowest_index_across_blocks():
    mu = np.array([[0.0, 1.0], [1.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
    R = np.stack([np.eye(3)] * 4)
    book = codebook.build_codebook(mu, R)
    _, index, _ = codebook.query_codebook(book, np.array([[5.0, 0.0], [0.0, 1.0]]), entry_block=1)
    np.testing.assert_array_equal(index, [1, 0])


def test_save_load_and_errors(tmp_path):
    R = Rotation.random(10, random_state=4).as_matrix()
    book = codebook.build_codebook(np.random.default_rng(4).normal(size=(10, 8)), R)
    path = codebook.save_codebook(tmp_path / "codebook.npz", book)
    back = codebook.load_codebook(path)
    np.testing.assert_array_equal(back.latents_NxL, book.latents_NxL)
    np.testing.assert_array_equal(back.rotations_Nx3x3, book.rotations_Nx3x3)
    np.testing.assert_allclose(np.linalg.norm(back.latents_NxL, axis=1), 1.0, rtol=1e-6)
    with pytest.raises(codebook.CodebookError, match=r"queries \(Q, 8\)"):
        codebook.query_codebook(book, np.zeros((2, 5)))
    with pytest.raises(codebook.CodebookError, match="R \\(N, 3, 3\\)"):
        codebook.build_codebook(np.zeros((3, 8)), R)
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(codebook.CodebookError, match="not a codebook"):
        codebook.load_codebook(tmp_path / "other.npz")
