"""2D convolution (NHWC, HWIO) whose gradients avoid XLA:CPU's slow cases.

The forward is lax's convolution on every device. On CPU the backward takes, per layer, the
faster of two exact forms; elsewhere it is lax's own (cuDNN and the TPU are fast at all of
these). Measured on this project's 2-core AVX-512 machine, jaxlib 0.10.2, batch 32 (see
benchmarks/conv_grads.py):

- input gradient of a convolution whose output map has at most 64 pixels (the 8x8 and 4x4
  stages): XLA lowers it to an input-dilated convolution that runs at ~1 GFLOP/s on 4x4 maps
  (a 5x5, 512-channel layer: 5.0 s); as one matmul dy @ kernel^T to patches, then summing
  each tap's patch back into place, the same gradient takes 60 ms;
- filter gradient of a convolution with K*K*C_in <= 2304 and C_out >= 64 (the fast decoder's
  3x3 layers, 1x1 shortcuts, stems on RGB): a single patches^T @ dy matmul is 1.3-2x faster
  than XLA's "window as large as the map" convolution.

Both are sums of the same products as lax's; they differ from it by float rounding only.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

DIMENSION_NUMBERS = ("NHWC", "HWIO", "NHWC")
MATMUL_INPUT_GRAD_MAX_PIXELS = 64  # output maps of at most 8x8
PATCHES_FILTER_GRAD_MAX_DEPTH = 2304  # K * K * C_in (a 3x3 conv over 256 channels)
PATCHES_FILTER_GRAD_MIN_OUT = 64  # fewer outputs leave the matmul memory-bound


def _lax_conv(x, kernel, stride: int, pad: int):
    return jax.lax.conv_general_dilated(x, kernel, (stride, stride), ((pad, pad), (pad, pad)),
                                        dimension_numbers=DIMENSION_NUMBERS)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x_BxHxWxC: jax.Array, kernel_KxKxCxO: jax.Array, stride: int, pad: int) -> jax.Array:
    """Cross-correlation with a square kernel, equal stride and padding pad on every side.

    Same values as lax.conv_general_dilated(x, kernel, (stride, stride), ((pad, pad),) * 2,
    ("NHWC", "HWIO", "NHWC")); only the way the gradients are computed on CPU differs.
    """
    return _lax_conv(x_BxHxWxC, kernel_KxKxCxO, stride, pad)


def _conv2d_fwd(x, kernel, stride, pad):
    return _lax_conv(x, kernel, stride, pad), (x, kernel)


def _tap_slices(xp, k: int, stride: int, out_h: int, out_w: int):
    """xp's pixels that tap (u, v) of the kernel meets, for every output pixel: [u][v] -> BxHoxWoxC."""
    return [[xp[:, u:u + stride * (out_h - 1) + 1:stride, v:v + stride * (out_w - 1) + 1:stride, :]
             for v in range(k)] for u in range(k)]


def input_grad_matmul(dy_BxHoxWoxO, kernel, stride: int, pad: int, in_h: int, in_w: int):
    """d(conv)/dx as dy @ kernel^T to per-pixel patches, each tap then added back in place."""
    k = kernel.shape[0]
    out_h, out_w = dy_BxHoxWoxO.shape[1:3]
    patches = jnp.einsum("bhwo,uvco->bhwuvc", dy_BxHoxWoxO, kernel)
    padded_h, padded_w = in_h + 2 * pad, in_w + 2 * pad
    span_h, span_w = stride * (out_h - 1) + 1, stride * (out_w - 1) + 1
    zero = jnp.zeros((), patches.dtype)
    total = None
    for u in range(k):
        for v in range(k):
            # interior padding puts the output grid's pixels stride apart, offset (u, v)
            placed = jax.lax.pad(patches[:, :, :, u, v, :], zero,
                                 ((0, 0, 0), (u, padded_h - u - span_h, stride - 1),
                                  (v, padded_w - v - span_w, stride - 1), (0, 0, 0)))
            total = placed if total is None else total + placed
    return total[:, pad:pad + in_h, pad:pad + in_w, :]


def _phase_taps(k: int, stride: int, pad: int):
    """taps[a, e, u] = 1 where input row stride * q + a receives tap u from output row q + e + e0.

    From y[i] = sum_u x[stride * i + u - pad] k[u]: x row stride * q + a meets output row i = q + e
    through tap u = a + pad - stride * e. Returns (taps, e0), e0 the lowest offset e.
    """
    offsets = [(a + pad - u) // stride for a in range(stride) for u in range(k)
               if (a + pad - u) % stride == 0]
    e0, e1 = min(offsets), max(offsets)
    taps = np.zeros((stride, e1 - e0 + 1, k), np.float32)
    for a in range(stride):
        for u in range(k):
            if (a + pad - u) % stride == 0:
                taps[a, (a + pad - u) // stride - e0, u] = 1.0
    return taps, e0


def input_grad_phases(dy_BxHoxWoxO, kernel, stride: int, pad: int, in_h: int, in_w: int):
    """d(conv)/dx of a strided conv as a stride-1 conv of dy to stride^2 x C phases + depth-to-space.

    Input pixel (stride * q + a, stride * r + b) only receives the taps congruent to (a, b), from
    output pixels near (q, r): phase (a, b) is a small stride-1 correlation of dy with those taps
    (the decoder's fast upsampling conv, transposed). No multiplications by inserted zeros.
    """
    taps, e0 = _phase_taps(kernel.shape[0], stride, pad)
    span = taps.shape[1]
    t = jnp.asarray(taps, kernel.dtype)
    c_in = kernel.shape[2]
    # w[e, f, o, (a, b, c)] = kernel[a + pad - stride (e + e0), b + pad - stride (f + e0), c, o]
    w = jnp.einsum("aeu,bfv,uvco->efoabc", t, t, kernel, precision=jax.lax.Precision.HIGHEST)
    w = w.reshape(span, span, kernel.shape[3], stride * stride * c_in)
    out_h, out_w = dy_BxHoxWoxO.shape[1:3]
    rows, cols = -(-in_h // stride), -(-in_w // stride)  # low-res rows q of every phase
    # output rows q + e for q in [0, rows), e in [e0, e0 + span): pad (or crop) dy to that range
    pads = ((0, 0, 0), (-e0, rows - 1 + e0 + span - 1 - (out_h - 1), 0),
            (-e0, cols - 1 + e0 + span - 1 - (out_w - 1), 0), (0, 0, 0))
    dyp = jax.lax.pad(dy_BxHoxWoxO, jnp.zeros((), dy_BxHoxWoxO.dtype), pads)
    phases = _lax_conv(dyp, w, 1, 0)  # B rows cols (a b c)
    b = phases.shape[0]
    dx = phases.reshape(b, rows, cols, stride, stride, c_in).transpose(0, 1, 3, 2, 4, 5)
    return dx.reshape(b, rows * stride, cols * stride, c_in)[:, :in_h, :in_w, :]


def filter_grad_patches(x_BxHxWxC, dy_BxHoxWoxO, k: int, stride: int, pad: int):
    """d(conv)/dkernel as patches(x)^T @ dy, one matmul over batch and pixels."""
    out_h, out_w = dy_BxHoxWoxO.shape[1:3]
    xp = jnp.pad(x_BxHxWxC, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    taps = _tap_slices(xp, k, stride, out_h, out_w)
    patches = jnp.stack([jnp.stack(row, axis=3) for row in taps], axis=3)  # B Ho Wo K K C
    return jnp.einsum("bhwuvc,bhwo->uvco", patches, dy_BxHoxWoxO)


def uses_matmul_input_grad(out_h: int, out_w: int) -> bool:
    return out_h * out_w <= MATMUL_INPUT_GRAD_MAX_PIXELS


def uses_patches_filter_grad(k: int, c_in: int, c_out: int) -> bool:
    return k * k * c_in <= PATCHES_FILTER_GRAD_MAX_DEPTH and c_out >= PATCHES_FILTER_GRAD_MIN_OUT


def _conv2d_bwd(stride, pad, residuals, dy):
    x, kernel = residuals

    def lax_input_grad(dy):
        return jax.linear_transpose(lambda x: _lax_conv(x, kernel, stride, pad), x)(dy)[0]

    def lax_filter_grad(dy):
        return jax.linear_transpose(lambda kernel: _lax_conv(x, kernel, stride, pad), kernel)(dy)[0]

    def lax_grads(dy):
        return lax_input_grad(dy), lax_filter_grad(dy)

    def cpu_grads(dy):
        k, _, c_in, c_out = kernel.shape
        if uses_matmul_input_grad(*dy.shape[1:3]):
            dx = input_grad_matmul(dy, kernel, stride, pad, *x.shape[1:3])
        elif stride > 1:
            dx = input_grad_phases(dy, kernel, stride, pad, *x.shape[1:3])
        else:
            dx = lax_input_grad(dy)
        if uses_patches_filter_grad(k, c_in, c_out):
            dkernel = filter_grad_patches(x, dy, k, stride, pad)
        else:
            dkernel = lax_filter_grad(dy)
        return dx.astype(x.dtype), dkernel.astype(kernel.dtype)

    return jax.lax.platform_dependent(dy, cpu=cpu_grads, default=lax_grads)


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)
