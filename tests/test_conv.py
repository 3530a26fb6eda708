"""cvmljax.nn.conv: the CPU gradient forms equal lax's convolution gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conv_problems import conv_problem as _problem

from cvmljax.nn import conv


def _lax_grads(x, kernel, stride, pad, dy):
    return jax.vjp(lambda x, k: conv._lax_conv(x, k, stride, pad), x, kernel)[1](dy)


# (h, w, k, stride, pad): the nets' layers (5x5 s2 p2, 7x7 s2 p3, 1x1 s2, 3x3 s1 p1) and
# the corners: odd and non-square maps, stride 3, no padding, padding beyond k // 2, 2x2 outputs
EXACT_CASES = [
    (8, 9, 5, 2, 2),
    (7, 6, 5, 2, 2),
    (9, 10, 7, 2, 3),
    (8, 8, 1, 2, 0),
    (6, 7, 3, 1, 1),
    (5, 5, 5, 1, 2),
    (7, 7, 3, 3, 1),
    (7, 8, 5, 3, 3),
    (6, 6, 3, 2, 0),
    (4, 4, 5, 2, 2),
    (5, 6, 1, 1, 0),
    (8, 8, 3, 2, 1),
]


@pytest.mark.parametrize("h, w, k, stride, pad", EXACT_CASES)
def test_gradient_forms_are_exact_in_float64(h, w, k, stride, pad):
    """Every form is the same sum of products as lax's gradient: equal to float64 rounding."""
    with jax.enable_x64(True):
        x, kernel, dy = _problem(h, w, 3, 4, k, stride, pad, jnp.float64)

        @jax.jit  # one compile per case instead of one per eager op
        def forms(x, kernel, dy):
            return (
                [
                    conv.forward_matmul(x, kernel, stride, pad),
                    conv.input_grad_matmul(dy, kernel, stride, pad, h, w),
                    conv.input_grad_phases(dy, kernel, stride, pad, h, w),
                    conv.filter_grad_patches(x, dy, k, stride, pad),
                    conv.filter_grad_scan(x, dy, k, stride, pad),
                ],
                (conv._lax_conv(x, kernel, stride, pad), *_lax_grads(x, kernel, stride, pad, dy)),
            )

        got, (y, dx, dk) = forms(x, kernel, dy)
        for a, b in zip(got, (y, dx, dx, dk, dk)):
            assert a.shape == b.shape and a.dtype == jnp.float64
            assert float(jnp.max(jnp.abs(a - b))) < 1e-12


@pytest.mark.parametrize("chunk_floats", [1, 2 * 5 * 5 * 3 * 3, 1 << 22])
def test_filter_grad_scan_tiles_rows_exactly(monkeypatch, chunk_floats):
    """One output row per tile, a few rows (12 = 4 tiles of 3 here), or one tile per image."""
    monkeypatch.setattr(conv, "PATCHES_CHUNK_FLOATS", chunk_floats)
    with jax.enable_x64(True):
        for h, w, k, stride, pad in [(12, 5, 3, 1, 1), (13, 6, 5, 2, 2), (7, 7, 3, 1, 1)]:
            x, kernel, dy = _problem(h, w, 3, 2, k, stride, pad, jnp.float64)
            got = jax.jit(lambda x, dy: conv.filter_grad_scan(x, dy, k, stride, pad))(x, dy)
            want = _lax_grads(x, kernel, stride, pad, dy)[1]
            assert float(jnp.max(jnp.abs(got - want))) < 1e-12


# (h, c_in, c_out, k, stride): one case per rule, as in the nets (small widths)
RULE_CASES = {
    "matmul forward, 5x5 on a 4x4 map": (4, 16, 24, 5, 1),
    "matmul input grad, 1x1 stride 2": (16, 8, 16, 1, 2),
    "matmul input grad, 4x4 output": (8, 16, 24, 5, 2),
    "phase input grad, strided": (32, 8, 16, 5, 2),
    "scan filter grad, 3x3": (16, 16, 64, 3, 1),
    "scan filter grad, RGB stem": (64, 3, 16, 7, 2),
    "lax filter grad, 8x8 output": (16, 32, 16, 5, 2),
    "winograd, 5x5": (16, 32, 32, 5, 1),
    "winograd, 3x3": (16, 32, 64, 3, 1),
    "winograd, 5x5 stride 2": (32, 8, 32, 5, 2),
}


@pytest.mark.parametrize("case", sorted(RULE_CASES))
def test_conv2d_value_and_gradients_match_lax(case):
    h, c_in, c_out, k, stride = RULE_CASES[case]
    batch = conv.WINOGRAD_MIN_BATCH if case.startswith("winograd") else 2
    x, kernel, dy = _problem(h, h, c_in, c_out, k, stride, k // 2, jnp.float32, seed=1, batch=batch)
    assert conv.uses_winograd(k, stride, batch, c_in, c_out, *dy.shape[1:3], x.dtype) == case.startswith("winograd")
    y, vjp = jax.vjp(lambda x, kk: conv.conv2d(x, kk, stride, k // 2), x, kernel)
    want = conv._lax_conv(x, kernel, stride, k // 2)
    np.testing.assert_allclose(y, want, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(want))))
    got = jax.jit(vjp)(dy)
    # Winograd's transforms (points +-2, +-1/2) round more: its filter gradient, a sum over
    # B x H x W products, differs by up to ~1e-5 of the gradient's scale
    tol = 5e-5 if case.startswith("winograd") else 1e-5
    for a, b in zip(got, _lax_grads(x, kernel, stride, k // 2, dy)):
        assert a.dtype == b.dtype
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol * float(jnp.max(jnp.abs(b))))


def test_rules_pick_the_forms_the_docstring_states():
    assert conv.uses_matmul_forward(5, 4, 4) and not conv.uses_matmul_forward(5, 8, 8)
    assert not conv.uses_matmul_forward(3, 4, 4)
    assert conv.input_grad_form(5, 2, 4, 4) == conv.input_grad_form(5, 1, 8, 8) == "matmul"
    assert conv.input_grad_form(1, 2, 32, 32) == "matmul"
    assert conv.input_grad_form(5, 2, 16, 16) == "phases" and conv.input_grad_form(5, 1, 16, 16) == "lax"
    assert conv.filter_grad_form(1, 8, 8) == "patches"
    assert conv.filter_grad_form(5, 16, 16) == "scan" and conv.filter_grad_form(3, 64, 64) == "scan"
    assert conv.filter_grad_form(5, 8, 8) == "lax"


def test_cpu_gradient_of_a_strided_conv_has_no_input_dilated_convolution():
    """The point of the module: XLA:CPU's input-dilated convolution (its transposed strided conv)
    is not in the compiled gradient; on other platforms lax's own gradient is kept."""
    x, kernel, dy = _problem(16, 16, 8, 8, 5, 2, 2, jnp.float32)
    loss = jax.jit(jax.grad(lambda x, k: jnp.sum(conv.conv2d(x, k, 2, 2) ** 2), argnums=(0, 1)))
    hlo = loss.lower(x, kernel).compile().as_text()
    assert "lhs_dilate" not in hlo
    reference = jax.jit(jax.grad(lambda x, k: jnp.sum(conv._lax_conv(x, k, 2, 2) ** 2), argnums=(0, 1)))
    assert "lhs_dilate" in reference.lower(x, kernel).compile().as_text()  # the test can fail
    jaxpr = jax.make_jaxpr(loss)(x, kernel)
    conds = [e for e in jaxpr.jaxpr.eqns[0].params["jaxpr"].eqns if e.primitive.name == "cond"]
    assert [e.params["branches_platforms"] for e in conds] == [(("cpu",), None)]


def test_bfloat16_gradients_keep_the_dtype():
    x, kernel, dy = _problem(8, 8, 4, 64, 3, 1, 1, jnp.bfloat16)
    dx, dk = jax.vjp(lambda x, k: conv.conv2d(x, k, 1, 1), x, kernel)[1](dy)
    assert dx.dtype == dk.dtype == jnp.bfloat16
    ref = _lax_grads(x.astype(jnp.float32), kernel.astype(jnp.float32), 1, 1, dy.astype(jnp.float32))
    for a, b in zip((dx, dk), ref):
        np.testing.assert_allclose(np.asarray(a, np.float32), b, rtol=0.05, atol=0.05 * float(jnp.max(jnp.abs(b))))
