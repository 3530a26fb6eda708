"""Procedural clutter (cvmljax.data.clutter) and background replacement of kind "clutter": shapes
painted where and in the order their parameters say, parameters in range and per sample,
p = 0 the identity, the object's pixels kept and only the others changed."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cvmljax.core import config
from cvmljax.data import background, clutter

SIDE = 32


def _params(**changes) -> clutter.ClutterParams:
    """One sample with one shape (a 10 x 6 px box at the centre, red) unless changed."""
    k = clutter.MAX_SHAPES
    base = dict(
        count=np.array([1]),
        kind=np.full((1, k), clutter.BOX),
        centre=np.full((1, k, 2), 16.0),
        half=np.tile(np.array([5.0, 3.0]), (1, k, 1)),
        angle=np.zeros((1, k)),
        thickness=np.full((1, k), 2.0),
        cell=np.full((1, k), 4.0),
        colour=np.tile(np.array([1.0, 0.0, 0.0]), (1, k, 1)),
        colour2=np.tile(np.array([0.0, 0.0, 1.0]), (1, k, 1)),
        flat=np.array([False]),
        flat_colour=np.array([[0.0, 1.0, 0.0]]),
    )
    base.update(changes)
    return clutter.ClutterParams(**{name: jnp.asarray(value) for name, value in base.items()})


def _paint(params, base_value=0.5):
    patches = jnp.full((1, SIDE, SIDE, 3), base_value, jnp.float32)
    return np.asarray(clutter.apply_params(patches, params))[0]


def test_a_box_covers_its_extent_and_nothing_else():
    out = _paint(_params())
    # Pixel centres at i + 0.5: x in 11..20 and y in 13..18 lie inside the box |x-16|<5, |y-16|<3.
    inside = np.zeros((SIDE, SIDE), bool)
    inside[13:19, 11:21] = True
    np.testing.assert_allclose(out[inside], np.tile([1.0, 0.0, 0.0], (inside.sum(), 1)), atol=1e-6)
    far = np.ones((SIDE, SIDE), bool)
    far[11:21, 9:23] = False  # one pixel of soft edge around the box
    np.testing.assert_allclose(out[far], 0.5, atol=1e-6)


def test_later_shapes_are_painted_over_earlier_ones():
    k = clutter.MAX_SHAPES
    centre = np.full((1, k, 2), 16.0)
    centre[0, 1] = [20.0, 16.0]  # the second box overlaps the first's right half
    colour = np.tile(np.array([1.0, 0.0, 0.0]), (1, k, 1))
    colour[0, 1] = [0.0, 1.0, 0.0]
    out = _paint(_params(count=np.array([2]), centre=centre, colour=colour))
    np.testing.assert_allclose(out[16, 12], [1.0, 0.0, 0.0], atol=1e-6)  # only the first
    np.testing.assert_allclose(out[16, 17], [0.0, 1.0, 0.0], atol=1e-6)  # both: the second on top
    np.testing.assert_allclose(out[16, 23], [0.0, 1.0, 0.0], atol=1e-6)  # only the second
    # Shapes past `count` are not drawn.
    np.testing.assert_allclose(_paint(_params(count=np.array([0]))), 0.5, atol=1e-6)


def test_each_kind_draws_its_own_shape():
    kind = lambda value: np.full((1, clutter.MAX_SHAPES), value)  # noqa: E731
    red = np.array([1.0, 0.0, 0.0])
    ellipse = _paint(_params(kind=kind(clutter.ELLIPSE)))
    np.testing.assert_allclose(ellipse[16, 16], red, atol=1e-6)
    np.testing.assert_allclose(ellipse[13, 11], 0.5, atol=1e-6)  # the box's corner is outside the ellipse
    line = _paint(_params(kind=kind(clutter.LINE)))  # 2 px thick along x, 10 px long
    np.testing.assert_allclose(line[15, 16], red, atol=1e-6)
    np.testing.assert_allclose(line[13, 16], 0.5, atol=1e-6)
    checker = _paint(_params(kind=kind(clutter.CHECKER)))  # 4 px cells from the centre
    np.testing.assert_allclose(checker[17, 17], red, atol=1e-6)  # u, v in (0, 4): even cell
    np.testing.assert_allclose(checker[17, 14], [0.0, 0.0, 1.0], atol=1e-6)  # u in (-4, 0): odd cell
    flat = _paint(_params(count=np.array([0]), flat=np.array([True])))
    np.testing.assert_allclose(flat, np.broadcast_to([0.0, 1.0, 0.0], flat.shape), atol=1e-6)


def test_parameters_in_range_and_different_per_sample():
    n, side = 3000, 64
    p = jax.tree.map(np.asarray, clutter.sample_params(jax.random.key(0), n, side))
    assert p.count.min() == clutter.MIN_SHAPES and p.count.max() == clutter.MAX_SHAPES
    assert set(np.unique(p.kind)) == {clutter.BOX, clutter.ELLIPSE, clutter.LINE, clutter.CHECKER}
    lo, hi = clutter.HALF_EXTENT
    assert p.half.min() >= lo * side and p.half.max() <= hi * side
    assert p.centre.min() >= -0.1 * side and p.centre.max() <= 1.1 * side
    assert p.cell.min() >= clutter.CHECKER_CELL[0] * side and p.cell.max() <= clutter.CHECKER_CELL[1] * side
    assert p.thickness.min() >= clutter.LINE_THICKNESS[0] and p.thickness.max() <= clutter.LINE_THICKNESS[1]
    assert p.colour.min() >= 0.0 and p.colour.max() <= 1.0
    grey = np.ptp(p.colour, axis=-1) == 0.0
    assert abs(grey.mean() - clutter.P_GREY) < 0.02
    assert abs(p.flat.mean() - clutter.P_FLAT) < 0.03
    assert len({row.tobytes() for row in p.centre}) == n
    out = np.asarray(clutter.clutter(jax.random.key(1), jnp.full((8, side, side, 3), 0.5)))
    assert out.min() >= 0.0 and out.max() <= 1.0 + 1e-6
    assert len({row.tobytes() for row in out.reshape(8, -1)}) == 8


def _inputs(n=6, side=16, seed=0):
    rng = np.random.default_rng(seed)
    images = rng.uniform(0.0, 1.0, (n, side, side, 3)).astype(np.float32)
    masks = np.zeros((n, side, side), np.uint8)
    masks[:, 4:12, 5:11] = 255
    masks[:, 4, 5:11] = 128
    bank = rng.integers(0, 256, (5, side, side, 3), dtype=np.uint8)
    return jnp.asarray(images), jnp.asarray(masks), jnp.asarray(bank)


def test_clutter_backgrounds_keep_the_object_and_change_the_rest():
    x, m, bank = _inputs()
    np.testing.assert_array_equal(
        np.asarray(background.replace_backgrounds(jax.random.key(1), x, m, bank, 0.0, "clutter")), np.asarray(x)
    )
    out = np.asarray(background.replace_backgrounds(jax.random.key(2), x, m, bank, 1.0, "clutter"))
    photos = np.asarray(background.replace_backgrounds(jax.random.key(2), x, m, bank, 1.0, "photos"))
    obj, bg = np.asarray(m) == 255, np.asarray(m) == 0
    np.testing.assert_array_equal(out[obj], np.asarray(x)[obj])
    assert np.abs(out[bg] - np.asarray(x)[bg]).mean() > 0.1  # the background is replaced
    assert not np.allclose(out[bg], photos[bg])  # and not by the bare photo patches
    edge = np.asarray(m) == 128  # soft edges blend the object with the cluttered patch
    assert np.all(np.abs(out[edge] - np.asarray(x)[edge]) <= (127 / 255) + 1e-6)


def test_a_cluttered_patch_is_the_clutter_of_its_drawn_bank_patch():
    x, m, bank = _inputs(n=20)
    key = jax.random.key(3)
    params = background.sample_params(key, 20, 5, 1.0)
    draw = background.sample_clutter(jax.random.key(4), 20, 5, 16)
    assert draw.base.shape == (min(20, background.CLUTTER_PER_BATCH),)
    out = np.asarray(background.apply_params(x, jnp.zeros((20, 16, 16)), bank, params, draw))
    painted = np.asarray(clutter.apply_params(jnp.asarray(bank)[draw.base].astype(jnp.float32) / 255.0, draw.shapes))
    for i in range(20):
        patch = painted[int(draw.slot[i])]
        patch = patch[:, ::-1] if bool(params.flip_lr[i]) else patch
        patch = patch[::-1] if bool(params.flip_ud[i]) else patch
        np.testing.assert_allclose(out[i], patch, atol=1e-6)


def test_unknown_kinds_are_refused():
    x, m, bank = _inputs()
    with pytest.raises(ValueError, match="kind 'noise'"):
        background.replace_backgrounds(jax.random.key(0), x, m, bank, 0.5, "noise")
    with pytest.raises(config.ConfigError, match="train.background_kind"):
        config.with_overrides(config.tiny(), "train.background_kind=noise")
    assert config.with_overrides(config.tiny(), "train.background_kind=clutter").train.background_kind == "clutter"
