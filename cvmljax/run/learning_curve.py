"""Accuracy against training crops per object, for one trained autoencoder.

The heads (rotation MLP, centre MLP, depth KNN, codebook) are refitted on nested random subsets
of each object's training latents (n crops for training, n / 9 more for validation, as the
autoencoder's 90/10 split) and scored on the test latents; the largest point is the run's own
heads on every crop. The autoencoder itself stays the one trained on every crop, so this curve
isolates what the read-outs need; how the latent space itself grows with data shows in runs of
different sizes (the demo, medium and bench presets).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import atomic, stages
from cvmljax.pose import readout
from cvmljax.run import ae_latents, evaluate, heads_copies, pipeline, run_layout

CURVE_JSON = "learning_curve.json"
CURVE_PNG = "learning_curve.png"
_VERSION = 1


def nested_subsets(lat: ae_latents.Latents, sizes, seed: int, obj_id: int):
    """(n, train rows, validation rows) per size below the full set: nested random subsets of
    lat's training and validation rows, n and ceil(n / 9) (at least 5) of them, seeded per object."""
    rng = np.random.default_rng([int(seed), int(obj_id), 9973])
    train = rng.permutation(np.flatnonzero(~lat.is_val))
    val = rng.permutation(np.flatnonzero(lat.is_val))
    for n in sorted({int(s) for s in sizes if 0 < int(s) < len(train)}):
        yield n, train[:n], val[: max(5, -(-n // 9))]


def heads_learning_curve(
    run_dir, obj_ids, sizes, test_splits, heads_cfg, *, train_split: str = "train_pbr", seed: int = 0, echo=None
) -> dict:
    """AP(ADD(S)) and error medians per read-out against crops per object (see the module doc).

    Writes RUN_DIR/learning_curve.json and .png; a re-run with the same inputs reads them back.
    Returns {"sizes": [...], "n_train_full": {obj: n}, "splits": {split: {"ap_adds": {readout:
    [...]}, "rotation_error_deg_median": {readout: [...]}, "translation_error_mm_median": [...]}}}.
    """
    run_dir = Path(run_dir)
    obj_ids = [int(o) for o in obj_ids]
    inputs = {
        f"{o}/{s}": stages.sha256_file(run_layout.latents_path(run_dir, o, s))
        for o in obj_ids
        for s in (train_split, *test_splits)
    }
    inputs.update(
        {f"{o}/heads": stages.sha256_file(run_layout.heads_dir(run_dir, o) / "heads_config.json") for o in obj_ids}
    )
    record = {
        "stage": "learning_curve",
        "version": _VERSION,
        "sizes": sorted(int(s) for s in sizes),
        "splits": list(test_splits),
        "seed": int(seed),
        "inputs": inputs,
    }
    out = run_dir / CURVE_JSON
    if stages.stage_is_current(out, record) and (run_dir / CURVE_PNG).is_file():
        return json.loads(out.read_text())

    poses = {}  # (n or "all", split) -> [SplitPoses per object]
    n_full = {}
    for o in obj_ids:
        lat = ae_latents.load_latents(run_dir, o, train_split)
        if lat.is_val is None:
            raise run_layout.PipelineError(f"{run_layout.latents_path(run_dir, o, train_split)}: no validation split")
        tests = {s: ae_latents.load_latents(run_dir, o, s) for s in test_splits}
        n_full[o] = int((~lat.is_val).sum())
        copies = heads_copies.load_heads_copies(run_dir, o, train_split, heads_cfg, seed)
        fits = [
            (n, readout.fit_heads(lat, tr, va, heads_cfg, obj_id=o, seed=seed, **copies).heads)
            for n, tr, va in nested_subsets(lat, sizes, seed, o)
        ]
        fits.append(("all", pipeline.load_heads(run_dir, o)))
        for n, fitted in fits:
            for s, test in tests.items():
                poses.setdefault((n, s), []).append(readout.estimate_poses(test, fitted, o, s, seed))
            if echo:
                echo(f"[learning curve] obj {o}: heads on {n_full[o] if n == 'all' else n} crops")

    points = sorted({n for n, _ in poses if n != "all"}) + ["all"]
    result = {
        "sizes": [n if n != "all" else int(np.median(list(n_full.values()))) for n in points],
        "n_train_full": {str(o): n for o, n in n_full.items()},
        "splits": {},
    }
    for s in test_splits:
        root = Path(poses[("all", s)][0].info["source_root"])
        info, pts = bop.load_eval_models(root, obj_ids)
        # A size below some objects' training count but not others' covers only the former:
        # every point of the curve averages over the objects it has.
        reports = [evaluate.linemod_report(poses[(n, s)], info, pts) for n in points]
        readouts = reports[0]["readouts"]
        result["splits"][s] = {
            "objects": [len(poses[(n, s)]) for n in points],
            "ap_adds": {r: [rep["mean"]["ap_adds"][r] for rep in reports] for r in readouts},
            "rotation_error_deg_median": {
                r: [rep["mean"]["rotation_error_deg_median"][r] for rep in reports] for r in readouts
            },
            "translation_error_mm_median": [rep["mean"]["translation_error_mm_median"] for rep in reports],
        }
    plot(run_dir / CURVE_PNG, result)
    atomic.write_json(out, result)
    stages.write_stage(out, record)
    return result


def plot(path, result: dict) -> Path:
    """AP(ADD(S)) and rotation error medians against crops per object, one line per read-out and split."""
    from cvmljax.viz import plots

    plt = plots.plt
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    x = result["sizes"]
    for s, curve in result["splits"].items():
        for r in readout.METHOD_READOUTS:
            style = "-" if r == "cvml" else "--"
            axes[0].plot(x, 100 * np.asarray(curve["ap_adds"][r]), style, marker="o", label=f"{r}, {s}")
            axes[1].plot(x, curve["rotation_error_deg_median"][r], style, marker="o", label=f"{r}, {s}")
        axes[2].plot(x, curve["translation_error_mm_median"], marker="o", label=s)
    for ax, ylabel, title in (
        (axes[0], "AP(ADD(S)) %", "ADD(S) at 10 % of the diameter"),
        (axes[1], "median rotation error (deg)", "rotation"),
        (axes[2], "median translation error (mm)", "translation (centre MLP + KNN)"),
    ):
        ax.set(xscale="log", xlabel="training crops per object (heads)", ylabel=ylabel, title=title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return plots.save_figure_atomic(fig, path)


def table(result: dict) -> str:
    """The curve as text: one row per size, AP(ADD(S)) % and rotation median per read-out and split."""
    splits = list(result["splits"])
    head = f"{'crops/object':>12}" + "".join(f"{s + ' ' + r:>22}" for s in splits for r in readout.METHOD_READOUTS)
    head += "".join(f"{s + ' rot cvml/book':>24}" for s in splits)
    lines = [head, "-" * len(head)]
    for i, n in enumerate(result["sizes"]):
        row = f"{n:>12}"
        row += "".join(
            f"{100 * result['splits'][s]['ap_adds'][r][i]:>21.1f}%" for s in splits for r in readout.METHOD_READOUTS
        )
        row += "".join(
            f"{result['splits'][s]['rotation_error_deg_median']['cvml'][i]:>16.1f} / "
            f"{result['splits'][s]['rotation_error_deg_median']['codebook'][i]:<5.1f}"
            for s in splits
        )
        lines.append(row)
    return "\n".join(lines)
