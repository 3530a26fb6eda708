"""The tracking targets on a synthetic sequence: --follow against the ground-truth box in every
frame, and --smooth against none (cvmljax.tracking.sequence.track_sequence on a data_prep.sequence scene).

For each of gt-box, gt-box+smooth, follow, follow+smooth (and with --refine the same four with
every pose refined with the sequence's meshes, cvmljax.pose.refine): per object the median rotation and
translation errors, the frame-to-frame jitter (track_seq.pose_jitter: how far the estimated change
between consecutive frames is from the true change), frames without a pose (and those among
them where the object is >= 30 % visible), and frames/s. Then the issue's two ratios:

    follow rotation error / gt-box rotation error     (target <= 1.2)
    smoothed jitter / raw jitter, per box policy      (target <= 0.5)

    python studies/track_accuracy.py --predictor runs/demo --frames 120 [--sequence DIR] [--refine]
        [--previous-pose] [--refine-set refine.FIELD=VALUE ...] [--follow-set follow.FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def _cell(value) -> str:
    if value is None:
        return f"{'-':>9s}"
    return f"{value:9.3f}" if isinstance(value, float) else f"{value:9d}"


def _ratio(a, b) -> str:
    return "-" if a is None or b is None or b == 0 else f"{a / b:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--predictor", required=True, help="a pose run directory or predictor folder")
    parser.add_argument("--sequence", help="a sequence root (cvml synth --sequence) to reuse; default: render one")
    parser.add_argument("--frames", type=int, default=120, help="frames of the sequence to render")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="where the runs go (default: a temporary folder)")
    parser.add_argument("--refine", action="store_true", help="also every run with the mesh refinement")
    parser.add_argument(
        "--previous-pose", action="store_true", help="refine from each track's previous pose as well (temporal prior)"
    )
    parser.add_argument(
        "--follow-set",
        action="append",
        default=[],
        metavar="follow.FIELD=VALUE",
        help="the followed runs' rule (cvmljax.tracking.boxes.FollowConfig), e.g. follow.max_size_drift=1.3",
    )
    parser.add_argument(
        "--refine-set",
        action="append",
        default=[],
        metavar="refine.FIELD=VALUE",
        help="the refinement's settings (cvmljax.pose.refine.RefineConfig), e.g. refine.box_margin_px=-1 "
        "refine.box_weight=0: the visible-box rule off on the ground-truth boxes too, as for followed ones",
    )
    parser.add_argument("--only", default="", help="comma-separated run names to do (default: all)")
    args = parser.parse_args()

    from cvmljax.pose import refine as refine_lib
    from cvmljax.serve import predictor as pred
    from cvmljax.tracking import boxes as track_boxes
    from cvmljax.tracking import sequence as track_seq
    from cvmljax.tracking import smooth as track_smooth

    work = Path(args.out or tempfile.mkdtemp(prefix="track_accuracy_"))
    root = Path(args.sequence) if args.sequence else work / "sequence"
    if not args.sequence:
        from data_prep import sequence

        start = time.perf_counter()
        made = sequence.generate_sequence(root, args.frames, seed=args.seed, workers=2, progress=False)
        print(f"sequence: {made['frames']} frames of objects {made['obj_ids']} in {time.perf_counter() - start:.0f} s")
    predictor = pred.load_predictor(args.predictor)
    follow_config = track_boxes.follow_with_overrides(track_boxes.FollowConfig(), *args.follow_set)
    refine_config = refine_lib.with_overrides(refine_lib.RefineConfig(), *args.refine_set)
    only = {n for n in args.only.split(",") if n}
    runs = {}
    for refine in (False, True) if args.refine else (False,):
        for name, follow, smooth in (
            ("gt-box", False, None),
            ("gt-box+smooth", False, track_smooth.SmoothConfig()),
            ("follow", True, None),
            ("follow+smooth", True, track_smooth.SmoothConfig()),
        ):
            name = name + ("+refine" if refine else "")
            if only and name not in only:
                continue
            runs[name] = track_seq.track_sequence(
                predictor,
                root,
                work / name,
                follow=follow,
                smooth=smooth,
                refine=refine,
                refine_config=refine_config,
                previous_pose=args.previous_pose,
                follow_config=follow_config,
                strip=0,
            )
    head = ("run", "obj", "rot med", "t med mm", "jit rot", "jit t mm", "no pose", "(>=30%)", "fps")
    print(f"{head[0]:22s} " + " ".join(f"{h:>9s}" for h in head[1:]))
    for name, report in runs.items():
        for obj_id, s in report["per_object"].items():
            j = s["jitter"]
            values = (s["rotation_error_deg_median"], s["translation_error_mm_median"], j["rotation_deg"])
            values += (j["translation_mm"], s["missing_frames"], s["missing_frames_visible"], report["fps"])
            print(f"{name:22s} {obj_id:9d} " + " ".join(_cell(v) for v in values))
        for event in report["summary"]["lost"]:
            print(f"{'':22s} lost: obj {event['obj_id']} from frame {event['frame']}: {event['reason']}")
    tags = ("", "+refine") if args.refine else ("",)
    four = ("gt-box", "gt-box+smooth", "follow", "follow+smooth")
    tags = [t for t in tags if all(n + t in runs for n in four)]  # the ratios need all four runs
    for obj_id, tag in [(o, t) for t in tags for o in runs[four[0] + t]["per_object"]]:

        def rot(name: str) -> float | None:
            return runs[name + tag]["per_object"][obj_id]["rotation_error_deg_median"]

        def jit(name: str, key: str) -> float | None:
            return runs[name + tag]["per_object"][obj_id]["jitter"][key]

        print(
            f"obj {obj_id}{tag}: follow / gt-box rotation error {_ratio(rot('follow'), rot('gt-box'))} "
            f"(both smoothed {_ratio(rot('follow+smooth'), rot('gt-box+smooth'))}); smoothed / raw jitter: "
            f"gt-box rotation {_ratio(jit('gt-box+smooth', 'rotation_deg'), jit('gt-box', 'rotation_deg'))}, "
            f"translation {_ratio(jit('gt-box+smooth', 'translation_mm'), jit('gt-box', 'translation_mm'))}; "
            f"follow rotation {_ratio(jit('follow+smooth', 'rotation_deg'), jit('follow', 'rotation_deg'))}, "
            f"translation {_ratio(jit('follow+smooth', 'translation_mm'), jit('follow', 'translation_mm'))}"
        )
    print(f"runs -> {work}")


if __name__ == "__main__":
    main()
