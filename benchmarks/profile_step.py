"""Where one autoencoder training step spends its time: the HLO ops of the compiled step, by time.

Traces cvmljax.training.train's jitted step with jax.profiler (one step after two warm-up steps), reads
the perfetto trace's op events, and prints the time per kind (the jax primitive an op came
from: conv_general_dilated, dot_general, expm1, ...) and the ops with the most time, each with
its output shape and the source path XLA kept in its metadata. On this 2-core CPU two ops can
run at once, so the summed op time may exceed the step's wall time. Used to find the slow
convolution cases cvmljax.nn.conv handles; run it again after a jaxlib upgrade.

    .venv/bin/python benchmarks/profile_step.py --arch resnet18 --batch 32 --top 25
    .venv/bin/python benchmarks/profile_step.py --demo
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import gzip
import json
import re
import tempfile
import time
from pathlib import Path

import jax
import train_step  # benchmarks/train_step.py, beside this script

from cvmljax.core import config as config_lib

_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?(%?[\w.\-]+) = (\S+) (\w[\w\-]*)\(")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def hlo_index(hlo_text: str) -> dict[str, tuple[str, str, str]]:
    """Instruction name -> (opcode, output shape, op_name metadata) from compiled HLO text."""
    index = {}
    for line in hlo_text.splitlines():
        m = _INSTRUCTION.match(line)
        if m:
            name, shape, opcode = m.groups()
            op = _OP_NAME.search(line)
            index[name.lstrip("%")] = (opcode, shape, op.group(1) if op else "")
    return index


def op_kind(opcode: str, source: str) -> str:
    """The jax primitive an op came from (XLA:CPU wraps convolutions and dots in fusions).

    Ops without a jax call path (parameter copies named after the parameter) keep their opcode.
    """
    return source.rsplit("/", 1)[-1] if "/" in source else opcode


def op_events(trace_dir: Path) -> list[tuple[str, float]]:
    """(name, duration in ms) of every complete event in the trace's perfetto JSON."""
    path = next(trace_dir.rglob("*.json.gz"))
    with gzip.open(path, "rt") as f:
        events = json.load(f)["traceEvents"]
    return [(e["name"], e["dur"] / 1e3) for e in events if e.get("ph") == "X" and "dur" in e]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", default="resnet18", choices=["base", "resnet18", "resnet34", "aae"])
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--demo", action="store_true", help="the demo preset instead of a paper net")
    p.add_argument("--dtype", default="float32", choices=config_lib.DTYPES, help="compute dtype")
    p.add_argument("--top", type=int, default=25, help="ops to list (default 25)")
    a = p.parse_args(argv)

    cfg = config_lib.demo() if a.demo else config_lib.paper(a.arch)
    if not a.demo:
        cfg = dataclasses.replace(
            cfg,
            model=dataclasses.replace(cfg.model, image_size=a.size),
            train=dataclasses.replace(cfg.train, batch_size=a.batch),
        )
    cfg = dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, dtype=a.dtype), train=dataclasses.replace(cfg.train, augment=False)
    )  # as train_step.py
    step, state, data, _, key, _, _ = train_step.step_on_random_batch(cfg)
    size, batch = cfg.model.image_size, cfg.train.batch_size
    compiled = step.lower(state, data, key).compile()
    index = hlo_index(compiled.as_text())

    step = compiled
    for _ in range(2):  # warm-up steps
        state, metrics = step(state, data, key)
        float(metrics["loss"])
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            t0 = time.perf_counter()
            state, metrics = step(state, data, key)
            float(metrics["loss"])
            wall = time.perf_counter() - t0
        events = op_events(Path(tmp))

    per_op = collections.defaultdict(float)
    for name, ms in events:
        if name in index:
            per_op[name] += ms
    per_kind = collections.defaultdict(float)
    for name, ms in per_op.items():
        opcode, _, source = index[name]
        per_kind[op_kind(opcode, source)] += ms
    total = sum(per_op.values())
    label = "demo preset" if a.demo else f"{a.arch} {size} px"
    print(f"{label}, batch {batch}: step {1e3 * wall:.0f} ms wall, {total:.0f} ms summed over {len(per_op)} ops")
    print(
        "by kind:",
        ", ".join(
            f"{k} {ms:.0f} ms ({100 * ms / total:.0f} %)" for k, ms in sorted(per_kind.items(), key=lambda kv: -kv[1])
        ),
    )
    print(f"{'ms':>8} {'%':>5}  {'op':<28} {'shape':<34} source")
    for name, ms in sorted(per_op.items(), key=lambda kv: -kv[1])[: a.top]:
        opcode, shape, source = index[name]
        print(f"{ms:8.1f} {100 * ms / total:5.1f}  {name[:28]:<28} {shape[:34]:<34} {source[-80:]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
