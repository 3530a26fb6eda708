"""Benchmark: pose-head training on 36,000 synthetic latents with the paper's schedule.

Measures, per head (rotation: 128 features; centre: 133 features), the compile time and the
full-batch epochs per second of the jitted training loop, runs a capped number of epochs, and,
with --full, trains to the paper's early stop. Without --full it extrapolates the time of a
full run from the measured rate, labelled as such: the paper's schedule needs at least
14 lr halvings (1e-3 -> 1e-7) of 1001 bad epochs each plus 1000 epochs at the floor, i.e.
>= 15,014 epochs, and at most 100,000.

--symmetry also measures the symmetry-aware loss against the reference loss on a synthetic
object with a 2-fold symmetry (latents see only the canonical pose; GT is either symmetric pose).

    .venv/bin/python benchmarks/heads.py                       # capped runs, 1000 epochs per head
    .venv/bin/python benchmarks/heads.py --epochs 3000 --symmetry --json out.json
    .venv/bin/python benchmarks/heads.py --full                # to early stop (long on a CPU)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import time
from pathlib import Path

import jax
import numpy as np
from scipy.spatial.transform import Rotation

from cvmljax.core import atomic, geometry
from cvmljax.pose import heads, readout

MIN_PAPER_EPOCHS = 14 * 1001 + 1000  # 14 halvings of the lr, then the stop patience


def synthetic_latents(n: int, seed: int = 0):
    """Latents as a smooth nonlinear function of the pose plus noise, boxes and centres alike."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix().astype(np.float32)
    A = rng.normal(size=(6, 128)).astype(np.float32)
    mu = np.tanh(geometry.matrix_to_rot6d(R) @ A) + 0.05 * rng.normal(size=(n, 128)).astype(np.float32)
    wh = rng.uniform(40, 160, size=(n, 2))
    xy = rng.uniform(0, 480, size=(n, 2))
    boxes = np.concatenate([xy, wh], axis=1).astype(np.float32)
    centre = (xy + wh * (0.5 + 0.2 * np.tanh(mu[:, :2]))).astype(np.float32)
    return mu.astype(np.float32), R, readout.centre_features(mu, boxes), centre


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def timed_run(train_fn, args, cfg, key, **kwargs):
    """Train once; the rate (wall and CPU seconds per epoch) is taken over the chunks after the first,
    which holds the compile."""
    marks = []
    t0 = time.perf_counter()

    def callback(epochs, best, lr):
        marks.append((time.perf_counter() - t0, _cpu_s(), epochs))

    head, hist = train_fn(*args, cfg, key, callback=callback, **kwargs)
    total = time.perf_counter() - t0
    (t_first, cpu_first, e_first), (t_last, cpu_last, e_last) = marks[0], marks[-1]
    span = e_last - e_first
    return (
        head,
        hist,
        {
            "epochs": hist["epochs"],
            "wall_s": round(total, 2),
            "first_chunk_s_incl_compile": round(t_first, 2),
            "first_chunk_epochs": e_first,
            "epochs_per_s": round(span / (t_last - t_first), 2) if span else float("nan"),
            "cpu_s_per_epoch": round((cpu_last - cpu_first) / span, 4) if span else float("nan"),
            "best_val_loss": hist["best_val_loss"],
            "best_epoch": hist["best_epoch"],
            "stopped_early": hist["stopped_early"],
            "final_lr": float(hist["lr"][-1]),
        },
    )


def symmetry_study(epochs: int, n: int = 4000):
    rng = np.random.default_rng(9)
    R = Rotation.random(n, random_state=9).as_matrix().astype(np.float32)
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix().astype(np.float32)
    canon = np.where((R[:, 0, 0] >= (R @ flip)[:, 0, 0])[:, None, None], R, R @ flip)
    mu = np.tanh(geometry.matrix_to_rot6d(canon) @ rng.normal(size=(6, 128)).astype(np.float32))
    R_gt = np.where(rng.random(n)[:, None, None] < 0.5, canon, canon @ flip).astype(np.float32)
    split = int(0.9 * n)
    out = {}
    for aware in (False, True):
        cfg = dataclasses.replace(
            heads.paper(), max_epochs=epochs, epochs_per_chunk=min(epochs, 500), symmetry_aware=aware
        )
        head, _ = heads.train_rotation_head(
            mu[:split],
            R_gt[:split],
            mu[split:],
            R_gt[split:],
            cfg,
            jax.random.key(0),
            symmetries=flip[None] if aware else None,
        )
        R_pred = heads.predict_rotation(head, mu[split:])
        gt = R_gt[split:]
        cos = lambda a, b: np.clip((np.einsum("nij,nij->n", a, b) - 1) / 2, -1, 1)  # noqa: E731
        ang = np.degrees(np.minimum(np.arccos(cos(R_pred, gt)), np.arccos(cos(R_pred, gt @ flip))))
        out["symmetry_aware" if aware else "reference_loss"] = {
            "median_sym_angle_deg": round(float(np.median(ang)), 2),
            "frac_within_15deg": round(float(np.mean(ang < 15.0)), 3),
        }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-train", type=int, default=36_000, help="training latents (the paper: ~36,000)")
    parser.add_argument("--n-val", type=int, default=4_000, help="validation latents")
    parser.add_argument("--epochs", type=int, default=1000, help="epoch cap of the capped runs")
    parser.add_argument("--full", action="store_true", help="train to the paper's early stop (<= 100,000 epochs)")
    parser.add_argument("--heads", default="rotation,centre", help="comma list of rotation, centre")
    parser.add_argument("--symmetry", action="store_true", help="also compare the symmetry-aware loss")
    parser.add_argument("--symmetry-epochs", type=int, default=2000)
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)

    mu, R, features, centre = synthetic_latents(args.n_train + args.n_val)
    tr, va = slice(0, args.n_train), slice(args.n_train, None)
    cfg = heads.paper() if args.full else dataclasses.replace(heads.paper(), max_epochs=args.epochs)
    cfg = dataclasses.replace(cfg, epochs_per_chunk=min(500, cfg.max_epochs // 4 or 1))
    result = {
        "device": str(jax.devices()[0]),
        "platform": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_avg_at_start": os.getloadavg(),
        "n_train": args.n_train,
        "n_val": args.n_val,
        "mode": "to early stop (paper schedule)" if args.full else f"capped at {cfg.max_epochs} epochs",
    }
    runs = {
        "rotation": (heads.train_rotation_head, (mu[tr], R[tr], mu[va], R[va])),
        "centre": (heads.train_centre_head, (features[tr], centre[tr], features[va], centre[va])),
    }
    for name in args.heads.split(","):
        train_fn, data = runs[name]
        _, _, stats = timed_run(train_fn, data, cfg, jax.random.key(0))
        rate = stats["epochs_per_s"]
        stats["extrapolated_min_full_run_min"] = round(MIN_PAPER_EPOCHS / rate / 60, 1)
        stats["extrapolated_100k_epochs_min"] = round(100_000 / rate / 60, 1)
        # What an otherwise idle machine would take: every CPU second of ours, spread on all cores.
        idle_s_per_epoch = stats["cpu_s_per_epoch"] / os.cpu_count()
        stats["extrapolated_min_full_run_min_idle_machine"] = round(MIN_PAPER_EPOCHS * idle_s_per_epoch / 60, 1)
        result[name] = stats
        print(name, json.dumps(stats), flush=True)
    if args.symmetry:
        result["symmetry_study"] = symmetry_study(args.symmetry_epochs)
        print("symmetry", json.dumps(result["symmetry_study"]), flush=True)
    result["load_avg_at_end"] = os.getloadavg()
    print(json.dumps(result, indent=2))
    if args.json:
        atomic.write_json(args.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
