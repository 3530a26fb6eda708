"""Per-layer convolution gradients: lax's own against cvmljax.nn.conv's CPU forms.

For every distinct convolution of an architecture at the paper's 128 px (as the step runs it:
the fast decoder's 3x3 phase convs), times the forward, the input gradient and the filter
gradient with lax's own forms, and the alternatives cvmljax.nn.conv can use (the matmul
forward, the matmul and phase input gradients, the scanned and one-matmul patches filter
gradients, Winograd's forward and joint gradients), and marks the form conv2d picks
on CPU. This is the table behind cvmljax.nn.conv's rules; run it to re-check them on a new CPU or
jaxlib. Each figure is the median of --repeats calls of one jitted function.

    .venv/bin/python benchmarks/conv_grads.py --arch base --batch 32
    .venv/bin/python benchmarks/conv_grads.py --arch resnet18 --batch 32 --repeats 2
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax

from cvmljax.nn import conv
from cvmljax.nn.models import DECODER_WIDTHS, ENCODER_WIDTHS


def layers(arch: str, size: int) -> list[tuple[str, int, int, int, int, int]]:
    """(name, input side, C_in, C_out, kernel, stride) of each distinct conv of arch."""
    out = []
    dec = [ENCODER_WIDTHS[-1], *DECODER_WIDTHS]
    if arch == "base":
        cins = [3, *ENCODER_WIDTHS[:-1]]
        out += [(f"enc{i + 1}", size >> i, ci, co, 5, 2) for i, (ci, co) in enumerate(zip(cins, ENCODER_WIDTHS))]
    else:
        out.append(("stem", size, 3, ENCODER_WIDTHS[0], 7, 2))
        side, cin = size // 2, ENCODER_WIDTHS[0]
        for stage, c in enumerate(ENCODER_WIDTHS):
            if stage:
                out += [(f"s{stage + 1}down", side, cin, c, 5, 2), (f"s{stage + 1}short", side, cin, c, 1, 2)]
                side //= 2
            out.append((f"s{stage + 1}conv", side, c, c, 5, 1))
            cin = c
    side = size // 32
    for i, (ci, co) in enumerate(zip(dec, [*DECODER_WIDTHS, 3])):
        out.append((f"dec{i + 1}", side << i, ci, 4 * co, 3, 1))  # fast form: 3x3 to 4 phases
    return out


def median_ms(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", default="base", choices=["base", "resnet18"])
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args(argv)
    print(
        f"device: {jax.devices()[0].device_kind} ({jax.devices()[0].platform}), jax {jax.__version__}, "
        f"batch {a.batch}; ms per call, * = conv2d's form on CPU"
    )
    print(
        f"{'layer':<11}{'in':>5}{'C_in':>6}{'C_out':>6}{'k':>3}{'s':>3}{'fwd lax':>9}{'fwd mm':>8}{'fwd wino':>10}"
        f"{'dx lax':>9}{'dx mm':>9}{'dx phase':>10}{'dk lax':>9}{'dk scan':>9}{'dk patch':>10}{'dx+dk wino':>12}"
    )
    total = {"lax": 0.0, "conv2d": 0.0}
    for name, side, c_in, c_out, k, s in layers(a.arch, a.size):
        keys = jax.random.split(jax.random.key(0), 3)
        x = jax.random.normal(keys[0], (a.batch, side, side, c_in))
        kernel = jax.random.normal(keys[1], (k, k, c_in, c_out)) * 0.01
        pad = k // 2
        fwd = jax.jit(lambda x, kk: conv._lax_conv(x, kk, s, pad))
        # arrays as arguments, not closed over: XLA would constant-fold them at compile time
        lax_dx = jax.jit(lambda d, x, kk: jax.vjp(lambda x: conv._lax_conv(x, kk, s, pad), x)[1](d)[0])
        lax_dk = jax.jit(lambda d, x, kk: jax.vjp(lambda kk: conv._lax_conv(x, kk, s, pad), kk)[1](d)[0])
        dy = jax.random.normal(keys[2], jax.eval_shape(fwd, x, kernel).shape)
        out_h, out_w = dy.shape[1:3]
        t = {
            "fwd lax": median_ms(fwd, x, kernel, repeats=a.repeats),
            # the matmul forward's patches are K*K x the input: timed on small maps only
            "fwd mm": (
                median_ms(jax.jit(lambda x, kk: conv.forward_matmul(x, kk, s, pad)), x, kernel, repeats=a.repeats)
                if side <= 8
                else float("nan")
            ),
            "dx lax": median_ms(lax_dx, dy, x, kernel, repeats=a.repeats),
            "dx mm": median_ms(
                jax.jit(lambda d, kk: conv.input_grad_matmul(d, kk, s, pad, side, side)), dy, kernel, repeats=a.repeats
            ),
            "dk lax": median_ms(lax_dk, dy, x, kernel, repeats=a.repeats),
            "dk scan": median_ms(
                jax.jit(lambda x, d: conv.filter_grad_scan(x, d, k, s, pad)), x, dy, repeats=a.repeats
            ),
            # the one-matmul patches are K*K x the input: timed where that stays small
            "dk patch": (
                median_ms(jax.jit(lambda x, d: conv.filter_grad_patches(x, d, k, s, pad)), x, dy, repeats=a.repeats)
                if k == 1 or side <= 32
                else float("nan")
            ),
        }
        t["dx phase"] = (
            median_ms(
                jax.jit(lambda d, kk: conv.input_grad_phases(d, kk, s, pad, side, side)), dy, kernel, repeats=a.repeats
            )
            if s > 1
            else float("nan")
        )
        # Winograd: timed where its form exists (3x3 / 5x5, stride 1 or 2), dx and dk in one call
        has_wino = conv.has_winograd_form(k, s) and out_h >= 4
        t["fwd wino"] = (
            median_ms(jax.jit(lambda x, kk: conv.winograd_conv(x, kk, s, pad)), x, kernel, repeats=a.repeats)
            if has_wino
            else float("nan")
        )
        t["dx+dk wino"] = (
            median_ms(
                jax.jit(lambda x, kk, d: conv.winograd_conv_grads(x, kk, d, s, pad)), x, kernel, dy, repeats=a.repeats
            )
            if has_wino
            else float("nan")
        )
        if conv.uses_winograd(k, s, a.batch, c_in, c_out, out_h, out_w, x.dtype):
            picks = ("fwd wino", "dx+dk wino")
        else:
            picks = (
                "fwd mm" if conv.uses_matmul_forward(k, side, side) else "fwd lax",
                {"matmul": "dx mm", "phases": "dx phase", "lax": "dx lax"}[conv.input_grad_form(k, s, out_h, out_w)],
                {"patches": "dk patch", "scan": "dk scan", "lax": "dk lax"}[conv.filter_grad_form(k, out_h, out_w)],
            )
        cells = "".join(
            f"{t[c]:>{w - 1}.0f}{'*' if c in picks else ' '}"
            for c, w in (
                ("fwd lax", 9),
                ("fwd mm", 8),
                ("fwd wino", 10),
                ("dx lax", 9),
                ("dx mm", 9),
                ("dx phase", 10),
                ("dk lax", 9),
                ("dk scan", 9),
                ("dk patch", 10),
                ("dx+dk wino", 12),
            )
        )
        print(f"{name:<11}{side:>5}{c_in:>6}{c_out:>6}{k:>3}{s:>3}{cells}", flush=True)
        total["lax"] += t["fwd lax"] + t["dx lax"] + t["dk lax"]
        total["conv2d"] += sum(t[c] for c in picks)
    print(f"sum over layers (each once): lax {total['lax']:.0f} ms, conv2d {total['conv2d']:.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
