"""The mesh refinement (cvmljax.pose.refine) over a pose run's split, paired with the model-free poses.

`refine_split` refines every instance of one object on one split from the run's own
model-free poses (cvmljax.run.pipeline.predict_split), in three variants that share the edge
evidence: each read-out's rotation alone ("cvml", "codebook") and both as hypotheses ranked by
the fit ("both"). The results are cached in RUN_DIR/obj_%06d/poses/<split>_refined.npz with a
stage record (the poses, the mesh and the refinement config). `evaluate_refined` scores them
beside the model-free poses and the true-depth oracle, and writes
RUN_DIR/eval/<split>/refined.{json,md}: AP(ADD(S)), AR_MSSD / AR_MSPD, median errors, the cost
per instance, and the basin (which starting errors the refinement improves).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from cvmljax.bopkit import bop, metrics
from cvmljax.core import atomic, crop, geometry, images, stages
from cvmljax.pose import codebook, refine
from cvmljax.pose.readout import METHOD_READOUTS, SplitPoses
from cvmljax.run import ae_latents, pipeline, run_layout
from cvmljax.run.evaluate import bop19_report, linemod_report
from cvmljax.viz import overlays

# The starting rotations: one read-out's; both read-outs' ranked by the fit; both and the
# codebook's next entries (RefineConfig.codebook_hypotheses), ranked by the fit.
VARIANTS = (*METHOD_READOUTS, "both", "hypotheses")
PREDICTOR_VARIANT = (
    "hypotheses"  # what the predictor's refinement does (cvmljax.serve.predictor.estimate_poses_refined)
)
_VERSION = 1
ROTATION_BINS_DEG = (0.0, 10.0, 20.0, 40.0, 90.0, 180.0)
DEPTH_BINS = (0.0, 0.02, 0.05, 0.1, 0.2, np.inf)  # |t_z error| / t_z


class RefineRunError(ValueError):
    """A run, split or mesh folder the refinement cannot use, in one line."""


def refined_path(run_dir, obj_id: int, split: str) -> Path:
    return run_layout.poses_path(run_dir, obj_id, split).with_name(f"{split}_refined.npz")


def refine_split(
    run_dir,
    obj_id: int,
    split: str,
    models_dir,
    config: refine.RefineConfig | None = None,
    *,
    seed: int = 0,
    variants: tuple[str, ...] = VARIANTS,
    progress: bool = True,
) -> dict:
    """Refined poses of one object on one split (cached): per variant R (N, 3, 3), t (N, 3) mm,
    score, start_score, ms (per instance), keyed "R_<variant>", ...; recomputed when the
    model-free poses, the mesh, the config or the variants change."""
    run_dir, models_dir = Path(run_dir), Path(models_dir)
    config = config or refine.RefineConfig()
    variants = _checked_variants(variants)
    poses = pipeline.predict_split(run_dir, obj_id, split, seed=seed)
    root, source_split = poses.info.get("source_root"), poses.info.get("source_split")
    if not root or not source_split:
        raise RefineRunError(
            f"{run_layout.latents_path(run_dir, obj_id, split)}: the latents do not say which images they came from"
        )
    mesh_file = models_dir / f"obj_{int(obj_id):06d}.ply"
    out = refined_path(run_dir, obj_id, split)
    record = {
        "stage": "refine",
        "version": _VERSION,
        "poses": stages.sha256_file(run_layout.poses_path(run_dir, obj_id, split)),
        "mesh": stages.sha256_file(mesh_file) if mesh_file.is_file() else None,
        "config": dataclasses.asdict(config),
        "variants": list(variants),
    }
    if stages.stage_is_current(out, record):
        with np.load(out) as z:
            return {k: z[k] for k in z.files}
    models_info = bop.load_models_info(bop.eval_models_dir(root) / "models_info.json")
    mesh = refine.load_meshes(models_dir, {obj_id: float(models_info[obj_id].diameter)})[obj_id]
    dataset = bop.load_dataset(root, source_split, scene_ids=sorted(set(poses.meta["scene_id"].tolist())))
    n = len(poses)
    mu = ae_latents.load_latents(run_dir, obj_id, split).mu
    book = pipeline.load_heads(run_dir, obj_id).codebook
    result = {}
    for v in variants:
        result.update({f"R_{v}": np.zeros((n, 3, 3)), f"t_{v}": np.zeros((n, 3))})
        result.update({f"{k}_{v}": np.zeros(n) for k in ("score", "start_score", "ms")})
    m = poses.meta
    order = np.lexsort((m["im_id"], m["scene_id"]))
    image, image_key = None, None
    for i in tqdm(order, desc=f"refine obj {obj_id} {split}", unit="inst", disable=not progress, leave=False):
        key = (int(m["scene_id"][i]), int(m["im_id"][i]))
        if key != image_key:
            image, image_key = images.read_rgb(dataset.image_path(*key)), key
        starts = {"cvml": [poses.R["cvml"][i]], "codebook": [poses.R["codebook"][i]]}
        starts["both"] = starts["cvml"] + starts["codebook"]
        starts["hypotheses"] = starts["both"] + list(
            codebook.rotation_hypotheses(book, mu[i], config.codebook_hypotheses + 1)[1:]
        )
        for v in variants:
            start = time.perf_counter()
            r = refine.refine_pose(image, m["crop_box"][i], m["K"][i], mesh, np.stack(starts[v]), poses.t[i], config)
            result[f"ms_{v}"][i] = 1e3 * (time.perf_counter() - start)
            result[f"R_{v}"][i], result[f"t_{v}"][i] = r.R, r.t
            result[f"score_{v}"][i], result[f"start_score_{v}"][i] = r.score, r.start_score
    atomic.write_npz(out, result)
    stages.write_stage(out, record)
    return result


def _checked_variants(variants) -> tuple[str, ...]:
    variants = tuple(variants)
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown or PREDICTOR_VARIANT not in variants:
        raise RefineRunError(
            f"variants {list(variants)}: expected some of {VARIANTS}, {PREDICTOR_VARIANT!r} among them"
        )
    return variants


def true_depth_translation(t_Nx3, t_gt_Nx3, K_Nx3x3) -> np.ndarray:
    """The oracle: the estimated centre's ray, the true depth (what the depth alone costs)."""
    out = np.zeros_like(np.asarray(t_Nx3, np.float64))
    for i, (t, tg, K) in enumerate(zip(t_Nx3, t_gt_Nx3, K_Nx3x3)):
        out[i] = geometry.translation_from_centre_depth(geometry.centre_from_translation(t, K), tg[2], K)
    return out


def _with(p: SplitPoses, R, t) -> SplitPoses:
    return dataclasses.replace(p, R={"cvml": R}, t=t)


def _row(poses_list, models_info, points) -> dict:
    lm = linemod_report(poses_list, models_info, points, readouts=("cvml",))
    b = bop19_report(poses_list, readouts=("cvml",))
    mean = lm["mean"]
    return {
        "ap_adds": mean["ap_adds"]["cvml"],
        "per_object": {o: e["accuracy"]["cvml"] for o, e in lm["objects"].items()},
        "ar_mssd": None if b is None else b["scores"]["cvml"]["bop19_average_recall_mssd"],
        "ar_mspd": None if b is None else b["scores"]["cvml"]["bop19_average_recall_mspd"],
        "rotation_error_deg_median": mean["rotation_error_deg_median"]["cvml"],
        "translation_error_mm_median": mean["translation_error_mm_median"],
        "depth_error_relative_median": mean["depth_error_relative_median"],
    }


def basin(start_rot_deg, start_depth_rel, start_err, refined_err, passed_after) -> dict:
    """Share of instances the refinement improves (lower ADD(S) error) and that pass after it,
    by starting rotation error (rows) and starting relative depth error (columns)."""
    table = []
    for lo, hi in zip(ROTATION_BINS_DEG[:-1], ROTATION_BINS_DEG[1:]):
        row = []
        for dlo, dhi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:]):
            sel = (start_rot_deg >= lo) & (start_rot_deg < hi) & (start_depth_rel >= dlo) & (start_depth_rel < dhi)
            k = int(sel.sum())
            row.append(
                {
                    "n": k,
                    "improved": float(np.mean(refined_err[sel] < start_err[sel])) if k else None,
                    "passed": float(np.mean(passed_after[sel])) if k else None,
                }
            )
        table.append(row)
    return {"rotation_bins_deg": list(ROTATION_BINS_DEG), "depth_bins": [float(d) for d in DEPTH_BINS], "cells": table}


def evaluate_refined(
    run_dir,
    split: str,
    models_dir=None,
    config: refine.RefineConfig | None = None,
    *,
    seed: int = 0,
    variants: tuple[str, ...] = VARIANTS,
    progress: bool = True,
) -> dict:
    """Model-free, true-depth oracle and refined rows on a split -> RUN_DIR/eval/<split>/refined.{json,md}.

    models_dir: the meshes to refine with (default the split's own dataset's models/)."""
    run_dir = Path(run_dir)
    config = config or refine.RefineConfig()
    ready = [o for o in run_layout.run_objects(run_dir) if run_layout.latents_path(run_dir, o, split).is_file()]
    if not ready:
        raise RefineRunError(f"{run_dir}: no object has latents of split {split!r}")
    poses_list = [pipeline.predict_split(run_dir, o, split, seed=seed) for o in ready]
    root = Path(poses_list[0].info["source_root"])
    models_dir = Path(models_dir) if models_dir is not None else root / "models"
    models_info, points = bop.load_eval_models(root, ready)
    variants = _checked_variants(variants)
    refined = {
        o: refine_split(run_dir, o, split, models_dir, config, seed=seed, variants=variants, progress=progress)
        for o in ready
    }

    rows = {}
    for r in METHOD_READOUTS:
        rows[f"model-free {r}"] = _row([_with(p, p.R[r], p.t) for p in poses_list], models_info, points)
        rows[f"true-depth oracle {r}"] = _row(
            [_with(p, p.R[r], true_depth_translation(p.t, p.meta["cam_t_m2c"], p.meta["K"])) for p in poses_list],
            models_info,
            points,
        )
    for v in variants:
        rows[f"refined {v}"] = _row(
            [_with(p, refined[p.obj_id][f"R_{v}"], refined[p.obj_id][f"t_{v}"]) for p in poses_list],
            models_info,
            points,
        )
        rows[f"refined {v}"]["ms_per_instance_median"] = float(
            np.median(np.concatenate([refined[o][f"ms_{v}"] for o in ready]))
        )

    # The basin of the "hypotheses" variant from the CVML read-out's start.
    start_rot, start_dz, start_err, ref_err, passed = [], [], [], [], []
    for p in poses_list:
        info, pts, z = models_info[p.obj_id], points[p.obj_id], refined[p.obj_id]
        fn = metrics.adds if metrics.is_symmetric(info) else metrics.add
        R_gt, t_gt = p.meta["cam_R_m2c"], p.meta["cam_t_m2c"]
        start_rot.append(metrics.symmetric_rotation_error_deg(p.R["cvml"], R_gt, info))
        start_dz.append(np.abs(p.t[:, 2] - t_gt[:, 2]) / t_gt[:, 2])
        start_err.append(fn(pts, p.R["cvml"], p.t, R_gt, t_gt))
        err = fn(pts, z["R_hypotheses"], z["t_hypotheses"], R_gt, t_gt)
        ref_err.append(err)
        passed.append(err < 0.1 * info.diameter)
    cat = np.concatenate
    report = {
        "run_dir": str(run_dir),
        "split": split,
        "models_dir": str(models_dir),
        "objects": ready,
        "instances": int(sum(len(p) for p in poses_list)),
        "config": dataclasses.asdict(config),
        "rows": rows,
        "basin": basin(cat(start_rot), cat(start_dz), cat(start_err), cat(ref_err), cat(passed)),
    }
    out_dir = run_layout.eval_dir(run_dir, split)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out_dir / "refined.json", report)
    atomic.write_bytes(out_dir / "refined.md", markdown(report).encode())
    return report


def table(report: dict) -> str:
    """The rows of a refined report as a console table."""
    head = f"{'poses':<28}{'AP(ADD(S)) %':>13}{'AR_MSSD':>9}{'AR_MSPD':>9}{'rot. deg':>9}{'t_z err %':>10}{'ms':>6}"
    lines = [head, "-" * len(head)]
    for name, r in report["rows"].items():
        ms = r.get("ms_per_instance_median")
        lines.append(
            f"{name:<28}{_pct(r['ap_adds']):>13}{_f(r['ar_mssd']):>9}{_f(r['ar_mspd']):>9}"
            f"{_f(r['rotation_error_deg_median'], '{:.1f}'):>9}{_pct(r['depth_error_relative_median']):>10}"
            f"{'' if ms is None else f'{ms:.0f}':>6}"
        )
    return "\n".join(lines)


def _pct(x) -> str:
    return "n/a" if x is None else f"{100.0 * x:.2f}"


def _f(x, fmt="{:.3f}") -> str:
    return "n/a" if x is None else fmt.format(x)


def markdown(report: dict) -> str:
    lines = [
        f"# Mesh refinement: {report['run_dir']} on {report['split']}",
        "",
        f"{report['instances']} instances of {len(report['objects'])} objects (GT boxes); "
        f"meshes {report['models_dir']}.",
        "",
        "| poses | AP(ADD(S)) % | AR_MSSD | AR_MSPD | rot. err. median (deg) | t err. median (mm) "
        "| t_z err. median (%) | ms / instance |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in report["rows"].items():
        lines.append(
            f"| {name} | {_pct(r['ap_adds'])} | {_f(r['ar_mssd'])} | {_f(r['ar_mspd'])} | "
            f"{_f(r['rotation_error_deg_median'], '{:.1f}')} | {_f(r['translation_error_mm_median'], '{:.1f}')} | "
            f"{_pct(r['depth_error_relative_median'])} | {_f(r.get('ms_per_instance_median'), '{:.0f}')} |"
        )
    b = report["basin"]
    dz = b["depth_bins"]
    heads = [
        f"{100 * lo:.0f}-{100 * hi:.0f} %" if np.isfinite(hi) else f">= {100 * lo:.0f} %"
        for lo, hi in zip(dz[:-1], dz[1:])
    ]
    lines += [
        "",
        "## Basin (refined from every hypothesis; the start is the CVML read-out's pose)",
        "Share of instances whose ADD(S) error the refinement lowers / share that pass after it (n), by the",
        "starting rotation error (rows) and relative depth error (columns).",
        "",
        "| start rot. err. | " + " | ".join(heads) + " |",
        "|---|" + "---:|" * len(heads),
    ]
    rb = b["rotation_bins_deg"]
    for (lo, hi), row in zip(zip(rb[:-1], rb[1:]), b["cells"]):
        cells = [
            "-" if c["n"] == 0 else f"{100 * c['improved']:.0f} / {100 * c['passed']:.0f} % ({c['n']})" for c in row
        ]
        lines.append(f"| {lo:.0f}-{hi:.0f} deg | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


SHEET_COLOURS = {"GT": (0, 200, 0), "model-free": (230, 30, 30), "refined": (40, 110, 255)}  # RGB


def _draw_outline(image, mesh, R, t, K_window, size: int, colour) -> None:
    found = refine.outline_points(mesh, R, t, K_window, size, 400)
    if found is not None:
        for x, y in np.rint(found[0]).astype(np.int64):
            cv2.circle(image, (int(x), int(y)), 1, colour, -1)


def refinement_sheet(run_dir, split: str, models_dir, out_png, *, per_object: int = 2, size: int = 160, seed: int = 0):
    """A PNG of real crops (the first `per_object` of each object in a seeded order) with the
    mesh's outline at the GT pose (green), the model-free CVML pose (red) and the refined pose
    (blue, the predictor's refinement). Needs refine_split's cached results."""
    run_dir = Path(run_dir)
    config = refine.RefineConfig()
    cells = []
    for o in run_layout.run_objects(run_dir):
        path = refined_path(run_dir, o, split)
        if not path.is_file():
            continue
        poses = pipeline.predict_split(run_dir, o, split, seed=seed)
        with np.load(path) as z:
            R_ref, t_ref = z[f"R_{PREDICTOR_VARIANT}"], z[f"t_{PREDICTOR_VARIANT}"]
        root = Path(poses.info["source_root"])
        models_info = bop.load_models_info(bop.eval_models_dir(root) / "models_info.json")
        mesh = refine.load_meshes(models_dir, {o: float(models_info[o].diameter)})[o]
        dataset = bop.load_dataset(
            root, poses.info["source_split"], scene_ids=sorted(set(poses.meta["scene_id"].tolist()))
        )
        m = poses.meta
        for i in np.random.default_rng([seed, o]).permutation(len(poses))[:per_object]:
            image = images.read_rgb(dataset.image_path(int(m["scene_id"][i]), int(m["im_id"][i])))
            K = m["K"][i]
            window = refine.refinement_window(m["crop_box"][i], mesh, m["cam_R_m2c"][i], m["cam_t_m2c"][i], K, config)
            cell = np.ascontiguousarray(crop.crop_and_resize(image, window, size))
            Kw = crop.window_intrinsics(K, *window, size)
            for (R, t), colour in zip(
                ((m["cam_R_m2c"][i], m["cam_t_m2c"][i]), (poses.R["cvml"][i], poses.t[i]), (R_ref[i], t_ref[i])),
                SHEET_COLOURS.values(),
            ):
                _draw_outline(cell, mesh, R, t, Kw, size, colour)
            cells.append(cell)
    if not cells:
        raise RefineRunError(f"{run_dir}: no refined poses of split {split!r} (run evaluate_refined first)")
    sheet = overlays.grid(cells, cols=min(8, len(cells)))
    bar = np.full((18, sheet.shape[1], 3), 255, np.uint8)
    x = 4
    for name, colour in SHEET_COLOURS.items():
        cv2.line(bar, (x, 9), (x + 14, 9), colour, 2)
        cv2.putText(bar, name, (x + 18, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + 8 * len(name)
    atomic.write_png(out_png, np.concatenate([bar, sheet], axis=0))
    return Path(out_png)
