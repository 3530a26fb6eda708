"""Procedural clutter for background replacement: random shapes painted over the photo patch.

Why: on the real LM-O images the crops' surroundings (the desk, the marker board, cables and
objects we have no meshes for) are far brighter and busier than our rooms' (docs/experiments.md, "Where
the gap sits", studies/surroundings_gap.py: the grey level around the object 85 against 52 in our
training crops, its spread within a crop 50 against 21), and swapping the surroundings of the
real crops for the twin render's lowers the median rotation error from 48.6 to 33.6 degrees.
Domain randomisation's answer (Tobin et al. 2017; the AAE's and CosyPose's distractors):
surroundings of every brightness, colour and contrast, so that none of them carries
information. Nothing here is fitted to any test image: colours are uniform over the RGB cube
(or grey, black to white), sizes and counts span a wide range. Measured on the real images it
did not close the gap (docs/experiments.md: small gains at p 0.5 within a seed's reach, worse at p 1).

Per sample (`background_kind = "clutter"`; cvmljax.data.background does the compositing):
- the base: the sample's photo patch, or with P_FLAT a flat random colour;
- 2-16 shapes, each a box, an ellipse, a line (a cable: 1-4 px thick at 64 px) or a
  checkerboard box (two colours, cells of 4-15 % of the side: marker boards, tiles, text), of
  half-extent 4-40 % of the side, anywhere around the crop, at any angle; painted in order, each
  a soft-edged (one pixel, from its signed distance) opaque fill.
All jittable; shapes are drawn at the crop's resolution with sizes as fractions of its side, so
the look does not depend on S.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

MAX_SHAPES, MIN_SHAPES = 16, 2
HALF_EXTENT = (0.04, 0.40)  # fraction of the side
CHECKER_CELL = (0.04, 0.15)  # fraction of the side
LINE_THICKNESS = (1.0, 4.0)  # px at 64 px, scaled with the side
P_GREY = 0.3  # a shape's colour a grey level (black to white) instead of any colour
P_FLAT = 0.25  # the base a flat colour instead of the photo patch
BOX, ELLIPSE, LINE, CHECKER = 0, 1, 2, 3
N_KINDS = 4


class ClutterParams(NamedTuple):
    """Per-sample parameters, leading batch axis B; K = MAX_SHAPES shapes, the first `count` drawn."""

    count: jax.Array  # (B,) int32
    kind: jax.Array  # (B, K) int32: BOX, ELLIPSE, LINE, CHECKER
    centre: jax.Array  # (B, K, 2) px (x, y), pixel centres at integer + 0.5
    half: jax.Array  # (B, K, 2) px half-extents along the shape's own axes
    angle: jax.Array  # (B, K) rad
    thickness: jax.Array  # (B, K) px, lines only
    cell: jax.Array  # (B, K) px, checkerboards only
    colour: jax.Array  # (B, K, 3) in [0, 1]
    colour2: jax.Array  # (B, K, 3) the checkerboard's other colour
    flat: jax.Array  # (B,) bool: the base is flat_colour, not the photo patch
    flat_colour: jax.Array  # (B, 3)


def _colours(key, shape):
    """Uniform over the RGB cube, or with P_GREY a grey level uniform from black to white."""
    k_grey, k_level, k_rgb = jax.random.split(key, 3)
    grey = jax.random.bernoulli(k_grey, P_GREY, shape)
    level = jax.random.uniform(k_level, shape)
    rgb = jax.random.uniform(k_rgb, shape + (3,))
    return jnp.where(grey[..., None], jnp.repeat(level[..., None], 3, axis=-1), rgb)


@functools.partial(jax.jit, static_argnums=(1, 2))
def sample_params(key: jax.Array, batch: int, side: int) -> ClutterParams:
    keys = jax.random.split(key, 10)
    k = (batch, MAX_SHAPES)
    scale = side / 64.0
    return ClutterParams(
        count=jax.random.randint(keys[0], (batch,), MIN_SHAPES, MAX_SHAPES + 1),
        kind=jax.random.randint(keys[1], k, 0, N_KINDS),
        # Centres up to 10 % outside the crop: shapes that enter from the border.
        centre=jax.random.uniform(keys[2], k + (2,), minval=-0.1 * side, maxval=1.1 * side),
        half=jax.random.uniform(keys[3], k + (2,), minval=HALF_EXTENT[0] * side, maxval=HALF_EXTENT[1] * side),
        angle=jax.random.uniform(keys[4], k, maxval=jnp.pi),
        thickness=jax.random.uniform(keys[5], k, minval=LINE_THICKNESS[0] * scale, maxval=LINE_THICKNESS[1] * scale),
        cell=jax.random.uniform(keys[6], k, minval=CHECKER_CELL[0] * side, maxval=CHECKER_CELL[1] * side),
        colour=_colours(keys[7], k),
        colour2=_colours(keys[8], k),
        flat=jax.random.bernoulli(keys[9], P_FLAT, (batch,)),
        flat_colour=_colours(jax.random.fold_in(keys[9], 1), (batch,)),
    )


def _signed_distance(kind, u, v, half, thickness):
    """Signed distance (px, negative inside) of each kind in the shape's own frame (u, v)."""
    qx, qy = jnp.abs(u) - half[0], jnp.abs(v) - half[1]
    box = jnp.hypot(jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0)) + jnp.minimum(jnp.maximum(qx, qy), 0.0)
    # The ellipse's distance to first order (exact on its axes), good enough for a one-pixel edge.
    ellipse = (jnp.hypot(u / half[0], v / half[1]) - 1.0) * jnp.minimum(half[0], half[1])
    line = jnp.hypot(jnp.maximum(jnp.abs(u) - half[0], 0.0), v) - 0.5 * thickness
    return jnp.select([kind == ELLIPSE, kind == LINE], [ellipse, line], box)


def _paint(base_SxSx3, p: ClutterParams):
    """One sample: the shapes of p painted in order over base (float in [0, 1]).

    All K shapes at once (a loop over them runs ~6x slower on XLA's CPU backend): with alpha_k
    the coverage of shape k, painting in order is
        out = base prod_k (1 - alpha_k) + sum_k colour_k alpha_k prod_{j > k} (1 - alpha_j).
    """
    side = base_SxSx3.shape[0]
    y, x = jnp.mgrid[0:side, 0:side].astype(jnp.float32) + 0.5
    dx, dy = x[None] - p.centre[:, 0, None, None], y[None] - p.centre[:, 1, None, None]  # (K, S, S)
    c, s = jnp.cos(p.angle)[:, None, None], jnp.sin(p.angle)[:, None, None]
    u, v = c * dx + s * dy, -s * dx + c * dy
    half = (p.half[:, 0, None, None], p.half[:, 1, None, None])
    sd = _signed_distance(p.kind[:, None, None], u, v, half, p.thickness[:, None, None])
    drawn = jnp.arange(MAX_SHAPES) < p.count
    alpha = jnp.clip(0.5 - sd, 0.0, 1.0) * drawn[:, None, None]  # (K, S, S)
    cell = p.cell[:, None, None]
    parity = (jnp.floor(u / cell) + jnp.floor(v / cell)) % 2 == 1
    second = (p.kind[:, None, None] == CHECKER) & parity
    colour = jnp.where(second[..., None], p.colour2[:, None, None, :], p.colour[:, None, None, :])  # (K, S, S, 3)
    keep = 1.0 - alpha
    # after[k] = prod_{j > k} (1 - alpha_j): how much of shape k the later ones leave visible.
    after = jnp.cumprod(keep[::-1], axis=0)[::-1]
    after = jnp.concatenate([after[1:], jnp.ones_like(after[:1])], axis=0)
    painted = jnp.sum(colour * (alpha * after)[..., None], axis=0)
    return base_SxSx3 * (after[0] * keep[0])[..., None] + painted


@jax.jit
def apply_params(patches_BxSxSx3, params: ClutterParams):
    """Cluttered copies of float patches in [0, 1] (jittable)."""
    base = jnp.where(params.flat[:, None, None, None], params.flat_colour[:, None, None, :], patches_BxSxSx3)
    return jax.vmap(_paint)(base, params)


def clutter(key: jax.Array, patches_BxSxSx3):
    """Random clutter over each of a batch of float patches in [0, 1] (B, S, S, 3)."""
    batch, side = patches_BxSxSx3.shape[0], patches_BxSxSx3.shape[1]
    return apply_params(patches_BxSxSx3, sample_params(key, batch, side))
