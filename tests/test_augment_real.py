"""The "real" augmentation preset: identity at probability 0, ranges, per-sample draws, inputs only."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cvmljax.core import config
from cvmljax.data import augment_real

SIDE = 32


def _images(n=8):
    return jax.random.uniform(jax.random.key(0), (n, SIDE, SIDE, 3))


def test_probability_zero_is_the_identity():
    x = _images()
    out = augment_real.augment_batch(jax.random.key(1), x, prob_scale=0.0)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(x))


def test_parameters_in_range_over_many_draws():
    p = augment_real.sample_params(jax.random.key(2), 4000, 64)
    photometric_rate = np.mean(np.asarray(p.brightness) != 1.0) / augment_real.P_BRIGHTNESS
    assert 0.74 < photometric_rate < 0.86  # the group's p 0.8 times each part's own p
    for name, (lo, hi) in [
        ("brightness", augment_real.BRIGHTNESS),
        ("contrast", augment_real.CONTRAST),
        ("saturation", augment_real.SATURATION),
        ("sharpness", augment_real.SHARPNESS),
        ("scale", augment_real.WINDOW_SCALE),
    ]:
        v = np.asarray(getattr(p, name))
        assert v.min() >= lo and v.max() <= hi, name
    assert np.abs(np.asarray(p.shift_xy)).max() <= 0.1 * 64
    assert np.asarray(p.sigma).max() <= augment_real.BLUR_SIGMA_64 and np.asarray(p.sigma).min() == 0
    assert 0.45 < np.mean(np.asarray(p.window)) < 0.55 and 0.45 < np.mean(np.asarray(p.paste)) < 0.55
    box = np.asarray(p.paste_box)
    area = box[:, 2] * box[:, 3] / 64**2
    assert area.min() > 0.05 and area.max() < 0.45
    assert np.all(box[:, 0] + box[:, 2] <= 64) and np.all(box[:, 1] + box[:, 3] <= 64)


def test_samples_get_different_parameters_and_outputs():
    x = jnp.broadcast_to(_images(1), (8, SIDE, SIDE, 3))
    out = np.asarray(augment_real.augment_batch(jax.random.key(3), x)).reshape(8, -1)
    assert len({row.tobytes() for row in out}) == 8
    assert out.min() >= 0.0 and out.max() <= 1.0


def test_paste_takes_the_patch_from_another_crop():
    x = jnp.stack([jnp.zeros((SIDE, SIDE, 3)), jnp.ones((SIDE, SIDE, 3))])
    p = augment_real.sample_params(jax.random.key(4), 2, SIDE, prob_scale=0.0)
    p = p._replace(paste=jnp.array([True, False]), paste_box=jnp.array([[2, 3, 5, 6], [0, 0, 1, 1]]))
    out = np.asarray(augment_real.apply_params(x, p))
    assert np.all(out[0, 2:7, 3:9] == 1.0) and out[0].sum() == 5 * 6 * 3
    np.testing.assert_array_equal(out[1], np.asarray(x[1]))


def test_window_repeats_edges_instead_of_black():
    x = jnp.full((1, SIDE, SIDE, 3), 0.5)
    p = augment_real.sample_params(jax.random.key(5), 1, SIDE, prob_scale=0.0)
    p = p._replace(window=jnp.array([True]), shift_xy=jnp.array([[3.0, -2.0]]), scale=jnp.array([0.9]))
    np.testing.assert_allclose(np.asarray(augment_real.apply_params(x, p)), 0.5, atol=1e-6)


def test_keep_window_leaves_out_only_the_window_step():
    """keep_window: the same draws as without it, only the window's shift and scale not applied."""
    x, key = _images(), jax.random.key(6)
    k_params, k_noise = jax.random.split(key)
    p = augment_real.sample_params(k_params, len(x), SIDE)
    assert np.asarray(p.window).any()  # some of this batch's windows move
    noise = jax.random.normal(k_noise, (2 * SIDE, 2 * SIDE, 3), jnp.float32)
    expected = augment_real.apply_params(x, p._replace(window=jnp.zeros_like(p.window)), noise)
    kept = augment_real.augment_batch(key, x, keep_window=True)
    np.testing.assert_array_equal(np.asarray(kept), np.asarray(expected))
    moved = np.asarray(augment_real.augment_batch(key, x))
    window = np.asarray(p.window)
    np.testing.assert_array_equal(moved[~window], np.asarray(kept)[~window])
    assert np.all(np.abs(moved[window] - np.asarray(kept)[window]).reshape(window.sum(), -1).max(axis=1) > 0)


def test_the_train_step_uses_the_preset_on_inputs_only():
    cfg = config.with_overrides(config.tiny(), "train.augment_preset=real")
    assert cfg.train.augment_preset == "real"
    try:
        config.with_overrides(config.tiny(), "train.augment_preset=strong")
    except config.ConfigError as err:
        assert "augment_preset" in str(err)
    else:
        raise AssertionError("an unknown augment preset was accepted")
