"""2D convolution (NHWC, HWIO) that avoids XLA:CPU's slow convolution cases.

On CPU, conv2d computes some convolutions and gradients in another exact form; on other
platforms (cuDNN, the TPU) it is lax's convolution with lax's gradients throughout. Measured
on this project's 2-core AVX-512 machine, jaxlib 0.10.2, batch 32, ms per call, lax -> ours
(benchmarks/conv_grads.py prints the whole table):

- a kernel wider than the map (CVML-18's 5x5 convs on 4x4 maps): lax's forward takes 4,200
  ms for 512 channels; as one matmul patches(x) @ kernel, 52 ms;
- the input gradient of a conv whose output has at most 64 pixels, or of a 1x1 conv: lax
  transposes it to an input-dilated convolution (5,000 ms for a 5x5 stride-2 conv from 8x8 to
  4x4 maps, 512 channels); as the matmul dy @ kernel^T to patches, each tap's patch then
  added back in place: 55 ms;
- the input gradient of other strided convs: as a stride-1 conv of dy to stride^2 x C phases
  and depth-to-space (the fast decoder's identity, transposed), never multiplying the zeros
  that input dilation inserts; about lax's speed alone (450 against 595 ms at 64 px), but
  inside the full CVML-base step lax's form of that layer took 4 s;
- the filter gradient on maps of 16x16 and more: lax's "window as large as the map"
  convolution runs at a third of the forward's speed (1,728 ms for CVML-18's 5x5 convs at 64
  px, 128 channels, against 444 forward); as patches(x)^T @ dy accumulated over row tiles
  small enough for the cache, 749 ms (the decoder's 32 px layer: 1,343 -> 435 ms);
- the filter gradient of a 1x1 conv: one patches(x)^T @ dy matmul (249 -> 38 ms);
- 3x3 and 5x5 convs onto maps of 16x16 and more with at least 32 channels each side, in
  batches of 16 and more: forward and both gradients by Winograd F(4x4, k x k)
  (cvmljax.nn.winograd: batched matmuls with 4x / 6.25x fewer multiply-adds); a 5x5 stride-2
  conv first becomes the 3x3 stride-1 conv of its 4 input phases (space-to-depth). CVML-18's
  32 px residual conv, forward + both gradients: about 2.7 s -> 0.9 s; the fast decoder's 32 px
  3x3 layer: 1,660 -> 880 ms.

Each form sums the same products as lax's (exact in float64, tests/test_conv.py); float32
results differ by rounding only (Winograd's transforms: a few 1e-6 of the output's scale, up
to ~1e-5 for a filter gradient summed over a whole batch; tests/test_winograd.py). The rules
are static per layer shape.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cvmljax.nn import winograd

DIMENSION_NUMBERS = ("NHWC", "HWIO", "NHWC")
MATMUL_INPUT_GRAD_MAX_PIXELS = 64  # output maps of at most 8x8
SCAN_FILTER_GRAD_MIN_PIXELS = 256  # output maps of at least 16x16
PATCHES_CHUNK_FLOATS = 1 << 22  # ~16 MB of patches per scan step: cache-sized matmuls
WINOGRAD_MIN_PIXELS = 256  # output maps of at least 16x16
WINOGRAD_MIN_CHANNELS = 32
WINOGRAD_MIN_BATCH = 16
WINOGRAD_TILE = 4  # F(4x4, k x k): 6.25x (5x5) and 4x (3x3) fewer multiply-adds than direct


def _lax_conv(x, kernel, stride: int, pad: int):
    return jax.lax.conv_general_dilated(
        x, kernel, (stride, stride), ((pad, pad), (pad, pad)), dimension_numbers=DIMENSION_NUMBERS
    )


def _forward(x, kernel, stride: int, pad: int):
    k = kernel.shape[0]
    out_h, out_w = (_output_size(n, k, stride, pad) for n in x.shape[1:3])
    if uses_winograd(k, stride, x.shape[0], *kernel.shape[2:], out_h, out_w, x.dtype):
        cpu = lambda x, kernel: winograd_conv(x, kernel, stride, pad)  # noqa: E731
    elif uses_matmul_forward(k, *x.shape[1:3]):
        cpu = lambda x, kernel: forward_matmul(x, kernel, stride, pad)  # noqa: E731
    else:
        return _lax_conv(x, kernel, stride, pad)
    return jax.lax.platform_dependent(x, kernel, cpu=cpu, default=lambda x, kernel: _lax_conv(x, kernel, stride, pad))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x_BxHxWxC: jax.Array, kernel_KxKxCxO: jax.Array, stride: int, pad: int) -> jax.Array:
    """Cross-correlation with a square kernel, equal stride and padding pad on every side.

    The values of lax.conv_general_dilated(x, kernel, (stride, stride), ((pad, pad),) * 2,
    ("NHWC", "HWIO", "NHWC")), up to float rounding where the CPU uses a matmul form.
    """
    return _forward(x_BxHxWxC, kernel_KxKxCxO, stride, pad)


def _conv2d_fwd(x, kernel, stride, pad):
    return _forward(x, kernel, stride, pad), (x, kernel)


def _tap_slices(xp, k: int, stride: int, out_h: int, out_w: int):
    """xp's pixels that tap (u, v) of the kernel meets, for every output pixel: [u][v] -> BxHoxWoxC."""
    return [
        [
            xp[:, u : u + stride * (out_h - 1) + 1 : stride, v : v + stride * (out_w - 1) + 1 : stride, :]
            for v in range(k)
        ]
        for u in range(k)
    ]


def _output_size(size: int, k: int, stride: int, pad: int) -> int:
    return (size + 2 * pad - k) // stride + 1


def depth_to_space(x_BxHxWxSSC, stride: int):
    """B x H x W x (a, b, c) phases -> B x stride H x stride W x C: pixel (stride i + a, stride j + b)."""
    b, h, w, ssc = x_BxHxWxSSC.shape
    c = ssc // (stride * stride)
    x = x_BxHxWxSSC.reshape(b, h, w, stride, stride, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h * stride, w * stride, c)


def space_to_depth(x_BxHxWxC, stride: int):
    """The inverse of depth_to_space (H and W multiples of stride)."""
    b, h, w, c = x_BxHxWxC.shape
    x = x_BxHxWxC.reshape(b, h // stride, stride, w // stride, stride, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h // stride, w // stride, stride * stride * c)


def _patches(x_BxHxWxC, k: int, stride: int, pad: int):
    """B x Ho x Wo x K x K x C: the input pixels under each output pixel's kernel window."""
    out_h, out_w = (_output_size(n, k, stride, pad) for n in x_BxHxWxC.shape[1:3])
    xp = jnp.pad(x_BxHxWxC, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    taps = _tap_slices(xp, k, stride, out_h, out_w)
    return jnp.stack([jnp.stack(row, axis=3) for row in taps], axis=3)


def forward_matmul(x_BxHxWxC, kernel, stride: int, pad: int):
    """The convolution as patches(x) @ kernel, one matmul."""
    return jnp.einsum("bhwuvc,uvco->bhwo", _patches(x_BxHxWxC, kernel.shape[0], stride, pad), kernel)


def input_grad_matmul(dy_BxHoxWoxO, kernel, stride: int, pad: int, in_h: int, in_w: int):
    """d(conv)/dx as dy @ kernel^T to per-pixel patches, each tap then added back in place.

    Tap (u, v) = (stride e + a, stride f + b) of output pixel (q, r) lands on padded input pixel
    (stride (q + e) + a, stride (r + f) + b): in phase (a, b) of the input, shifted by (e, f).
    Each phase sums its taps' shifted patches; one depth-to-space interleaves the phases (no
    interior padding: fewer, denser ops than placing every tap on the full grid).
    """
    k = kernel.shape[0]
    b, out_h, out_w, _ = dy_BxHoxWoxO.shape
    c = kernel.shape[2]
    patches = jnp.einsum("bhwo,uvco->bhwuvc", dy_BxHoxWoxO, kernel)
    rows, cols = -(-(in_h + 2 * pad) // stride), -(-(in_w + 2 * pad) // stride)
    zero = jnp.zeros((), patches.dtype)
    phases = []
    for a in range(stride):
        for b_ in range(stride):
            total = None
            for e in range(-(-(k - a) // stride)):
                for f in range(-(-(k - b_) // stride)):
                    shifted = jax.lax.pad(
                        patches[:, :, :, a + stride * e, b_ + stride * f, :],
                        zero,
                        ((0, 0, 0), (e, rows - out_h - e, 0), (f, cols - out_w - f, 0), (0, 0, 0)),
                    )
                    total = shifted if total is None else total + shifted
            phases.append(total if total is not None else jnp.zeros((b, rows, cols, c), patches.dtype))
    dxp = depth_to_space(jnp.concatenate(phases, axis=3), stride)
    return dxp[:, pad : pad + in_h, pad : pad + in_w, :]


def _phase_taps(k: int, stride: int, pad: int):
    """taps[a, e, u] = 1 where input row stride * q + a receives tap u from output row q + e + e0.

    From y[i] = sum_u x[stride * i + u - pad] k[u]: x row stride * q + a meets output row i = q + e
    through tap u = a + pad - stride * e. Returns (taps, e0), e0 the lowest offset e.
    """
    offsets = [(a + pad - u) // stride for a in range(stride) for u in range(k) if (a + pad - u) % stride == 0]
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
    pads = (
        (0, 0, 0),
        (-e0, rows - 1 + e0 + span - 1 - (out_h - 1), 0),
        (-e0, cols - 1 + e0 + span - 1 - (out_w - 1), 0),
        (0, 0, 0),
    )
    dyp = jax.lax.pad(dy_BxHoxWoxO, jnp.zeros((), dy_BxHoxWoxO.dtype), pads)
    phases = _lax_conv(dyp, w, 1, 0)  # B rows cols (a b c)
    return depth_to_space(phases, stride)[:, :in_h, :in_w, :]


def filter_grad_patches(x_BxHxWxC, dy_BxHoxWoxO, k: int, stride: int, pad: int):
    """d(conv)/dkernel as patches(x)^T @ dy, one matmul over batch and pixels."""
    return jnp.einsum("bhwuvc,bhwo->uvco", _patches(x_BxHxWxC, k, stride, pad), dy_BxHoxWoxO)


def filter_grad_scan(x_BxHxWxC, dy_BxHoxWoxO, k: int, stride: int, pad: int):
    """d(conv)/dkernel as patches(x)^T @ dy, accumulated over row tiles of one image at a time.

    The whole patches matrix (K*K x the input) would not fit any cache; a tile of T output rows
    (as many as fit PATCHES_CHUNK_FLOATS) makes each scan step a cache-sized matmul.
    """
    b, _, w, c = x_BxHxWxC.shape
    out_h, out_w, c_out = dy_BxHoxWoxO.shape[1:]
    per_row = out_w * k * k * c
    rows = max([t for t in range(1, out_h + 1) if out_h % t == 0 and t * per_row <= PATCHES_CHUNK_FLOATS] or [1])
    tiles = out_h // rows
    span = stride * (rows - 1) + k  # padded input rows under one tile of output rows
    xp = jnp.pad(x_BxHxWxC, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    x_tiles = jnp.stack([xp[:, stride * rows * t : stride * rows * t + span] for t in range(tiles)], 1)
    x_tiles = x_tiles.reshape(b * tiles, 1, span, w + 2 * pad, c)
    dy_tiles = dy_BxHoxWoxO.reshape(b * tiles, 1, rows, out_w, c_out)

    def add_tile(total, tile):
        x_tile, dy_tile = tile  # the tile is already padded
        return total + jnp.einsum("bhwuvc,bhwo->uvco", _patches(x_tile, k, stride, 0), dy_tile), None

    zero = jnp.zeros((k, k, c, c_out), jnp.promote_types(x_BxHxWxC.dtype, jnp.float32))
    total, _ = jax.lax.scan(add_tile, zero, (x_tiles, dy_tiles))
    return total


def _space_to_depth(x_BxHxWxC, k: int, stride: int, pad: int):
    """x padded and cut into stride x stride phases: Z[j, l, (a, b, c)] = xp[stride j + a, stride l + b, c].

    A stride-s k x k conv of x is the stride-1 ceil(k/s)-square valid conv of Z with the kernel
    _phase_kernel rearranges; Z has as many rows as that conv needs.
    """
    _, h, w, _ = x_BxHxWxC.shape
    span = -(-k // stride)
    out_h, out_w = (_output_size(n, k, stride, pad) for n in (h, w))
    rows, cols = out_h + span - 1, out_w + span - 1
    xp = jax.lax.pad(
        x_BxHxWxC,
        jnp.zeros((), x_BxHxWxC.dtype),
        ((0, 0, 0), (pad, stride * rows - h - pad, 0), (pad, stride * cols - w - pad, 0), (0, 0, 0)),
    )
    return space_to_depth(xp, stride)


def _depth_to_space_grad(dz, x_shape, k: int, stride: int, pad: int):
    """The transpose of _space_to_depth: dZ back to d/dx."""
    _, h, w, _ = x_shape
    rows, cols = dz.shape[1:3]
    dxp = depth_to_space(dz, stride)
    return jax.lax.pad(
        dxp,
        jnp.zeros((), dz.dtype),
        ((0, 0, 0), (-pad, h + pad - stride * rows, 0), (-pad, w + pad - stride * cols, 0), (0, 0, 0)),
    )


def _phase_kernel(kernel_KxKxCxO, stride: int):
    """K2[e, f, (a, b, c), o] = kernel[stride e + a, stride f + b, c, o], zero beyond the kernel."""
    k, _, c, o = kernel_KxKxCxO.shape
    span = -(-k // stride)
    kp = jnp.pad(kernel_KxKxCxO, ((0, stride * span - k), (0, stride * span - k), (0, 0), (0, 0)))
    k2 = kp.reshape(span, stride, span, stride, c, o).transpose(0, 2, 1, 3, 4, 5)
    return k2.reshape(span, span, stride * stride * c, o)


def _phase_kernel_grad(dk2, k: int, stride: int):
    """The transpose of _phase_kernel."""
    span, _, _, o = dk2.shape
    c = dk2.shape[2] // (stride * stride)
    dkp = dk2.reshape(span, span, stride, stride, c, o).transpose(0, 2, 1, 3, 4, 5)
    return dkp.reshape(span * stride, span * stride, c, o)[:k, :k]


def winograd_conv(x, kernel, stride: int, pad: int):
    """conv2d by Winograd F(4, .); a strided conv as the stride-1 conv of its phases."""
    if stride == 1:
        return winograd.conv(x, kernel, pad, WINOGRAD_TILE)
    k = kernel.shape[0]
    return winograd.conv(_space_to_depth(x, k, stride, pad), _phase_kernel(kernel, stride), 0, WINOGRAD_TILE)


def winograd_conv_grads(x, kernel, dy, stride: int, pad: int):
    """(d/dx, d/dkernel) of winograd_conv."""
    if stride == 1:
        return winograd.conv_grads(x, kernel, dy, pad, WINOGRAD_TILE)
    k = kernel.shape[0]
    dz, dk2 = winograd.conv_grads(
        _space_to_depth(x, k, stride, pad), _phase_kernel(kernel, stride), dy, 0, WINOGRAD_TILE
    )
    return _depth_to_space_grad(dz, x.shape, k, stride, pad), _phase_kernel_grad(dk2, k, stride)


def has_winograd_form(k: int, stride: int) -> bool:
    """winograd_conv exists for this layer: 3x3 or 5x5 stride 1, or 5x5 stride 2 (3x3 on phases)."""
    return stride <= 2 and -(-k // stride) in (3, 5)


def uses_winograd(k: int, stride: int, batch: int, c_in: int, c_out: int, out_h: int, out_w: int, dtype) -> bool:
    """3x3 and 5x5 convs (stride 1, or 5x5 stride 2 as 3x3 on phases) onto maps of 16x16 and more.

    With fewer than WINOGRAD_MIN_CHANNELS channels in (phases counted) or out, or batches below
    WINOGRAD_MIN_BATCH (the predictor's single crop: 4-10x slower there), the transforms cost
    more than the matmuls save. float32 or float64 only: the transforms would cost bfloat16 its
    few bits.
    """
    if not isinstance(batch, (int, np.integer)):  # a symbolic batch (jax.export): any size
        return False
    return (
        has_winograd_form(k, stride)
        and out_h * out_w >= WINOGRAD_MIN_PIXELS
        and batch >= WINOGRAD_MIN_BATCH
        and min(stride * stride * c_in, c_out) >= WINOGRAD_MIN_CHANNELS
        and jnp.dtype(dtype) in (jnp.float32, jnp.float64)
    )


def uses_matmul_forward(k: int, in_h: int, in_w: int) -> bool:
    """A kernel wider than the map (a 5x5 conv on 4x4): XLA:CPU's slowest convolution."""
    return k > min(in_h, in_w)


def input_grad_form(k: int, stride: int, out_h: int, out_w: int) -> str:
    """ "matmul" (outputs of at most 8x8, 1x1 kernels), "phases" (other strided convs) or "lax"."""
    if k == 1 or out_h * out_w <= MATMUL_INPUT_GRAD_MAX_PIXELS:
        return "matmul"
    return "phases" if stride > 1 else "lax"


def filter_grad_form(k: int, out_h: int, out_w: int) -> str:
    """ "patches" (1x1 kernels: no K*K blow-up), "scan" (maps of 16x16 and more) or "lax"."""
    if k == 1:
        return "patches"
    return "scan" if out_h * out_w >= SCAN_FILTER_GRAD_MIN_PIXELS else "lax"


def _conv2d_bwd(stride, pad, residuals, dy):
    x, kernel = residuals

    def lax_input_grad(dy):
        return jax.linear_transpose(lambda x: _lax_conv(x, kernel, stride, pad), x)(dy)[0]

    def lax_filter_grad(dy):
        return jax.linear_transpose(lambda kernel: _lax_conv(x, kernel, stride, pad), kernel)(dy)[0]

    def lax_grads(dy):
        return lax_input_grad(dy), lax_filter_grad(dy)

    def cpu_grads(dy):
        k = kernel.shape[0]
        if uses_winograd(k, stride, x.shape[0], *kernel.shape[2:], *dy.shape[1:3], x.dtype):
            return winograd_conv_grads(x, kernel, dy, stride, pad)
        form = input_grad_form(k, stride, *dy.shape[1:3])
        if form == "matmul":
            dx = input_grad_matmul(dy, kernel, stride, pad, *x.shape[1:3])
        elif form == "phases":
            dx = input_grad_phases(dy, kernel, stride, pad, *x.shape[1:3])
        else:
            dx = lax_input_grad(dy)
        form = filter_grad_form(k, *dy.shape[1:3])
        if form == "patches":
            dkernel = filter_grad_patches(x, dy, k, stride, pad)
        elif form == "scan":
            dkernel = filter_grad_scan(x, dy, k, stride, pad)
        else:
            dkernel = lax_filter_grad(dy)
        return dx.astype(x.dtype), dkernel.astype(kernel.dtype)

    return jax.lax.platform_dependent(dy, cpu=cpu_grads, default=lax_grads)


conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)
