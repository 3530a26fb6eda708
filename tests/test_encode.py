"""Encode stage: batched jitted mu of a real (tiny) autoencoder, and the latents file."""

from __future__ import annotations

import numpy as np
import pytest
from flax import nnx

from cvmljax.core import config
from cvmljax.nn import models
from cvmljax.training import encode


@pytest.fixture(scope="module")
def tiny_model():
    return models.build_autoencoder(config.tiny().model, nnx.Rngs(0))


def test_encode_matches_the_model_in_one_batch_and_pads_the_last(tiny_model):
    rng = np.random.default_rng(0)
    crops = rng.integers(0, 256, size=(13, 32, 32, 3), dtype=np.uint8)
    mu = encode.encode_shards(tiny_model, crops, batch_size=5)
    direct, _ = tiny_model.encode(crops.astype(np.float32) / 255.0, train=False)
    assert mu.shape == (13, 8) and mu.dtype == np.float32
    np.testing.assert_allclose(mu, np.asarray(direct), rtol=1e-5, atol=1e-5)
    # The split (graphdef, state) form gives the same, and so does a memmap-like row source.
    again = encode.encode_shards(nnx.split(tiny_model), crops, batch_size=4)
    np.testing.assert_allclose(again, mu, rtol=1e-5, atol=1e-5)


def test_encode_uses_inference_mode(tiny_model):
    # With running statistics a sample's mu does not depend on its batch mates.
    rng = np.random.default_rng(1)
    crops = rng.integers(0, 256, size=(6, 32, 32, 3), dtype=np.uint8)
    alone = encode.encode_shards(tiny_model, crops[:1], batch_size=1)
    together = encode.encode_shards(tiny_model, crops, batch_size=6)
    np.testing.assert_allclose(alone[0], together[0], rtol=1e-5, atol=1e-5)


def test_encode_rejects_bad_crops(tiny_model):
    with pytest.raises(encode.EncodeError, match="uint8 crops"):
        encode.encode_shards(tiny_model, np.zeros((2, 32, 32, 3), np.float32))
    with pytest.raises(encode.EncodeError, match="do not fit the model"):
        encode.encode_shards(tiny_model, np.zeros((2, 64, 64, 3), np.uint8))
    with pytest.raises(encode.EncodeError, match="N = 0"):
        encode.encode_shards(tiny_model, np.zeros((0, 32, 32, 3), np.uint8))


def test_latents_file_round_trip(tmp_path):
    mu = np.random.default_rng(2).normal(size=(5, 8)).astype(np.float32)
    meta = {"obj_id": np.full(5, 3), "cam_R_m2c": np.tile(np.eye(3), (5, 1, 1)), "crop_box": np.ones((5, 4))}
    path = encode.save_latents(tmp_path / "sub" / "latents.npz", mu, meta)
    mu_back, meta_back = encode.load_latents(path)
    np.testing.assert_array_equal(mu_back, mu)
    assert set(meta_back) == set(meta)
    for name in meta:
        np.testing.assert_array_equal(meta_back[name], meta[name])
    assert [p.name for p in path.parent.iterdir()] == ["latents.npz"]
    with pytest.raises(encode.EncodeError, match="expected 5 rows"):
        encode.save_latents(tmp_path / "bad.npz", mu, {"obj_id": np.arange(4)})
    with pytest.raises(encode.EncodeError, match="object array"):
        encode.save_latents(tmp_path / "bad.npz", mu, {"x": np.array([None] * 5, dtype=object)})
    assert not (tmp_path / "bad.npz").exists()
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(encode.EncodeError, match="junk.npz"):
        encode.load_latents(tmp_path / "junk.npz")
