"""cvmljax.nn.winograd: Winograd F(m, r) convolution and its gradients equal lax's convolution."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conv_problems import conv_problem

from cvmljax.nn import conv, winograd


@pytest.mark.parametrize("m, r", [(2, 3), (4, 3), (2, 5), (4, 5), (4, 4), (6, 3)])
def test_toom_cook_matrices_satisfy_the_identity(m, r):
    """sum_j A^T[i, j] G[j, k] B^T[j, l] = [l == i + k]: Y = A^T[(G g) * (B^T d)] is correlation."""
    at, g, bt = winograd.matrices(m, r)
    n = m + r - 1
    assert at.shape == (m, n) and g.shape == (n, r) and bt.shape == (n, n)
    identity = np.einsum("ij,jk,jl->ikl", at, g, bt)
    want = np.array([[[float(j == i + k) for j in range(n)] for k in range(r)] for i in range(m)])
    np.testing.assert_allclose(identity, want, atol=1e-13)


def _max_rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


# (h, w, k, stride, pad): maps that are and are not multiples of the tile, non-square, smaller
# than one tile, no padding, padding beyond k // 2; stride 2 through the phase form
CASES = [
    (16, 16, 5, 1, 2),
    (19, 17, 5, 1, 2),
    (6, 5, 5, 1, 2),
    (9, 11, 3, 1, 1),
    (8, 8, 3, 1, 0),
    (7, 9, 5, 1, 3),
    (16, 16, 5, 2, 2),
    (17, 15, 5, 2, 2),
    (16, 16, 5, 2, 0),
    (19, 18, 5, 2, 3),
]


@pytest.mark.parametrize(
    "h, w, k, stride, pad, m",
    [(*case, 4) for case in CASES] + [(19, 17, 5, 1, 2, 2), (17, 15, 5, 2, 2, 2), (9, 11, 3, 1, 1, 2)],
)
def test_forward_and_gradients_are_exact_in_float64(h, w, k, stride, pad, m, monkeypatch):
    """F(4x4) as conv2d uses it, and F(2x2) on a few cases: every tile size is exact."""
    monkeypatch.setattr(conv, "WINOGRAD_TILE", m)
    with jax.enable_x64(True):
        x, kernel, dy = conv_problem(h, w, 4, 5, k, stride, pad, jnp.float64, batch=3)

        @jax.jit
        def both(x, kernel, dy):
            y, vjp = jax.vjp(lambda x, kk: conv._lax_conv(x, kk, stride, pad), x, kernel)
            return (
                (conv.winograd_conv(x, kernel, stride, pad), *conv.winograd_conv_grads(x, kernel, dy, stride, pad)),
                (y, *vjp(dy)),
            )

        got, want = both(x, kernel, dy)
        for a, b in zip(got, want):
            assert a.shape == b.shape and a.dtype == jnp.float64
            assert _max_rel(a, b) < 1e-13


@pytest.mark.parametrize("chunk_floats", [1, 8 * 8 * 16 * 5 * 2, 1 << 23])
def test_batch_chunks_give_the_same_result(monkeypatch, chunk_floats):
    """One image per chunk, two (of six), or the whole batch in one."""
    monkeypatch.setattr(winograd, "CHUNK_FLOATS", chunk_floats)
    with jax.enable_x64(True):
        x, kernel, dy = conv_problem(13, 14, 5, 3, 5, 1, 2, jnp.float64, batch=6)
        got = jax.jit(lambda x, kk, dy: (winograd.conv(x, kk, 2, 4), *winograd.conv_grads(x, kk, dy, 2, 4)))(
            x, kernel, dy
        )
        y, vjp = jax.vjp(lambda x, kk: conv._lax_conv(x, kk, 1, 2), x, kernel)
        for a, b in zip(got, (y, *vjp(dy))):
            assert _max_rel(a, b) < 1e-13


def test_float32_error_is_a_few_ulps_of_the_output_scale():
    """F(4x4, 5x5) in float32: the rounding the transforms add stays near 1e-6 relative."""
    x, kernel, _ = conv_problem(32, 32, 64, 64, 5, 1, 2, jnp.float32)
    got = np.asarray(winograd.conv(x, kernel, 2, 4), np.float64)
    with jax.enable_x64(True):
        ref = np.asarray(conv._lax_conv(jnp.asarray(x, jnp.float64), jnp.asarray(kernel, jnp.float64), 1, 2))
    error = np.abs(got - ref).max() / np.abs(ref).max()
    assert 1e-8 < error < 1e-5  # float32 rounding, and nothing worse


def test_rule_picks_winograd_only_where_it_pays():
    f32 = jnp.float32
    assert conv.uses_winograd(5, 1, 32, 128, 128, 64, 64, f32) and conv.uses_winograd(3, 1, 32, 256, 512, 32, 32, f32)
    assert conv.uses_winograd(5, 2, 32, 128, 256, 32, 32, f32)  # 3x3 on 4 x 128 phases
    assert not conv.uses_winograd(5, 2, 32, 3, 128, 64, 64, f32)  # RGB input: 12 phase channels
    assert not conv.uses_winograd(3, 1, 32, 128, 12, 64, 64, f32)  # the decoder's RGB output layer
    assert not conv.uses_winograd(5, 1, 32, 512, 512, 8, 8, f32)  # maps below 16x16
    assert not conv.uses_winograd(7, 2, 32, 64, 64, 64, 64, f32) and not conv.uses_winograd(
        1, 1, 32, 64, 64, 64, 64, f32
    )
    assert not conv.uses_winograd(5, 1, 32, 128, 128, 64, 64, jnp.bfloat16)
    assert not conv.uses_winograd(5, 1, 1, 128, 128, 64, 64, f32)  # the predictor's single crop
    (batch,) = jax.export.symbolic_shape("b")  # an exported network's batch: any size, no Winograd
    assert not conv.uses_winograd(5, 1, batch, 128, 128, 64, 64, f32)


def test_cpu_step_of_a_winograd_layer_has_no_convolution():
    """Forward and both gradients run as batched matmuls: no convolution is left to XLA:CPU."""
    x, kernel, _ = conv_problem(16, 16, 32, 32, 5, 1, 2, jnp.float32, batch=16)
    grad = jax.jit(jax.grad(lambda x, k: jnp.sum(conv.conv2d(x, k, 1, 2) ** 2), argnums=(0, 1)))
    assert "convolution(" not in grad.lower(x, kernel).compile().as_text()
    reference = jax.jit(jax.grad(lambda x, k: jnp.sum(conv._lax_conv(x, k, 1, 2) ** 2), argnums=(0, 1)))
    assert "convolution(" in reference.lower(x, kernel).compile().as_text()  # the test can fail
