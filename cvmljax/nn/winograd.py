"""Winograd convolution F(m x m, r x r): stride-1 convolutions and both their gradients.

A stride-1 r x r convolution computes each m x m tile of outputs from an n x n input window
(n = m + r - 1) as Y = A^T [(G g G^T) * (B^T d B)] A, summed over input channels: per tile
position (u, v) of the n x n "Winograd domain" the channel sum is one matrix product, so the
whole convolution is n^2 batched matmuls of (tiles x C_in) @ (C_in x C_out), r^2 m^2 / n^2
times fewer multiply-adds than the direct form (F(4x4, 5x5): 6.25x; F(4x4, 3x3): 4x). Both
gradients are the same three steps transposed: dx from dM @ U^T, the kernel gradient from
V^T @ dM with dM = A dY A^T, so the backward runs in the Winograd domain too.

A, B, G are the Toom-Cook matrices for the interpolation points POINTS, solved exactly in
rationals: in float64 every form equals lax's convolution to rounding (tests/test_winograd.py);
in float32 the error is a few 1e-6 of the output's scale (up to ~1e-5 of a filter gradient's,
a sum over the whole batch). The work runs over chunks of the batch (lax.map / scan) so that the Winograd-domain
arrays, n^2 / m^2 times the input, stay small and reuse one buffer.
"""

from __future__ import annotations

import functools
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np

# interpolation points for up to n - 1 = 7 (the last point is infinity); small magnitudes keep
# float32 rounding low
POINTS = (0, 1, -1, 2, Fraction(-1, 2), -2, Fraction(1, 2))
CHUNK_FLOATS = 1 << 23  # Winograd-domain floats per chunk of the batch (32 MB)


def _solve(rows: list[list[Fraction]], rhs: list[Fraction]) -> list[Fraction]:
    """One exact solution of a consistent linear system (Gauss-Jordan in rationals)."""
    a = [row[:] + [b] for row, b in zip(rows, rhs)]
    n_cols, pivots, r = len(rows[0]), [], 0
    for c in range(n_cols):
        p = next((i for i in range(r, len(a)) if a[i][c] != 0), None)
        if p is None:
            continue
        a[r], a[p] = a[p], a[r]
        a[r] = [v / a[r][c] for v in a[r]]
        for i in range(len(a)):
            if i != r and a[i][c] != 0:
                f = a[i][c]
                a[i] = [u - f * v for u, v in zip(a[i], a[r])]
        pivots.append(c)
        r += 1
    if any(v != 0 for row in a[r:] for v in row):
        raise ValueError("Toom-Cook system has no solution")
    x = [Fraction(0)] * n_cols
    for i, c in enumerate(pivots):
        x[c] = a[i][n_cols]
    return x


@functools.cache
def matrices(m: int, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A^T: m x n, G: n x r, B^T: n x n) of F(m, r), exact rationals as float64."""
    n = m + r - 1
    if n - 1 > len(POINTS):
        raise ValueError(f"F({m}, {r}) needs {n - 1} points, POINTS has {len(POINTS)}")
    points = [Fraction(p) for p in POINTS[: n - 1]]
    at = [[Fraction(0)] * n for _ in range(m)]
    g = [[Fraction(0)] * r for _ in range(n)]
    for j, p in enumerate(points):
        scale = Fraction(1)
        for q in points[:j] + points[j + 1 :]:
            scale *= p - q
        for i in range(m):
            at[i][j] = p**i
        for k in range(r):
            g[j][k] = p**k / scale
    at[m - 1][n - 1] = g[n - 1][r - 1] = Fraction(1)  # the point at infinity
    # B^T from the identity sum_j A^T[i, j] G[j, k] B^T[j, l] = [l == i + k]
    system = [[at[i][j] * g[j][k] for j in range(n)] for i in range(m) for k in range(r)]
    bt = [[Fraction(0)] * n for _ in range(n)]
    for col in range(n):
        solution = _solve(system, [Fraction(int(col == i + k)) for i in range(m) for k in range(r)])
        for j in range(n):
            bt[j][col] = solution[j]
    as_array = lambda rows: np.array([[float(v) for v in row] for row in rows])  # noqa: E731
    return as_array(at), as_array(g), as_array(bt)


def _mix(coef_UxA: np.ndarray, terms, axis: int):
    """out (with a new axis of size U at `axis`)[u] = sum_a coef[u, a] * terms[a]: one fusion."""
    out = None
    for a, term in enumerate(terms):
        column = coef_UxA[:, a]
        if not column.any():
            continue
        shape = [1] * (term.ndim + 1)
        shape[axis] = len(column)
        scaled = jnp.asarray(column, term.dtype).reshape(shape) * jnp.expand_dims(term, axis)
        out = scaled if out is None else out + scaled
    return out


def _tiles(size: int, r: int, pad: int, m: int) -> tuple[int, int]:
    """(output size, tiles) along one axis."""
    out = size + 2 * pad - r + 1
    return out, -(-out // m)


def _input_transform(x_BxHxWxC, r: int, pad: int, m: int):
    """V = B^T d B for every tile: n*n x (B * tiles) x C."""
    _, _, bt = matrices(m, r)
    n = m + r - 1
    b, h, w, c = x_BxHxWxC.shape
    (_, th), (_, tw) = _tiles(h, r, pad, m), _tiles(w, r, pad, m)
    xp = jnp.pad(x_BxHxWxC, ((0, 0), (pad, th * m + r - 1 - h - pad), (pad, tw * m + r - 1 - w - pad), (0, 0)))
    rows = _mix(bt, [xp[:, a : a + m * (th - 1) + 1 : m] for a in range(n)], 0)  # n B th Wp C
    v = _mix(bt, [rows[:, :, :, a : a + m * (tw - 1) + 1 : m] for a in range(n)], 1)  # n n B th tw C
    return v.reshape(n * n, b * th * tw, c)


def _input_transform_t(dv, x_shape, r: int, pad: int, m: int):
    """The transpose of _input_transform: Winograd-domain gradients back to the input."""
    _, _, bt = matrices(m, r)
    n = m + r - 1
    b, h, w, c = x_shape
    (_, th), (_, tw) = _tiles(h, r, pad, m), _tiles(w, r, pad, m)
    hp, wp = th * m + r - 1, tw * m + r - 1
    dv = dv.reshape(n, n, b, th, tw, c)
    zero = jnp.zeros((), dv.dtype)
    # tile column a of every tile lands on padded column m * tile + a (interior padding m - 1)
    cols = _mix(bt.T, [dv[:, v] for v in range(n)], 0)  # n(a) n(u) B th tw C
    dcols = sum(
        jax.lax.pad(cols[a], zero, ((0, 0, 0),) * 3 + ((a, wp - a - m * (tw - 1) - 1, m - 1), (0, 0, 0)))
        for a in range(n)
    )  # n(u) B th Wp C
    rows = _mix(bt.T, [dcols[u] for u in range(n)], 0)  # n(a) B th Wp C
    dxp = sum(
        jax.lax.pad(rows[a], zero, ((0, 0, 0), (a, hp - a - m * (th - 1) - 1, m - 1), (0, 0, 0), (0, 0, 0)))
        for a in range(n)
    )
    return dxp[:, pad : pad + h, pad : pad + w]


def _output_transform(mm, out_shape, m: int, r: int):
    """Y = A^T M A for every tile, tiles put in place: n*n x N x O -> B x Ho x Wo x O."""
    at, _, _ = matrices(m, r)
    n = m + r - 1
    b, ho, wo, o = out_shape
    th, tw = -(-ho // m), -(-wo // m)
    mm = mm.reshape(n, n, b, th, tw, o)
    half = _mix(at, [mm[u] for u in range(n)], 3)  # n(v) B th i tw O
    y = _mix(at, [half[v] for v in range(n)], 4)  # B th i tw j O
    return y.reshape(b, th * m, tw * m, o)[:, :ho, :wo]


def _output_transform_t(dy_BxHoxWoxO, m: int, r: int):
    """The transpose of _output_transform: dM = A dY A^T, n*n x N x O."""
    at, _, _ = matrices(m, r)
    n = m + r - 1
    b, ho, wo, o = dy_BxHoxWoxO.shape
    th, tw = -(-ho // m), -(-wo // m)
    dyp = jnp.pad(dy_BxHoxWoxO, ((0, 0), (0, th * m - ho), (0, tw * m - wo), (0, 0))).reshape(b, th, m, tw, m, o)
    half = _mix(at.T, [dyp[:, :, i] for i in range(m)], 0)  # n(u) B th tw j O
    dm = _mix(at.T, [half[:, :, :, :, j] for j in range(m)], 1)  # n n B th tw O
    return dm.reshape(n * n, b * th * tw, o)


def _kernel_transform(kernel_RxRxCxO, m: int):
    """U = G g G^T: n*n x C x O."""
    r = kernel_RxRxCxO.shape[0]
    g = jnp.asarray(matrices(m, r)[1], kernel_RxRxCxO.dtype)
    u = jnp.einsum("uk,klco,vl->uvco", g, kernel_RxRxCxO, g, precision=jax.lax.Precision.HIGHEST)
    return u.reshape(-1, *kernel_RxRxCxO.shape[2:])


def _kernel_transform_t(du, r: int, m: int):
    """The transpose of _kernel_transform: G^T dU G, r x r x C x O."""
    n = m + r - 1
    g = jnp.asarray(matrices(m, r)[1], du.dtype)
    return jnp.einsum("uk,uvco,vl->klco", g, du.reshape(n, n, *du.shape[1:]), g, precision=jax.lax.Precision.HIGHEST)


def _batched_matmul(a, b, contract):
    return jax.lax.dot_general(a, b, (contract, ((0,), (0,))))


def _chunks(x_shape, r: int, pad: int, m: int, channels: int) -> int:
    """Images per chunk: the largest divisor of the batch whose Winograd-domain array fits."""
    b, h, w, _ = x_shape
    (_, th), (_, tw) = _tiles(h, r, pad, m), _tiles(w, r, pad, m)
    per_image = (m + r - 1) ** 2 * th * tw * channels
    return max([d for d in range(1, b + 1) if b % d == 0 and d * per_image <= CHUNK_FLOATS] or [1])


def conv(x_BxHxWxC, kernel_RxRxCxO, pad: int, m: int):
    """The stride-1 cross-correlation of x with kernel (padding pad on every side), F(m, r)."""
    r = kernel_RxRxCxO.shape[0]
    b, h, w, c = x_BxHxWxC.shape
    o = kernel_RxRxCxO.shape[3]
    (ho, _), (wo, _) = _tiles(h, r, pad, m), _tiles(w, r, pad, m)
    u = _kernel_transform(kernel_RxRxCxO, m)
    per = _chunks(x_BxHxWxC.shape, r, pad, m, max(c, o))

    def chunk(x):
        mm = _batched_matmul(_input_transform(x, r, pad, m), u, ((2,), (1,)))
        return _output_transform(mm, (x.shape[0], ho, wo, o), m, r)

    y = jax.lax.map(chunk, x_BxHxWxC.reshape(b // per, per, h, w, c))
    return y.reshape(b, ho, wo, o)


def conv_grads(x_BxHxWxC, kernel_RxRxCxO, dy_BxHoxWoxO, pad: int, m: int):
    """(d/dx, d/dkernel) of conv(x, kernel, pad, m) for the output gradient dy."""
    r = kernel_RxRxCxO.shape[0]
    b, h, w, c = x_BxHxWxC.shape
    ho, wo, o = dy_BxHoxWoxO.shape[1:]
    u = _kernel_transform(kernel_RxRxCxO, m)
    per = _chunks(x_BxHxWxC.shape, r, pad, m, max(c, o))

    def chunk(du, xs):
        x, dy = xs
        dm = _output_transform_t(dy, m, r)
        dx = _input_transform_t(_batched_matmul(dm, u, ((2,), (2,))), x.shape, r, pad, m)
        du = du + _batched_matmul(_input_transform(x, r, pad, m), dm, ((1,), (1,)))
        return du, dx

    du0 = jnp.zeros(u.shape, jnp.promote_types(u.dtype, jnp.float32))
    du, dx = jax.lax.scan(
        chunk, du0, (x_BxHxWxC.reshape(b // per, per, h, w, c), dy_BxHoxWoxO.reshape(b // per, per, ho, wo, o))
    )
    return dx.reshape(b, h, w, c), _kernel_transform_t(du, r, m).astype(kernel_RxRxCxO.dtype)
