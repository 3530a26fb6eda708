"""Background replacement: identity at p = 0, object pixels kept, only the others replaced,
per-sample draws in range, the train step's refusal and its inputs-only change, a whole training
run on prep's masks and patches (shards with masks: tests/test_shards.py; prep's masks and
patches: tests/test_prep.py)."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cvmljax.core import config
from cvmljax.data import background, batches, shards
from cvmljax.run import ae_latents, run_layout
from cvmljax.training import checkpoint, train

SIDE, P = 16, 5


def _inputs(n=6, seed=0):
    rng = np.random.default_rng(seed)
    images = rng.uniform(0.0, 1.0, (n, SIDE, SIDE, 3)).astype(np.float32)
    masks = np.zeros((n, SIDE, SIDE), np.uint8)
    masks[:, 4:12, 5:11] = 255  # the object
    masks[:, 4, 5:11] = 128  # a soft edge
    bank = rng.integers(0, 256, (P, SIDE, SIDE, 3), dtype=np.uint8)
    return jnp.asarray(images), jnp.asarray(masks), jnp.asarray(bank)


def test_probability_zero_is_the_identity():
    x, m, bank = _inputs()
    out = background.replace_backgrounds(jax.random.key(1), x, m, bank, 0.0)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(x))


def test_object_pixels_are_kept_and_only_the_others_change():
    x, m, bank = _inputs()
    p = background.sample_params(jax.random.key(2), len(x), P, 1.0)
    out = np.asarray(background.apply_params(x, m.astype(jnp.float32) / 255.0, bank, p))
    xs, ms, banks = np.asarray(x), np.asarray(m), np.asarray(bank).astype(np.float32) / 255.0
    for i in range(len(x)):
        patch = banks[int(p.index[i])]
        patch = patch[:, ::-1] if bool(p.flip_lr[i]) else patch
        patch = patch[::-1] if bool(p.flip_ud[i]) else patch
        obj, bg = ms[i] == 255, ms[i] == 0
        np.testing.assert_array_equal(out[i][obj], xs[i][obj])
        np.testing.assert_allclose(out[i][bg], patch[bg], atol=1e-6)
        edge = ms[i] == 128
        np.testing.assert_allclose(out[i][edge], (128 / 255) * xs[i][edge] + (127 / 255) * patch[edge], atol=1e-6)


def test_parameters_in_range_and_different_per_sample():
    p = background.sample_params(jax.random.key(3), 4000, P, 0.3)
    idx = np.asarray(p.index)
    assert idx.min() == 0 and idx.max() == P - 1
    assert 0.27 < np.mean(np.asarray(p.replace)) < 0.33
    assert 0.45 < np.mean(np.asarray(p.flip_lr)) < 0.55 and 0.45 < np.mean(np.asarray(p.flip_ud)) < 0.55
    x, m, bank = _inputs(8)
    same = jnp.broadcast_to(x[:1], x.shape)
    out = np.asarray(background.replace_backgrounds(jax.random.key(4), same, m, jnp.asarray(bank), 1.0))
    assert len({row.tobytes() for row in out.reshape(8, -1)}) > 1  # samples draw their own patch and flips


def test_shapes_are_checked():
    x, m, bank = _inputs()
    with pytest.raises(ValueError, match="masks of shape"):
        background.replace_backgrounds(jax.random.key(0), x, m[:, :8], bank, 0.5)
    with pytest.raises(ValueError, match="background patches of shape"):
        background.replace_backgrounds(jax.random.key(0), x, m, bank[:, :8], 0.5)
    with pytest.raises(config.ConfigError, match="train.background_prob"):
        config.with_overrides(config.tiny(), "train.background_prob=1.5")


def test_training_with_backgrounds_refuses_shards_without_masks(tmp_path):
    """Refused before anything is written (a whole run with masks: the last test)."""
    rng = np.random.default_rng(0)
    crops = rng.integers(0, 256, (12, 32, 32, 3), dtype=np.uint8)
    old = types.SimpleNamespace(crops=crops, targets=crops, masks=None, backgrounds=None)  # as shards before masks
    cfg = config.with_overrides(config.tiny(), "train.background_prob=0.5", "train.batch_size=4")
    with pytest.raises(batches.TrainDataError, match="needs shards with object masks.*--overwrite"):
        train.train_autoencoder(cfg, old, old, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_the_train_step_replaces_backgrounds_of_inputs_only(tmp_path):
    """Same batch and key: background_prob 1 changes the loss (inputs), while a batch whose masks
    are all object leaves it as p = 0 does (the targets were never touched)."""
    from cvmljax.data.sharding import make_mesh

    cfg0 = config.with_overrides(config.tiny(), "train.augment=false")
    cfg1 = config.with_overrides(cfg0, "train.background_prob=1.0")
    mesh = make_mesh()
    rng = np.random.default_rng(0)
    crops = rng.integers(0, 256, (8, 32, 32, 3), dtype=np.uint8)
    bank = rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    data = types.SimpleNamespace(crops=crops, targets=crops[::-1].copy(), masks=np.zeros((8, 32, 32), np.uint8))
    losses, steps = {}, {}
    for name, cfg, masks in (("off", cfg0, None), ("bg", cfg1, data.masks), ("all_object", cfg1, data.masks + 255)):
        graphdef, state = train.init_state(cfg, mesh)
        if cfg not in steps:  # one compilation per config
            steps[cfg] = train.make_train_step(graphdef, cfg, mesh, backgrounds=bank)
        step = steps[cfg]
        feed = batches.BatchFeeder(
            types.SimpleNamespace(crops=crops, targets=data.targets, masks=masks), mesh, 8, masks is not None
        )
        _, metrics = step(state, feed.batch(np.arange(8)), jax.random.key(0))
        losses[name] = float(metrics["loss"])
    assert losses["bg"] != losses["off"]
    assert losses["all_object"] == pytest.approx(losses["off"], rel=1e-6)


def test_an_autoencoder_run_trains_on_preps_masks_and_patches(train_shard, tmp_path):
    """The pipeline's run end to end with background replacement (and the cosine schedule): the
    shards' masks and patches reach the step, the run finishes and records its config; a saved
    config of an earlier version with the retired train.background_kind loads where it says
    "photos" (what this version trains) and is refused in one line where it says "clutter"."""
    import json

    from pose_run_fixture import OBJ, ae_config

    data = shards.open_shards(train_shard)
    assert data.masks is not None and data.backgrounds is not None
    cfg = config.with_overrides(ae_config(), "train.background_prob=0.5", "train.lr_schedule=cosine")
    result = ae_latents.train_ae(tmp_path, OBJ, train_shard, cfg)
    assert result.stop_reason == "max_epochs" and np.isfinite(result.best_val_loss)
    run = run_layout.ae_dir(tmp_path, OBJ)
    trained = checkpoint.read_config(run).train
    assert trained.background_prob == 0.5 and trained.lr_schedule == "cosine"
    saved = json.loads((run / checkpoint.CONFIG_NAME).read_text())
    older = {**saved, "train": {**saved["train"], "background_kind": "photos"}}
    assert checkpoint.config_from_dict(older) == checkpoint.read_config(run)
    clutter = {**saved, "train": {**saved["train"], "background_kind": "clutter"}}
    with pytest.raises(checkpoint.RunDirError, match=r"train.background_kind='clutter' is an option of earlier"):
        checkpoint.config_from_dict(clutter, "old/config.json")
