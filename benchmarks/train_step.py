"""Images per second of one full autoencoder training step (forward, ELBO, backward, AdamW).

Times cvmljax.training.train's own jitted step (augmentation off by default, as the PyTorch reference
has none; --augment [--augment-preset real] to include it) for each architecture, prints a table with the FLOPs per
image and the fraction of the device's peak, and, when TORCH_REFERENCE_PYTHON names a Python
with torch, runs ../shared/bench/torch_reference.py on the same configurations right after
and prints `ratio_vs_torch ARCH SIZE BATCH X` (JAX images/s over PyTorch images/s).

FLOPs are counted from the step's jaxpr: 2 x the multiply-adds of every convolution and
matrix product (forward and backward; the zero taps of input-dilated convs, i.e. the input
gradients of strided convs, not counted), elementwise work left out. "model" FLOPs are those of
the nominal function: the plain decoder (upsample + 5x5 conv) and lax's own gradients; "exec"
FLOPs those this device executes: the fast decoder (36 instead of 100 MACs per low-res pixel)
and, on CPU, cvmljax.nn.conv's forms (their real products; the phase form of a strided conv's
input gradient does 1.44x those of a 5x5 stride-2 conv; Winograd's batched matmuls 4-6.25x
fewer than the direct conv, its transforms, elementwise, not counted).

CPU peak (unless --peak-tflops): cores x clock x FLOPs per cycle, clock from /proc/cpuinfo,
64 FLOP/cycle with AVX-512 (two 16-lane FMA units), 32 with AVX2 + FMA, 8 otherwise. An upper
bound: turbo and AVX-512 frequency licences move the real figure by +-20 %. GPU peak (unless
--peak-tflops): the datasheet's dense tensor-core figure for the compute dtype, for the GPUs in
GPU_PEAK_TFLOPS (float32 as TF32, which XLA's default precision uses for convs and matmuls on
these GPUs); others print n/a.

Examples:
    .venv/bin/python benchmarks/train_step.py --archs base --batch 32        # CPU
    .venv/bin/python benchmarks/train_step.py --demo-only --batch 64
    TORCH_REFERENCE_PYTHON=.torchref/bin/python .venv/bin/python benchmarks/train_step.py --archs base --batch 32
    python3 benchmarks/train_step.py --dtype bfloat16 --archs resnet18 --no-demo     # H100: 989 TFLOP/s peak
    bash benchmarks/device_check.sh        # all accelerator figures in one run (see that script)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import time
from pathlib import Path

import flax
import jax
import numpy as np
from flax import nnx

from cvmljax.core import atomic
from cvmljax.core import config as config_lib
from cvmljax.training import train as train_lib

REPO = Path(__file__).resolve().parents[1]
TORCH_REFERENCE = REPO.parent / "shared" / "bench" / "torch_reference.py"
TORCH_ARCH = {"base": "base", "resnet18": "18", "resnet34": "34"}  # the reference has no AAE


def _sub_jaxprs(eqn):
    # by shape, not by class: where jax keeps its Jaxpr classes has moved between releases
    for value in eqn.params.values():
        for v in value if isinstance(value, (list, tuple)) else (value,):
            if hasattr(v, "eqns"):  # a Jaxpr
                yield v
            elif hasattr(getattr(v, "jaxpr", None), "eqns"):  # a ClosedJaxpr
                yield v.jaxpr


def count_macs(jaxpr, platform: str) -> int:
    """Multiply-adds of every conv_general_dilated and dot_general in a jaxpr (recursively).

    Of a per-platform cond (jax.lax.platform_dependent, as in cvmljax.nn.conv's gradients) only the
    branch that `platform` runs is counted; "default" selects the generic branch.
    """
    total = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "conv_general_dilated":
            lhs, rhs = (v.aval for v in eqn.invars[:2])
            out = eqn.outvars[0].aval
            dn = eqn.params["dimension_numbers"]
            kernel_spatial = np.prod([rhs.shape[d] for d in dn.rhs_spec[2:]])
            in_per_group = rhs.shape[dn.rhs_spec[1]]
            # an input-dilated conv (the input gradient of a strided conv) multiplies zeros
            # in all but 1 / prod(lhs_dilation) of its taps: count the real products only
            dilation = int(np.prod(eqn.params.get("lhs_dilation") or (1,)))
            total += int(np.prod(out.shape)) * int(kernel_spatial) * int(in_per_group) // dilation
        elif name == "dot_general":
            lhs, rhs = (v.aval for v in eqn.invars[:2])
            (lc, _), (lb, _) = eqn.params["dimension_numbers"]
            out = eqn.outvars[0].aval
            contracted = np.prod([lhs.shape[d] for d in lc]) if lc else 1
            total += int(np.prod(out.shape)) * int(contracted)
        elif name == "cond":
            branches = [b.jaxpr for b in eqn.params["branches"]]
            platforms = eqn.params.get("branches_platforms")
            if platforms:  # one branch per platform, None the default
                chosen = [b for b, ps in zip(branches, platforms) if ps and platform in ps]
                branches = chosen or [b for b, ps in zip(branches, platforms) if ps is None]
            total += max(count_macs(b, platform) for b in branches)
            continue
        repeats = eqn.params["length"] if name == "scan" else 1  # a scan runs its body length times
        for sub in _sub_jaxprs(eqn):
            total += repeats * count_macs(sub, platform)
    return total


# Dense (no sparsity) tensor-core TFLOP/s from NVIDIA's datasheets; the first matching name wins.
GPU_PEAK_TFLOPS = (
    ("H100 PCIe", {"bfloat16": 756.0, "float32": 378.0}),
    ("H100", {"bfloat16": 989.4, "float32": 494.7}),  # SXM, e.g. "NVIDIA H100 80GB HBM3"
    ("H200", {"bfloat16": 989.4, "float32": 494.7}),
    ("A100", {"bfloat16": 312.0, "float32": 156.0}),
)


def gpu_peak_tflops(device_kind: str, dtype: str) -> float | None:
    """The datasheet peak of a known GPU for this compute dtype, else None."""
    for name, peaks in GPU_PEAK_TFLOPS:
        if name in device_kind:
            return peaks.get(dtype)
    return None


def device_peak_tflops(device, dtype: str) -> tuple[float | None, str]:
    """(peak TFLOP/s or None, where it came from) for the %-of-peak column."""
    if device.platform == "cpu":
        return cpu_peak_tflops(), "estimated"
    peak = gpu_peak_tflops(device.device_kind, dtype)
    return peak, "datasheet" if peak else "unknown"


def cpu_peak_tflops() -> float:
    """cores x clock x FLOP/cycle from /proc/cpuinfo (see the module docstring)."""
    text = Path("/proc/cpuinfo").read_text()
    mhz = max(float(line.split(":")[1]) for line in text.splitlines() if line.startswith("cpu MHz"))
    flags = next(line for line in text.splitlines() if line.startswith("flags")).split()
    per_cycle = 64 if "avx512f" in flags else 32 if ("avx2" in flags and "fma" in flags) else 8
    return os.cpu_count() * mhz * 1e6 * per_cycle / 1e12


def step_on_random_batch(cfg: config_lib.AEConfig):
    """(jitted step, state, batch on the devices, host batch, key, mesh, background patches or None):
    random uint8 crops and targets (and masks where the config replaces backgrounds)."""
    mesh = train_lib.make_mesh()
    graphdef, state = train_lib.init_state(cfg, mesh)
    size, batch = cfg.model.image_size, cfg.train.batch_size
    rng = np.random.default_rng(0)
    host = {k: rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8) for k in ("crops", "targets")}
    bank = None
    if cfg.train.background_prob > 0:  # the object in the middle half, a prep-sized bank of patches
        host["masks"] = np.zeros((batch, size, size), np.uint8)
        host["masks"][:, size // 4 : 3 * size // 4, size // 4 : 3 * size // 4] = 255
        bank = rng.integers(0, 256, (256, size, size, 3), dtype=np.uint8)
    step = train_lib.make_train_step(graphdef, cfg, mesh, backgrounds=bank)
    return step, state, jax.device_put(host, train_lib.batch_sharded(mesh)), host, jax.random.key(0), mesh, bank


def bench_config(cfg: config_lib.AEConfig, warmup: int, steps: int) -> dict:
    """Times cvmljax.training.train's step on random uint8 crops and targets; returns the figures."""
    step, state, data, host, key, mesh, bank = step_on_random_batch(cfg)
    batch = cfg.train.batch_size

    def macs_per_image(model_cfg, platform):
        c = dataclasses.replace(cfg, model=model_cfg)
        g, s = nnx.eval_shape(lambda: train_lib.init_state(c))  # shapes only, nothing allocated
        fn = train_lib.make_train_step(g, c, mesh, backgrounds=bank)
        return count_macs(jax.make_jaxpr(fn)(s, host, key).jaxpr, platform) / batch

    try:
        exec_macs = macs_per_image(cfg.model, jax.devices()[0].platform)
        model_macs = macs_per_image(dataclasses.replace(cfg.model, fast_decoder=False), "default")
    except Exception as err:  # noqa: BLE001  (the timing below still counts; say why FLOPs are missing)
        print(f"FLOPs not counted for {cfg.model.arch}: {type(err).__name__}: {err}", flush=True)
        exec_macs = model_macs = float("nan")

    t0 = time.perf_counter()
    state, metrics = step(state, data, key)
    float(metrics["loss"])
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(warmup - 1 + steps):
        t0 = time.perf_counter()
        state, metrics = step(state, data, key)
        float(metrics["loss"])  # block, as the reference's loss.item()
        if i >= warmup - 1:
            times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return dict(
        images_per_s=batch / median,
        median_s=median,
        compile_s=compile_s,
        model_gflop=2 * model_macs / 1e9,
        exec_gflop=2 * exec_macs / 1e9,
    )


def torch_reference(
    python: str, arch: str, size: int, width: float, batch: int, warmup: int, steps: int
) -> dict | None:
    """Runs the PyTorch reference on the same configuration; None where it has no such net."""
    if arch not in TORCH_ARCH:
        return None
    cmd = [
        python,
        str(TORCH_REFERENCE),
        "--arch",
        TORCH_ARCH[arch],
        "--size",
        str(size),
        "--width",
        str(width),
        "--batch",
        str(batch),
        "--warmup",
        str(warmup),
        "--steps",
        str(steps),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--archs",
        default="base,resnet18,resnet34,aae",
        help="comma-separated architectures at the paper config (default: all four)",
    )
    p.add_argument("--size", type=int, default=128, help="image side in px (default 128)")
    p.add_argument("--batch", type=int, default=128, help="batch size (default 128, the paper's)")
    p.add_argument("--width", type=float, default=1.0, help="channel multiplier (default 1)")
    p.add_argument("--no-demo", dest="demo", action="store_false", help="skip the demo preset")
    p.add_argument("--demo-only", action="store_true", help="only the demo preset")
    p.add_argument("--plain-decoder", action="store_true", help="upsample + 5x5 conv, not the fast form")
    p.add_argument("--dtype", default="float32", choices=config_lib.DTYPES, help="compute dtype")
    p.add_argument("--augment", action="store_true", help="include the input augmentation in the step")
    p.add_argument(
        "--augment-preset",
        default="paper",
        choices=config_lib.AUGMENT_PRESETS,
        help="with --augment: the paper's three transforms or the real-image list (augment_real)",
    )
    p.add_argument(
        "--background-prob",
        type=float,
        default=0.0,
        help="include background replacement with this probability (cvmljax.data.background; default off)",
    )
    p.add_argument("--warmup", type=int, default=2, help="untimed steps, the first compiles (default 2)")
    p.add_argument("--steps", type=int, default=5, help="timed steps; the median is reported (default 5)")
    p.add_argument(
        "--peak-tflops",
        type=float,
        default=None,
        help="device peak for the %%-of-peak column (default: estimated on CPU, the datasheet's "
        "for known GPUs, none elsewhere)",
    )
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    a = p.parse_args(argv)

    def with_common(cfg, batch):
        model = dataclasses.replace(cfg.model, fast_decoder=not a.plain_decoder, dtype=a.dtype)
        train = dataclasses.replace(
            cfg.train,
            batch_size=batch,
            augment=a.augment,
            augment_preset=a.augment_preset,
            background_prob=a.background_prob,
            kl_weight=0.0 if model.arch == "aae" else cfg.train.kl_weight,
        )
        return dataclasses.replace(cfg, model=model, train=train)

    runs = []
    if not a.demo_only:
        for arch in [s.strip() for s in a.archs.split(",") if s.strip()]:
            cfg = config_lib.paper(arch)
            cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, image_size=a.size, width=a.width))
            runs.append((arch, with_common(cfg, a.batch)))
    if a.demo or a.demo_only:
        demo = config_lib.demo()
        runs.append(("demo", with_common(demo, a.batch if a.demo_only else demo.train.batch_size)))

    device = jax.devices()[0]
    peak, source = (a.peak_tflops, "--peak-tflops") if a.peak_tflops else device_peak_tflops(device, a.dtype)
    print(
        f"device: {device.device_kind} x{jax.device_count()} ({device.platform}), jax {jax.__version__}, "
        f"flax {flax.__version__}, dtype {a.dtype}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, "
        f"peak {peak if peak else 'n/a'} TFLOP/s ({source})",
        flush=True,
    )
    header = (
        f"{'config':<9}{'arch':<9}{'size':>5}{'width':>7}{'batch':>6}{'img/s':>9}{'step s':>8}"
        f"{'compile s':>10}{'model GF/img':>13}{'exec GF/img':>12}{'TFLOP/s':>9}{'% peak':>8}"
    )
    print(header)
    rows = []
    for name, cfg in runs:
        r = bench_config(cfg, a.warmup, a.steps)
        tflops = r["exec_gflop"] * r["images_per_s"] / 1e3
        row = dict(
            config=name,
            arch=cfg.model.arch,
            size=cfg.model.image_size,
            width=cfg.model.width,
            batch=cfg.train.batch_size,
            fast_decoder=cfg.model.fast_decoder,
            dtype=cfg.model.dtype,
            achieved_tflops=tflops,
            peak_tflops=peak,
            **r,
        )
        rows.append(row)
        pct = f"{100 * tflops / peak:7.1f}%" if peak else "    n/a"
        print(
            f"{name:<9}{row['arch']:<9}{row['size']:>5}{row['width']:>7.3g}{row['batch']:>6}"
            f"{r['images_per_s']:>9.2f}{r['median_s']:>8.3f}{r['compile_s']:>10.1f}"
            f"{r['model_gflop']:>13.2f}{r['exec_gflop']:>12.2f}{tflops:>9.3f}{pct}",
            flush=True,
        )

    torch_python = os.environ.get("TORCH_REFERENCE_PYTHON")
    if torch_python:
        for row in rows:
            ref = torch_reference(torch_python, row["arch"], row["size"], row["width"], row["batch"], a.warmup, a.steps)
            if ref is None:
                print(f"ratio_vs_torch {row['arch']} {row['size']} {row['batch']} n/a (no such net in the reference)")
                continue
            row["torch_images_per_s"] = ref["images_per_s"]
            row["ratio_vs_torch"] = row["images_per_s"] / ref["images_per_s"]
            print(
                f"torch {row['config']} {row['arch']} {row['size']} width {row['width']:g} batch {row['batch']}: "
                f"{ref['images_per_s']:.2f} img/s (torch {ref['version']}, {ref['threads']} threads, "
                f"{ref['params']} params)"
            )
            print(f"ratio_vs_torch {row['arch']} {row['size']} {row['batch']} {row['ratio_vs_torch']:.2f}", flush=True)
    if a.json:
        atomic.write_json(a.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
