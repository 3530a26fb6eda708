"""What the demo prints and writes: the per-object tables, the summary (dict and last line), report.md."""

from __future__ import annotations

from pathlib import Path

from cvmljax.core.heads_config import METHOD_READOUTS
from cvmljax.core.presets import Preset
from cvmljax.demo.steps import StageLog
from cvmljax.run import evaluate, learning_curve, refine_run


def table(report: dict, names: dict | None = None) -> str:
    """The paper-style per-object table of one split: ADD(S) accuracy (%) of every read-out."""
    lm = report["linemod"]
    readouts = lm["readouts"]
    head = f"{'object':<16}{'metric':<7}{'N':>5}" + "".join(f"{r:>15}" for r in readouts)
    lines = [head, "-" * len(head)]
    for o, e in evaluate.objects_by_id(lm):
        label = (names or {}).get(int(o)) or f"obj {o}"
        lines.append(
            f"{label:<16}{e['metric']:<7}{e['n']:>5}" + "".join(f"{100 * e['accuracy'][r]:>15.2f}" for r in readouts)
        )
    m = lm["mean"]
    lines.append("-" * len(head))
    lines.append(
        f"{'AP(ADD(S))':<16}{'':<7}{m['instances']:>5}" + "".join(f"{100 * m['ap_adds'][r]:>15.2f}" for r in readouts)
    )
    b = report.get("bop19")
    if b:
        lines.append(
            f"{'BOP19 AR_MSSD':<28}"
            + "".join(f"{b['scores'][r]['bop19_average_recall_mssd']:>15.4f}" for r in readouts)
        )
        lines.append(
            f"{'BOP19 AR_MSPD':<28}"
            + "".join(f"{b['scores'][r]['bop19_average_recall_mspd']:>15.4f}" for r in readouts)
        )
    lines.append(
        f"{'rot. err. median (deg, sym)':<28}"
        + "".join(f"{m['rotation_error_deg_median'][r]:>15.1f}" for r in readouts)
    )
    lines.append(
        f"translation error median {m['translation_error_mm_median']:.1f} mm, shared by every read-out "
        f"(ADD(S) needs the whole error under 10 % of the diameter)"
    )
    return "\n".join(lines)


def summarise(
    preset: str, reports: dict, study: dict, log: StageLog, minutes: float, real_lmo, refined: dict | None = None
) -> dict:
    ap = {split: r["linemod"]["mean"]["ap_adds"] for split, r in reports.items()}
    rot = {split: r["linemod"]["mean"]["rotation_error_deg_median"] for split, r in reports.items()}
    mspd = {
        split: {k: v["bop19_average_recall_mspd"] for k, v in r["bop19"]["scores"].items()}
        for split, r in reports.items()
        if r.get("bop19")
    }
    out = {
        "preset": preset,
        "minutes": round(minutes, 2),
        "ap_adds": ap,
        "rotation_median_deg": rot,
        "ar_mspd": mspd,
        "stages": log.rows,
        "tsne": study,
        "real_lmo": None if real_lmo is None else str(real_lmo),
    }
    out["bop19"] = {
        split: {
            r: {k: s[k] for k in ("bop19_average_recall_mssd", "bop19_average_recall_mspd")}
            for r, s in rep["bop19"]["scores"].items()
        }
        for split, rep in reports.items()
        if rep.get("bop19")
    }
    if refined:
        out["refined"] = {
            split: {
                k: rep["rows"][f"refined {refine_run.PREDICTOR_VARIANT}"][k]
                for k in ("ap_adds", "ar_mssd", "ar_mspd", "rotation_error_deg_median", "ms_per_instance_median")
            }
            for split, rep in refined.items()
        }
    return out


def summary_line(result: dict) -> str:
    """The machine-readable last line: mean ADD(S) accuracies (0..1), then the median rotation
    errors (degrees) and BOP19 AR_MSPD of every read-out (CVML, codebook, chance), the wall time."""
    ap, rot, mspd = result["ap_adds"], result.get("rotation_median_deg", {}), result.get("ar_mspd", {})
    if result.get("real_lmo"):
        splits = {"lmo_real": "lmo_real", "lmo_twin": "lmo_twin"}
        head = [f"lmo_real_{r}={ap['lmo_real'][r]:.4f}" for r in (*METHOD_READOUTS, "chance")]
        if "lmo_twin" in ap:
            head.append(f"lmo_twin_cvml={ap['lmo_twin']['cvml']:.4f}")
    else:
        splits = {"test": "lm", "test_lmo": "lmo"}
        head = [
            f"lm_cvml={ap['test']['cvml']:.4f}",
            f"lm_codebook={ap['test']['codebook']:.4f}",
            f"lmo_cvml={ap['test_lmo']['cvml']:.4f}",
            f"lmo_codebook={ap['test_lmo']['codebook']:.4f}",
            f"lm_chance={ap['test']['chance']:.4f}",
        ]
    tail = []
    for split, key in splits.items():
        for name, values, fmt in (("rot", rot, ".1f"), ("mspd", mspd, ".3f")):
            tail += [
                f"{key}_{name}_{r}={values[split][r]:{fmt}}"
                for r in (*METHOD_READOUTS, "chance")
                if split in values and values[split].get(r) is not None
            ]
    for split, key in splits.items():
        r = (result.get("refined") or {}).get(split)
        if r is not None:
            tail.append(f"{key}_cvml_refined={r['ap_adds']:.4f}")
            if r.get("ar_mspd") is not None:
                tail.append(f"{key}_mspd_cvml_refined={r['ar_mspd']:.3f}")
    return "demo summary: " + " ".join(head + tail + [f"minutes={result['minutes']:.1f}"])


def report_md(
    out: Path, p: Preset, result: dict, reports: dict, names: dict, study: dict, synth_summary: dict, log: StageLog
) -> str:
    lines = [
        f"# cvmljax demo ({p.name} preset)",
        "",
        "![inputs, reconstructions and poses](showcase.png)",
        "",
        "Per object, test crops the autoencoder never saw: the input, its reconstruction (the clean "
        "render it learned to produce) and the input with the GT box (green) and both read-outs' boxes.",
        "",
        f"Wall time {result['minutes']:.1f} min. Dataset {synth_summary['root']} "
        f"(synth preset {synth_summary['preset']}). " + " ".join(p.demo.notes),
        "",
        "## Results (ADD(S) accuracy at 10 % of the diameter, %; GT boxes)",
        "",
    ]
    titles = {
        "test": "LineMod-like synthetic test split (one object per image, clutter behind)",
        "test_lmo": "LM-O-like synthetic test split (every object, tight clusters, occluders)",
        "lmo_real": "real LM-O test images (GT boxes)",
        "lmo_twin": "the synthetic twin of the real LM-O test images (same poses, room recipe)",
    }
    for split, report in reports.items():
        lines += [
            f"### {titles.get(split, split)}",
            "",
            "```",
            table(report, names),
            "```",
            "",
            f"Full report: [eval/{split}/report.md](eval/{split}/report.md)",
            "",
        ]
        if report.get("overlays"):
            lines += [f"![{split} overlay](eval/{split}/{report['overlays'][0]})", ""]
        if split in (result.get("refined_reports") or {}):
            lines += [
                "Refined with the object's mesh (`--refine`), beside the model-free poses and the true-depth oracle:",
                "",
                "```",
                refine_run.table(result["refined_reports"][split]),
                "```",
                "",
                f"Full report with the basin: [eval/{split}/refined.md](eval/{split}/refined.md)",
                "",
            ]
            if result.get("refined_sheet", {}).get(split):
                lines += [f"![{split} refined]({result['refined_sheet'][split]})", ""]
    if result.get("learning_curve"):
        lines += [
            "## Learning curve",
            "",
            "The heads refitted on nested random subsets of each object's training latents (n crops to "
            "train, n / 9 to validate), the autoencoder fixed; the last row is the run's own heads. "
            "AP(ADD(S)) %, then the median rotation error in degrees (CVML / codebook).",
            "",
            "```",
            learning_curve.table(result["learning_curve"]),
            "```",
            "",
            f"![learning curve]({learning_curve.CURVE_PNG})",
            "",
        ]
    agree = study["neighbour_agreement_k5"]
    lines += [
        "## Latent study",
        "",
        f"One autoencoder over objects {sorted(int(o) for o in study['per_object'])}; "
        f"t-SNE of {study['points']} test latents. Share of 5 nearest neighbours of the same object: "
        f"latent space {agree['object_latent']:.2f}, t-SNE plane {agree['object_tsne']:.2f}"
        + (
            f"; of the same genus: {agree['genus_latent']:.2f} / {agree['genus_tsne']:.2f}"
            if "genus_latent" in agree
            else ""
        )
        + ".",
        "",
        "![t-SNE](tsne.png)",
        "",
        "## The exported predictor on one test image",
        "",
        f"`cvml export` of this run, reloaded with `load_predictor` and run with `estimate_poses` on "
        f"scene {result['predict']['scene_id']} image {result['predict']['im_id']} with its GT boxes "
        "(GT green, estimate blue):",
        "",
        "![predict](predict_overlay.png)",
        "",
    ]
    if result.get("track"):
        lines += _track_section(result["track"], names)
    lines += [
        "## Stages",
        "",
        "| stage | seconds | reused | detail |",
        "|---|---:|---|---|",
    ]
    for row in log.rows:
        lines.append(
            f"| {row['stage']} | {row['seconds']:.1f} | {'yes' if row['reused'] else 'no'} | {row['detail']} |"
        )
    lines += [
        "",
        "Per-object training curves: `obj_*/ae/curves.png`, reconstructions `obj_*/ae/recon/`, "
        "heads `obj_*/heads/curves.png`.",
        "",
        f"`{summary_line(result)}`",
        "",
    ]
    return "\n".join(lines)


def _track_section(tracked: dict, names: dict) -> list[str]:
    """report.md's tracked sequence: per object the median errors, the jitter and the frames
    without a pose, then the strip of frames."""
    lines = [
        "## Poses in every frame",
        "",
        f"`cvml synth --sequence {tracked['frames']}` (a camera path through one room, the objects passing "
        "behind posts), then `cvml track` with the exported predictor, each frame's ground-truth visible "
        f"boxes and `--smooth`: {tracked['fps']} frames/s with the meshes drawn "
        "([track.mp4](track.mp4), rows in `track/poses.csv`). Jitter: the median of how far the estimated "
        "change between consecutive frames is from the true change.",
        "",
        "| object | rotation err. (deg) | translation err. (mm) | jitter rot. (deg) | jitter transl. (mm) | no pose |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for obj_id, v in tracked["per_object"].items():
        if v["rotation_error_deg_median"] is None:
            continue
        j = v["jitter"]
        lines.append(
            f"| {names.get(int(obj_id)) or f'obj {obj_id}'} | {v['rotation_error_deg_median']:.1f} | "
            f"{v['translation_error_mm_median']:.1f} | {j['rotation_deg'] or 0:.2f} | "
            f"{j['translation_mm'] or 0:.2f} | {v['missing_frames']} |"
        )
    lines.append("")
    if tracked.get("strip"):
        lines += [f"![tracked frames]({Path(tracked['strip']).name})", ""]
    return lines
