"""Per-sample jittable augmentation: identity at prob 0, parameter ranges, torchvision formulas."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cvmljax.data import augment
from cvmljax.data.augment import apply_params, augment_batch, sample_params

SIDE = 16


@pytest.fixture(scope="module")
def images():
    return jax.random.uniform(jax.random.key(0), (8, SIDE, SIDE, 3))


def _params(batch=1, **overrides):
    """Every augmentation off, neutral values, with `overrides` set (each a length-B array)."""
    base = dict(
        jitter=jnp.zeros(batch, bool),
        brightness=jnp.ones(batch),
        contrast=jnp.ones(batch),
        saturation=jnp.ones(batch),
        jitter_order=jnp.tile(jnp.arange(3, dtype=jnp.int32), (batch, 1)),
        blur=jnp.zeros(batch, bool),
        sigma=jnp.ones(batch),
        affine=jnp.zeros(batch, bool),
        translate_xy=jnp.zeros((batch, 2)),
        scale=jnp.ones(batch),
        erase=jnp.zeros(batch, bool),
        erase_box=jnp.zeros((batch, 4), jnp.int32),
    )
    base.update(overrides)
    return augment.AugmentParams(**base)


def test_keep_window_leaves_out_only_the_affine_step(images):
    key = jax.random.key(7)
    p = sample_params(key, len(images), SIDE, prob=0.8)
    assert np.asarray(p.affine).any()
    kept = augment_batch(key, images, prob=0.8, keep_window=True)
    expected = apply_params(images, p._replace(affine=jnp.zeros_like(p.affine)))
    np.testing.assert_array_equal(np.asarray(kept), np.asarray(expected))
    moved = np.asarray(augment_batch(key, images, prob=0.8))
    np.testing.assert_array_equal(moved[~np.asarray(p.affine)], np.asarray(kept)[~np.asarray(p.affine)])


def test_prob_zero_is_identity(images):
    out = augment_batch(jax.random.key(1), images, prob=0.0)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(images))


def test_parameters_stay_in_range_over_many_draws():
    p = sample_params(jax.random.key(2), 4000, 128, prob=0.3, random_erasing=True)
    for name, (lo, hi) in [
        ("brightness", augment.BRIGHTNESS),
        ("contrast", augment.CONTRAST),
        ("saturation", augment.SATURATION),
        ("sigma", augment.BLUR_SIGMA),
        ("scale", augment.SCALE),
    ]:
        v = np.asarray(getattr(p, name))
        assert v.min() >= lo and v.max() <= hi, name
        assert v.max() - v.min() > 0.9 * (hi - lo), f"{name} does not cover its range"
    t = np.asarray(p.translate_xy)
    assert np.abs(t).max() <= 13 and np.all(t == np.round(t)) and np.abs(t).max() >= 12
    for flag in ("jitter", "blur", "affine"):
        rate = float(np.mean(np.asarray(getattr(p, flag))))
        assert 0.27 < rate < 0.33, (flag, rate)
    assert np.all(np.sort(np.asarray(p.jitter_order), axis=1) == np.arange(3))
    box = np.asarray(p.erase_box)[np.asarray(p.erase)]
    assert 0.4 < len(box) / 4000 < 0.52  # p = 0.5, times the rare no-fit case
    area = box[:, 2] * box[:, 3] / 128**2
    assert area.min() > 0.015 and area.max() < 0.36
    assert np.all(box[:, 0] + box[:, 2] <= 128) and np.all(box[:, 1] + box[:, 3] <= 128)
    assert not np.any(np.asarray(sample_params(jax.random.key(2), 100, 128).erase))


def test_samples_of_one_batch_get_different_parameters(images):
    p = sample_params(jax.random.key(3), 8, SIDE, prob=1.0)
    assert len(np.unique(np.asarray(p.brightness))) == 8
    assert len(np.unique(np.asarray(p.sigma))) == 8
    out = augment_batch(jax.random.key(3), jnp.broadcast_to(images[:1], images.shape), prob=1.0)
    flat = np.asarray(out).reshape(8, -1)
    assert all(not np.allclose(flat[0], flat[i]) for i in range(1, 8))


def test_output_range_and_jit(images):
    fn = jax.jit(lambda k, x: augment_batch(k, x, prob=1.0, random_erasing=True))
    for seed in range(3):
        out = np.asarray(fn(jax.random.key(seed), images))
        assert out.shape == images.shape and out.dtype == np.float32
        assert out.min() >= 0.0 and out.max() <= 1.0
    np.testing.assert_array_equal(np.asarray(fn(jax.random.key(7), images)), np.asarray(fn(jax.random.key(7), images)))


def test_color_jitter_matches_torchvision_formulas():
    x = jax.random.uniform(jax.random.key(4), (1, 8, 8, 3))
    gray = np.asarray(x[0]) @ np.array(augment.GRAY_WEIGHTS)
    out = apply_params(x, _params(jitter=jnp.array([True]), brightness=jnp.array([1.5])))
    np.testing.assert_allclose(out[0], np.clip(1.5 * np.asarray(x[0]), 0, 1), rtol=1e-6)
    out = apply_params(x, _params(jitter=jnp.array([True]), contrast=jnp.array([0.5])))
    np.testing.assert_allclose(out[0], 0.5 * np.asarray(x[0]) + 0.5 * gray.mean(), rtol=1e-5)
    out = apply_params(x, _params(jitter=jnp.array([True]), saturation=jnp.array([1.2])))
    want = np.clip(1.2 * np.asarray(x[0]) - 0.2 * gray[..., None], 0, 1)
    np.testing.assert_allclose(out[0], want, rtol=1e-5, atol=1e-7)


def test_jitter_order_matters_and_is_applied():
    x = jnp.full((1, 8, 8, 3), 0.6).at[0, 0, 0].set(jnp.array([0.9, 0.1, 0.3]))
    common = dict(jitter=jnp.array([True]), brightness=jnp.array([2.0]), contrast=jnp.array([0.5]))
    b_then_c = apply_params(x, _params(**common, jitter_order=jnp.array([[0, 1, 2]])))
    c_then_b = apply_params(x, _params(**common, jitter_order=jnp.array([[1, 0, 2]])))
    assert not np.allclose(b_then_c, c_then_b)


def test_blur_keeps_constants_and_matches_a_separable_gaussian():
    flat = jnp.full((1, 8, 8, 3), 0.3)
    out = apply_params(flat, _params(blur=jnp.array([True]), sigma=jnp.array([1.0])))
    np.testing.assert_allclose(out, flat, rtol=1e-6)
    impulse = jnp.zeros((1, 8, 8, 3)).at[0, 4, 4].set(1.0)
    out = np.asarray(apply_params(impulse, _params(blur=jnp.array([True]), sigma=jnp.array([0.8]))))
    g = np.exp(-0.5 * (np.arange(-2, 3) / 0.8) ** 2)
    g /= g.sum()
    np.testing.assert_allclose(out[0, 2:7, 2:7, 0], np.outer(g, g), rtol=1e-5)
    assert out[0, 0].max() == 0 and out[0, :, 0].max() == 0


def test_affine_translates_whole_pixels_and_fills_zeros():
    x = jax.random.uniform(jax.random.key(5), (1, 8, 8, 3))
    out = np.asarray(apply_params(x, _params(affine=jnp.array([True]), translate_xy=jnp.array([[2.0, -1.0]]))))
    np.testing.assert_allclose(out[0, :-1, 2:], np.asarray(x[0, 1:, :-2]), rtol=1e-6)
    assert np.all(out[0, :, :2] == 0) and np.all(out[0, -1] == 0)


def test_affine_scale_about_the_centre():
    # a 2x2 bright square at the centre of an 8x8 image grows under scale 2 and stays centred
    x = jnp.zeros((1, 8, 8, 3)).at[0, 3:5, 3:5].set(1.0)
    out = np.asarray(apply_params(x, _params(affine=jnp.array([True]), scale=jnp.array([2.0]))))[0, :, :, 0]
    np.testing.assert_allclose(out, out[::-1, ::-1], atol=1e-6)
    assert out[3:5, 3:5].min() == pytest.approx(1.0) and out.sum() > 4.0


def test_erasing_zeroes_the_box():
    x = jnp.ones((1, 8, 8, 3))
    out = np.asarray(apply_params(x, _params(erase=jnp.array([True]), erase_box=jnp.array([[1, 2, 3, 4]]))))
    assert np.all(out[0, 1:4, 2:6] == 0) and out[0].sum() == 3 * (64 - 12)
