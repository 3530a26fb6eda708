"""Protocol reports of a pose run on one split: LineMod ADD(S) and BOP19 AR_MSSD / AR_MSPD.

`evaluate_run(run_dir, split)` predicts (cvmljax.run.pipeline.predict_split, cached) every object
of the run on the split and writes RUN_DIR/eval/<split>/:

    report.json, report.md     per object and mean: ADD(S) accuracy at 10 % of the diameter
                               (ADD-S for objects with symmetries in models_info), median
                               rotation / translation / ADD(S) errors, for every read-out side
                               by side (CVML rotation MLP, AAE-style codebook, chance = uniform
                               random rotations, the training rotations' mean; all with the same
                               translation); BOP19 scores where the split has test targets
    <METHOD>_<DATASET>-test.csv  BOP results per read-out (cvml and codebook)
    overlays/                  crop sheets and full-image overlays (cvmljax.viz.overlays)

The report builders (`linemod_report`, `markdown`) take arrays and are tested on hand-made poses.
Accuracies are fractions in [0, 1] in the JSON (the markdown shows percent, as the paper).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop, bop19, bop_results, metrics
from cvmljax.core import atomic
from cvmljax.pose.readout import METHOD_READOUTS, READOUT_TITLES, READOUTS, SplitPoses
from cvmljax.run import pipeline, run_layout
from cvmljax.viz import overlays as overlays_lib

ADD_THRESHOLD = 0.1  # fraction of the diameter (LineMod protocol)


class EvaluateError(ValueError):
    """A run or split that cannot be evaluated, in one line."""


def _median(x) -> float | None:
    x = np.asarray(x, np.float64)
    return float(np.median(x)) if x.size else None


def linemod_report(
    poses_list: list[SplitPoses],
    models_info: dict,
    model_points: dict,
    readouts=READOUTS,
    threshold: float = ADD_THRESHOLD,
) -> dict:
    """Per object and mean: ADD(S) accuracy (fraction, [0, 1]) per read-out and error medians.

    poses_list: SplitPoses (R per read-out, t, meta with the GT cam_R_m2c / cam_t_m2c), one
    per object; models_info: obj_id -> bop.ModelInfo; model_points: obj_id -> (N, 3) mm.
    The accuracy is cvmljax.bopkit.metrics.evaluate_linemod's (ADD-S for symmetric objects).
    """
    if not poses_list:
        raise EvaluateError("linemod_report: no poses")
    objects = {}
    all_rot = {r: [] for r in readouts}
    all_add = {r: [] for r in readouts}
    all_t, all_dz, all_dz_rel = [], [], []
    for p in sorted(poses_list, key=lambda q: q.obj_id):
        if len(p) == 0:
            continue
        o = p.obj_id
        if o not in models_info or o not in model_points:
            raise EvaluateError(f"object {o}: no models_info entry or model points")
        info, pts = models_info[o], model_points[o]
        R_gt, t_gt = p.meta["cam_R_m2c"], p.meta["cam_t_m2c"]
        symmetric = metrics.is_symmetric(info)
        error_fn = metrics.adds if symmetric else metrics.add
        t_err = metrics.translation_error_mm(p.t, t_gt)
        # The depth's share of t_err, also relative to t_z: ADD within 10 % of a 100-200 mm
        # diameter at ~1 m needs t_z to 1-2 %, which is what binds AP(ADD(S)) on real images.
        dz = np.abs(p.t[:, 2] - t_gt[:, 2])
        dz_rel = dz / np.abs(t_gt[:, 2])
        all_t.append(t_err)
        all_dz.append(dz)
        all_dz_rel.append(dz_rel)
        entry = {
            "n": len(p),
            "metric": "ADD-S" if symmetric else "ADD",
            "diameter_mm": float(info.diameter),
            "accuracy": {},
            "add_error_mm_median": {},
            "rotation_error_deg_median": {},
            "translation_error_mm_median": _median(t_err),
            "depth_error_mm_median": _median(dz),
            "depth_error_relative_median": _median(dz_rel),
        }
        for r in readouts:
            lm = metrics.evaluate_linemod(
                models_info, model_points, np.full(len(p), o), p.R[r], p.t, R_gt, t_gt, threshold=threshold
            )
            err = error_fn(pts, p.R[r], p.t, R_gt, t_gt)
            rot = metrics.symmetric_rotation_error_deg(p.R[r], R_gt, info)
            entry["accuracy"][r] = lm.accuracy[o] / 100.0
            entry["add_error_mm_median"][r] = _median(err)
            entry["rotation_error_deg_median"][r] = _median(rot)
            all_rot[r].append(rot)
            all_add[r].append(err / info.diameter)
        objects[str(o)] = entry
    if not objects:
        raise EvaluateError("linemod_report: every object has zero test instances")
    mean = {
        "ap_adds": {r: float(np.mean([e["accuracy"][r] for e in objects.values()])) for r in readouts},
        "rotation_error_deg_median": {r: _median(np.concatenate(all_rot[r])) for r in readouts},
        "add_error_over_diameter_median": {r: _median(np.concatenate(all_add[r])) for r in readouts},
        "translation_error_mm_median": _median(np.concatenate(all_t)),
        "depth_error_mm_median": _median(np.concatenate(all_dz)),
        "depth_error_relative_median": _median(np.concatenate(all_dz_rel)),
        "instances": int(sum(e["n"] for e in objects.values())),
        "objects": len(objects),
    }
    return {"threshold": threshold, "readouts": list(readouts), "objects": objects, "mean": mean}


def _filename_part(text: str, what: str) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9]", "", str(text or ""))
    if not cleaned:
        raise EvaluateError(f"cannot make a BOP file name from {what} {text!r}")
    return cleaned


def results_csv_name(method: str, readout: str, dataset: str) -> str:
    """METHOD_DATASET-test.csv, METHOD = method + read-out ('cvml' + 'codebook'; just 'cvml' for the
    CVML read-out); characters other than letters and digits are dropped from each part."""
    method, readout = _filename_part(method, "method"), _filename_part(readout, "read-out")
    return bop_results.results_filename(
        method if readout == method else f"{method}{readout}", _filename_part(dataset, "dataset").lower(), "test"
    )


def bop19_report(poses_list: list[SplitPoses], readouts=READOUTS) -> dict | None:
    """BOP19 AR_MSSD / AR_MSPD per read-out on the split's test targets, or None without targets.

    The targets are restricted to the run's objects (a run on a subset of the dataset's objects
    is scored on those); `targets_all_objects` says how many targets the full file lists.
    """
    info = poses_list[0].info
    targets_file = info.get("targets_file")
    root, split = info.get("source_root"), info.get("source_split")
    if not targets_file or not Path(targets_file).is_file() or not root or not split:
        return None
    targets = bop.load_test_targets(targets_file)
    objs = sorted(p.obj_id for p in poses_list)
    keep = np.isin(targets["obj_id"], objs)
    run_targets = {k: np.asarray(v)[keep] for k, v in targets.items()}
    if not keep.any():
        return None
    dataset = bop.load_dataset(root, split, scene_ids=sorted(set(run_targets["scene_id"].tolist())))
    models_info, points = bop.load_eval_models(root, objs)
    width = bop19.image_width_of(Path(root), dataset)
    out = {
        "targets_file": str(targets_file),
        "targets_all_objects": int(np.sum(targets["inst_count"])),
        "objects": objs,
        "scores": {},
    }
    for r in readouts:
        scores = bop19.evaluate_bop19(
            dataset, pipeline.pose_results(poses_list, r), run_targets, points, models_info, width
        )
        out["scores"][r] = scores.to_dict()
    return out


def _pct(x) -> str:
    return "n/a" if x is None else f"{100.0 * x:.2f}"


def _num(x, fmt: str = "{:.1f}") -> str:
    return "n/a" if x is None else fmt.format(x)


def objects_by_id(linemod: dict) -> list[tuple[str, dict]]:
    """A linemod report's (obj_id, entry) pairs by obj_id: one read back from JSON has its keys
    in string order ("10" before "5")."""
    return sorted(linemod["objects"].items(), key=lambda item: int(item[0]))


def markdown(report: dict) -> str:
    """report.md: the LineMod table (read-outs side by side), error medians, BOP19 scores."""
    lm = report["linemod"]
    readouts = lm["readouts"]
    lines = [
        f"# Pose evaluation: {report['run_dir']} on {report['split']}",
        "",
        f"{lm['mean']['instances']} test instances of {lm['mean']['objects']} object(s). "
        f"ADD(S) accuracy at {lm['threshold']:.0%} of the diameter (ADD-S for objects with "
        "symmetries), in %; all read-outs share one translation (centre MLP + KNN depth).",
        "",
        "| object | metric | N | "
        + " | ".join(READOUT_TITLES[r] for r in readouts)
        + " | rot. err. median (deg, up to symmetry) CVML / codebook | t err. median (mm)"
        + " | t_z err. median (% of t_z) |",
        "|---|---|---:|" + "---:|" * len(readouts) + "---:|---:|---:|",
    ]
    for o, e in objects_by_id(lm):
        name = metrics.LINEMOD_NAMES.get(int(o), "") if report.get("linemod_names") else ""
        label = f"{name} ({o})" if name else f"obj {o}"
        rot = e["rotation_error_deg_median"]
        lines.append(
            f"| {label} | {e['metric']} | {e['n']} | "
            + " | ".join(_pct(e["accuracy"][r]) for r in readouts)
            + f" | {_num(rot.get('cvml'))} / {_num(rot.get('codebook'))} | "
            f"{_num(e['translation_error_mm_median'])} | {_pct(e.get('depth_error_relative_median'))} |"
        )
    m = lm["mean"]
    lines.append(
        "| **AP(ADD(S))** | | "
        + str(m["instances"])
        + " | "
        + " | ".join(f"**{_pct(m['ap_adds'][r])}**" for r in readouts)
        + f" | {_num(m['rotation_error_deg_median'].get('cvml'))} / "
        f"{_num(m['rotation_error_deg_median'].get('codebook'))} | "
        f"{_num(m['translation_error_mm_median'])} | {_pct(m.get('depth_error_relative_median'))} |"
    )
    lines += [
        "",
        "Median over all instances: rotation error (deg, up to the object's symmetries) "
        + ", ".join(f"{READOUT_TITLES[r]} {_num(m['rotation_error_deg_median'][r])}" for r in readouts)
        + f"; translation error {_num(m['translation_error_mm_median'])} mm (depth alone "
        f"{_num(m.get('depth_error_mm_median'))} mm, {_pct(m.get('depth_error_relative_median'))} % of t_z).",
    ]
    b = report.get("bop19")
    lines += ["", "## BOP19"]
    if b is None:
        lines.append("No test targets for this split: BOP19 scores not computed.")
    else:
        n_run = next(iter(b["scores"].values()))["targets_count"]
        lines += [
            f"Targets {b['targets_file']}: {n_run} of the run's object(s) {b['objects']} "
            f"(the file lists {b['targets_all_objects']} for all objects). AR_VSD needs depth "
            "renders and is not computed.",
            "",
            "| read-out | AR_MSSD | AR_MSPD |",
            "|---|---:|---:|",
        ]
        for r, s in b["scores"].items():
            lines.append(
                f"| {READOUT_TITLES[r]} | {s['bop19_average_recall_mssd']:.4f} | {s['bop19_average_recall_mspd']:.4f} |"
            )
    if report.get("results_csv"):
        lines += ["", "BOP results files: " + ", ".join(f"`{v}`" for v in report["results_csv"].values())]
    if report.get("overlays"):
        lines += ["", "## Overlays", "GT box green, CVML red, codebook blue.", ""]
        lines += [f"![{Path(p).stem}](overlays/{Path(p).name})" for p in report["overlays"]]
    return "\n".join(lines) + "\n"


def evaluate_run(
    run_dir,
    split: str,
    *,
    obj_ids=None,
    method: str = "cvml",
    overlays: bool = True,
    crops_per_object: int = 8,
    images: int = 4,
    seed: int = 0,
) -> dict:
    """Predict, score and write RUN_DIR/eval/<split>/ for every object with latents on the split.

    Returns the report dict (also report.json). Raises EvaluateError when no object of the run
    has latents and heads for the split.
    """
    run_dir = Path(run_dir)
    objects = [int(o) for o in obj_ids] if obj_ids else run_layout.run_objects(run_dir)
    ready = [o for o in objects if run_layout.latents_path(run_dir, o, split).is_file()]
    if not ready:
        raise EvaluateError(
            f"{run_dir}: no object has latents of split {split!r} "
            f"(looked for obj_*/latents/{split}.npz; run cvml encode first)"
        )
    poses_list = [pipeline.predict_split(run_dir, o, split, seed=seed) for o in ready]
    roots = {p.info.get("source_root") for p in poses_list}
    if len(roots) != 1 or None in roots:
        raise EvaluateError(
            f"{run_dir}: the latents of split {split!r} come from several or unknown datasets {sorted(map(str, roots))}"
        )
    root = Path(roots.pop())
    models_info, points = bop.load_eval_models(root, ready)
    out_dir = run_layout.eval_dir(run_dir, split)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset_name = poses_list[0].info.get("dataset") or root.name
    report = {
        "run_dir": str(run_dir),
        "split": split,
        "dataset": dataset_name,
        "source_root": str(root),
        "models_dir": str(bop.eval_models_dir(root)),
        "objects": ready,
        "seed": seed,
        "linemod_names": dataset_name.lower() in ("lm", "lmo", "linemod"),
        "linemod": linemod_report(poses_list, models_info, points),
        "bop19": bop19_report(poses_list),
        "results_csv": {},
    }
    for r in METHOD_READOUTS:
        name = results_csv_name(method, r, dataset_name)
        bop_results.write_results_csv(out_dir / name, pipeline.pose_results(poses_list, r))
        report["results_csv"][r] = name
    report["overlays"] = []
    if overlays:
        paths = overlays_lib.write_split_overlays(
            out_dir / "overlays", poses_list, models_info, crops_per_object=crops_per_object, images=images, seed=seed
        )
        report["overlays"] = [str(p.relative_to(out_dir)) for p in paths]
    atomic.write_json(out_dir / "report.json", report)
    atomic.write_bytes(out_dir / "report.md", markdown(report).encode())
    return report
