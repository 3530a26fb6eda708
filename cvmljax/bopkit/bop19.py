"""The BOP19 pose-estimation score (AR_MSSD, AR_MSPD, and AR_VSD given depth), as bop_toolkit.

What bop_toolkit does (scripts/eval_bop19_pose.py -> eval_calc_errors.py -> eval_calc_scores.py
with pose_matching.py and score.py; n_top = -1, visib_gt_min = -1), reproduced here:
- Targets: test_targets_bop19.json lists (scene, image, obj_id, inst_count). In each target
  image the inst_count most visible GT instances of each target object (sorted by visib_fract,
  decreasing, ties in GT order) are the valid GT, i.e. the targets; the other GT instances
  can neither count nor be matched.
- Estimates: per (scene, image, object) of the targets, the inst_count highest-scoring
  estimates (ties in file order); every other row of the results file is ignored.
- Errors of each kept estimate against every GT instance of its object in the image:
  MSSD / diameter (infinite when the centres are a diameter or more apart), MSPD x 640 /
  image width, VSD per tau (1 when the bounding-sphere projections do not overlap).
- Matching, per threshold: estimates by decreasing score each take the unmatched valid GT of
  lowest error below the threshold (strict `<`; ties to the first GT).
- Recall = matched valid GT over all valid GT of the dataset; AR_X = mean recall over X's
  thresholds (VSD: over all 10 taus x 10 thresholds); AR = mean(AR_VSD, AR_MSSD, AR_MSPD).

VSD needs depth renders of the estimated and GT poses and the test depth image; cvmljax never
imports a renderer, so `evaluate_bop19` takes the VSD error as a function (`vsd_error_fn`)
which the data_prep rendering side is to provide (not connected yet; LM-O here has no depth
images). Without it AR_VSD and AR are None.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop, bop_results, metrics
from cvmljax.core import images

MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)  # fractions of the diameter
MSPD_THRESHOLDS = np.arange(5, 51, 5)  # px at an image width of 640
VSD_TAUS = np.arange(0.05, 0.51, 0.05)  # misalignment tolerances, fractions of the diameter
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
VSD_DELTA_MM = 15.0  # visibility tolerance of VSD for LM-O (and most BOP datasets)
MAX_SYM_DISC_STEP = 0.01
REFERENCE_WIDTH = 640.0


class Bop19Error(ValueError):
    """Inputs that cannot be scored (missing GT for a target image, unknown object...)."""


@dataclass(frozen=True)
class PosePairs:
    """Estimate-vs-GT pose pairs of one object whose errors are needed: arrays of length M
    (ids int64, R (M, 3, 3), t (M, 3) mm, K (M, 3, 3) of the pair's image)."""

    obj_id: int
    scene_id: np.ndarray
    im_id: np.ndarray
    R_est: np.ndarray
    t_est: np.ndarray
    R_gt: np.ndarray
    t_gt: np.ndarray
    K: np.ndarray


# (pairs, diameter mm, taus) -> VSD errors (M, len(taus)) in [0, 1], computed with
# delta VSD_DELTA_MM and the 'step' cost from rendered depth (bop_toolkit pose_error.vsd).
VsdErrorFn = Callable[[PosePairs, float, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Bop19Scores:
    """BOP19 scores of one results file on one dataset split."""

    ar_mssd: float
    ar_mspd: float
    ar_vsd: float | None  # None: no VSD error function (no depth images / renderer)
    recall_mssd: np.ndarray  # (10,) recall per MSSD threshold
    recall_mspd: np.ndarray  # (10,) recall per MSPD threshold
    object_ar: dict  # "mssd"/"mspd" -> {obj_id: mean over thresholds of the object's recall}
    object_targets: dict  # obj_id -> number of targets (valid GT instances)
    targets_count: int  # valid GT instances of the dataset
    gt_count: int  # GT instances in the target images
    estimates_count: int  # estimates kept (top inst_count per target)
    results_count: int  # rows of the results file
    image_width: int  # px, for the MSPD scaling
    recall_vsd: np.ndarray | None = None  # (10 taus, 10 thresholds)

    @property
    def ar(self) -> float | None:
        """The BOP19 AR = mean(AR_VSD, AR_MSSD, AR_MSPD); None without AR_VSD."""
        if self.ar_vsd is None:
            return None
        return float(np.mean([self.ar_vsd, self.ar_mssd, self.ar_mspd]))

    def to_dict(self) -> dict:
        """JSON-ready summary (object ids as strings)."""
        return {
            "bop19_average_recall_mssd": self.ar_mssd,
            "bop19_average_recall_mspd": self.ar_mspd,
            "bop19_average_recall_vsd": self.ar_vsd,
            "bop19_average_recall": self.ar,
            "recall_mssd": self.recall_mssd.tolist(),
            "recall_mspd": self.recall_mspd.tolist(),
            "recall_vsd": None if self.recall_vsd is None else self.recall_vsd.tolist(),
            "mssd_thresholds": MSSD_THRESHOLDS.tolist(),
            "mspd_thresholds": MSPD_THRESHOLDS.tolist(),
            "object_ar_mssd": {str(k): v for k, v in self.object_ar["mssd"].items()},
            "object_ar_mspd": {str(k): v for k, v in self.object_ar["mspd"].items()},
            "object_targets": {str(k): v for k, v in self.object_targets.items()},
            "targets_count": self.targets_count,
            "gt_count": self.gt_count,
            "estimates_count": self.estimates_count,
            "results_count": self.results_count,
            "image_width": self.image_width,
        }

    def report(self, names: Mapping[int, str] | None = None) -> str:
        """A text report: AR values, then per object its targets and AR_MSSD / AR_MSPD."""
        names = metrics.LINEMOD_NAMES if names is None else names
        vsd = "n/a (needs depth images)" if self.ar_vsd is None else f"{self.ar_vsd:.6f}"
        lines = [
            f"AR_MSSD {self.ar_mssd:.6f}",
            f"AR_MSPD {self.ar_mspd:.6f}",
            f"AR_VSD  {vsd}",
            f"targets {self.targets_count}, estimates used {self.estimates_count} of "
            f"{self.results_count}, GT instances in target images {self.gt_count}",
            "",
            "| object | targets | AR_MSSD | AR_MSPD |",
            "|---|---:|---:|---:|",
        ]
        for obj_id in sorted(self.object_targets):
            lines.append(
                f"| {names.get(obj_id, f'obj {obj_id}')} ({obj_id}) | "
                f"{self.object_targets[obj_id]} | {self.object_ar['mssd'][obj_id]:.4f} | "
                f"{self.object_ar['mspd'][obj_id]:.4f} |"
            )
        return "\n".join(lines)


@dataclass
class _Group:
    """One (scene, image, object) target: its kept estimates (score order) and GT instances."""

    scene_id: int
    im_id: int
    obj_id: int
    est_rows: np.ndarray  # rows of the results, decreasing score
    gt_valid: np.ndarray  # (G,) bool over the image's GT instances of this object
    gt_rows: list = field(default_factory=list)  # (R, t, K) per GT instance of this object


def _targets_by_image(targets: Mapping[str, np.ndarray]) -> dict:
    out: dict = {}
    for s, im, o, c in zip(*(np.asarray(targets[k]).tolist() for k in ("scene_id", "im_id", "obj_id", "inst_count"))):
        out.setdefault((s, im), {})[o] = c  # a repeated target: the last one wins, as there
    return out


def _top_estimates(results: Mapping[str, np.ndarray], wanted: dict) -> dict:
    """(scene, im, obj) -> result rows, the inst_count best by score (ties in file order)."""
    keys = zip(results["scene_id"].tolist(), results["im_id"].tolist(), results["obj_id"].tolist())
    rows: dict = {}
    for i, key in enumerate(keys):
        if key in wanted:
            rows.setdefault(key, []).append(i)
    score = results["score"]
    out = {}
    for key, r in rows.items():
        r = np.array(r, np.int64)
        order = np.argsort(-score[r], kind="stable")
        out[key] = r[order][: wanted[key]]
    return out


def _build_groups(
    dataset: bop.BopDataset, targets: Mapping[str, np.ndarray], results: Mapping[str, np.ndarray]
) -> tuple[list, int]:
    by_image = _targets_by_image(targets)
    wanted = {(s, im, o): c for (s, im), objs in by_image.items() for o, c in objs.items()}
    top = _top_estimates(results, wanted)
    groups, gt_count = [], 0
    for (scene_id, im_id), objs in sorted(by_image.items()):
        scene = dataset.scenes.get(scene_id)
        if scene is None:
            raise Bop19Error(
                f"targets list scene {scene_id}, which the dataset split {dataset.root / dataset.split} does not have"
            )
        if im_id not in scene.gt:
            raise Bop19Error(f"{scene.path / 'scene_gt.json'}: no GT for target im_id {im_id}")
        im_gt, im_info = scene.gt[im_id], scene.gt_info[im_id]
        K = scene.camera[im_id].K
        gt_count += len(im_gt)
        # visib_gt_min = -1: the inst_count most visible instances of each target object.
        order = sorted(range(len(im_gt)), key=lambda g: im_info[g].visib_fract, reverse=True)
        to_add = dict(objs)
        valid = [False] * len(im_gt)
        for g in order:
            o = im_gt[g].obj_id
            if to_add.get(o, 0) > 0:
                valid[g] = True
                to_add[o] -= 1
        for obj_id in sorted(objs):
            gts = [g for g in range(len(im_gt)) if im_gt[g].obj_id == obj_id]
            groups.append(
                _Group(
                    scene_id=scene_id,
                    im_id=im_id,
                    obj_id=obj_id,
                    est_rows=top.get((scene_id, im_id, obj_id), np.zeros(0, np.int64)),
                    gt_valid=np.array([valid[g] for g in gts], bool),
                    gt_rows=[(im_gt[g].cam_R_m2c, im_gt[g].cam_t_m2c, K) for g in gts],
                )
            )
    return groups, gt_count


def _pairs_by_object(groups: list, results: Mapping[str, np.ndarray]) -> dict:
    """obj_id -> (PosePairs, [(group index, est position, gt position)])."""
    found: dict = {}
    for gi, g in enumerate(groups):
        for e, row in enumerate(g.est_rows.tolist()):
            for k, (R_g, t_g, K) in enumerate(g.gt_rows):
                found.setdefault(g.obj_id, []).append((gi, e, k, row, R_g, t_g, K, g.scene_id, g.im_id))
    out = {}
    for obj_id, items in found.items():
        rows = np.array([it[3] for it in items], np.int64)
        pairs = PosePairs(
            obj_id=obj_id,
            scene_id=np.array([it[7] for it in items], np.int64),
            im_id=np.array([it[8] for it in items], np.int64),
            R_est=results["R"][rows],
            t_est=results["t"][rows],
            R_gt=np.stack([it[4] for it in items]),
            t_gt=np.stack([it[5] for it in items]),
            K=np.stack([it[6] for it in items]),
        )
        out[obj_id] = (pairs, [(it[0], it[1], it[2]) for it in items])
    return out


def _match_recalls(groups: list, errors: list, thresholds: np.ndarray):
    """Greedy matching per threshold (pose_matching.match_poses): matched valid GT counts,
    total and per object, (T,) and {obj_id: (T,)}."""
    tps = np.zeros(len(thresholds), np.int64)
    obj_tps: dict = {}
    for g, err in zip(groups, errors):  # err (E, G): estimates in decreasing score order
        counts = obj_tps.setdefault(g.obj_id, np.zeros(len(thresholds), np.int64))
        if err.size == 0 or not g.gt_valid.any():
            continue
        if err.shape[0] == 1:  # one estimate: matched iff some valid GT is below threshold
            hit = np.any(err[0, g.gt_valid][:, None] < thresholds[None, :], axis=0)
            tps += hit
            counts += hit
            continue
        for ti, th in enumerate(thresholds):
            free = g.gt_valid.copy()
            for e in range(err.shape[0]):
                cand = np.where(free & (err[e] < th), err[e], np.inf)
                best = int(np.argmin(cand))
                if np.isfinite(cand[best]):
                    free[best] = False
                    tps[ti] += 1
                    counts[ti] += 1
    return tps, obj_tps


def _group_errors(groups: list, pair_map: dict, values: dict) -> list:
    """Scatter per-pair errors into one (E, G) matrix per group (inf where no pair)."""
    errors = [np.full((len(g.est_rows), len(g.gt_rows)), np.inf) for g in groups]
    for obj_id, (_, where) in pair_map.items():
        for (gi, e, k), v in zip(where, values[obj_id]):
            errors[gi][e, k] = v
    return errors


def evaluate_bop19(
    dataset: bop.BopDataset,
    results: Mapping[str, np.ndarray],
    targets: Mapping[str, np.ndarray],
    model_points: Mapping[int, np.ndarray],
    models_info: Mapping[int, bop.ModelInfo],
    image_width: int,
    *,
    vsd_error_fn: VsdErrorFn | None = None,
) -> Bop19Scores:
    """Score BOP19 `results` (bop_results.load_results_csv arrays) on `dataset` (bop.load_dataset)
    with `targets` (bop.load_test_targets), models_eval points and models_info (diameters,
    symmetries), and the image width (px) that scales MSPD. See the module docstring."""
    groups, gt_count = _build_groups(dataset, targets, results)
    pair_map = _pairs_by_object(groups, results)
    mssd, mspd, vsd = {}, {}, {}
    for obj_id, (p, _) in pair_map.items():
        if obj_id not in models_info or obj_id not in model_points:
            raise Bop19Error(f"obj_id {obj_id}: no models_info entry or model points to score it")
        info = models_info[obj_id]
        syms = metrics.symmetry_transformations(info, MAX_SYM_DISC_STEP)
        pts = model_points[obj_id]
        near = np.linalg.norm(p.t_est - p.t_gt, axis=1) < info.diameter
        e = np.full(len(near), np.inf)
        if near.any():
            e[near] = metrics.mssd(pts, p.R_est[near], p.t_est[near], p.R_gt[near], p.t_gt[near], syms)
        mssd[obj_id] = e / float(info.diameter)
        mspd[obj_id] = metrics.mspd(pts, p.R_est, p.t_est, p.R_gt, p.t_gt, p.K, syms) * (REFERENCE_WIDTH / image_width)
        if vsd_error_fn is not None:
            vsd[obj_id] = _vsd_errors(p, info.diameter, vsd_error_fn)
    valid_obj = [(g.obj_id, int(g.gt_valid.sum())) for g in groups]
    object_targets: dict = {}
    for o, c in valid_obj:
        object_targets[o] = object_targets.get(o, 0) + c
    targets_count = sum(object_targets.values())
    object_targets = {o: c for o, c in object_targets.items() if c > 0}

    def recalls(values: dict, thresholds: np.ndarray):
        tps, obj_tps = _match_recalls(groups, _group_errors(groups, pair_map, values), thresholds)
        recall = tps / targets_count if targets_count else np.zeros(len(thresholds))
        per_obj = {o: float(np.mean(obj_tps.get(o, 0) / c)) for o, c in object_targets.items()}
        return recall, per_obj

    recall_mssd, obj_mssd = recalls(mssd, MSSD_THRESHOLDS)
    recall_mspd, obj_mspd = recalls(mspd, MSPD_THRESHOLDS)
    recall_vsd = None
    if vsd_error_fn is not None:
        recall_vsd = np.stack(
            [recalls({o: v[:, i] for o, v in vsd.items()}, VSD_THRESHOLDS)[0] for i in range(len(VSD_TAUS))]
        )
    return Bop19Scores(
        ar_mssd=float(np.mean(recall_mssd)),
        ar_mspd=float(np.mean(recall_mspd)),
        ar_vsd=None if recall_vsd is None else float(np.mean(recall_vsd)),
        recall_mssd=recall_mssd,
        recall_mspd=recall_mspd,
        recall_vsd=recall_vsd,
        object_ar={"mssd": obj_mssd, "mspd": obj_mspd},
        object_targets=object_targets,
        targets_count=targets_count,
        gt_count=gt_count,
        estimates_count=int(sum(len(g.est_rows) for g in groups)),
        results_count=int(len(results["score"])),
        image_width=int(image_width),
    )


def _vsd_errors(p: PosePairs, diameter: float, vsd_error_fn: VsdErrorFn) -> np.ndarray:
    # bop_toolkit skips rendering (error 1) when the bounding-sphere projections miss.
    radius = 0.5 * diameter
    z_e, z_g = p.t_est[:, 2], p.t_gt[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.linalg.norm(p.t_est[:, :2] / z_e[:, None] - p.t_gt[:, :2] / z_g[:, None], axis=1)
        overlap = (z_e != 0) & (z_g != 0) & (dist < radius * (1.0 / z_e + 1.0 / z_g))
    out = np.ones((len(z_e), len(VSD_TAUS)))
    if overlap.any():
        sub = PosePairs(
            obj_id=p.obj_id,
            scene_id=p.scene_id[overlap],
            im_id=p.im_id[overlap],
            R_est=p.R_est[overlap],
            t_est=p.t_est[overlap],
            R_gt=p.R_gt[overlap],
            t_gt=p.t_gt[overlap],
            K=p.K[overlap],
        )
        got = np.asarray(vsd_error_fn(sub, float(diameter), VSD_TAUS), np.float64)
        if got.shape != (int(overlap.sum()), len(VSD_TAUS)):
            raise Bop19Error(
                f"vsd_error_fn returned shape {got.shape}, expected ({int(overlap.sum())}, {len(VSD_TAUS)})"
            )
        out[overlap] = got
    return out


def image_width_of(root: Path, dataset: bop.BopDataset) -> int:
    """The dataset's image width (px): root/camera.json "width", else the first image found."""
    camera = root / "camera.json"
    if camera.is_file():
        with open(camera, encoding="utf-8") as f:
            info = json.load(f)
        width = info.get("width") if isinstance(info, dict) else None
        if isinstance(width, (int, float)) and width > 0 and math.isfinite(width):
            return int(width)
        raise Bop19Error(f"{camera}: expected a positive 'width' (px), got {width!r}")
    for scene_id, scene in sorted(dataset.scenes.items()):
        for im_id in sorted(scene.camera):
            for kind in ("rgb", "gray"):
                try:
                    path = dataset.image_path(scene_id, im_id, kind)
                except bop.BopFormatError:
                    continue
                try:
                    return int(images.read_rgb(path, allow_gray=True).shape[1])
                except images.ImageError:
                    continue
    raise Bop19Error(
        f"{camera}: not found, and no image of {dataset.root / dataset.split} to "
        "read the width from; MSPD needs the image width"
    )


def evaluate_results_file(
    bop_root,
    results_csv,
    split: str = "test",
    targets_filename: str = "test_targets_bop19.json",
    vsd_error_fn: VsdErrorFn | None = None,
) -> Bop19Scores:
    """Score a BOP19 results CSV against the GT of BOP dataset `bop_root`/`split`, with the
    meshes of bop.eval_models_dir (models_eval/, or models/ where it has none, as synthetic data)."""
    root = Path(bop_root)
    results = bop_results.load_results_csv(results_csv)
    targets_path = Path(targets_filename)
    if not targets_path.is_absolute() and not targets_path.is_file():
        targets_path = root / targets_filename
    targets = bop.load_test_targets(targets_path)
    scene_ids = sorted(set(targets["scene_id"].tolist()))
    dataset = bop.load_dataset(root, split, scene_ids=scene_ids)
    models_dir = bop.eval_models_dir(root)
    info_path = models_dir / "models_info.json"
    models_info = bop.load_models_info(info_path)
    obj_ids = sorted(set(targets["obj_id"].tolist()))
    missing = [o for o in obj_ids if o not in models_info]
    if missing:
        raise Bop19Error(f"{info_path}: no entry for target obj_id(s) {missing}")
    points = {o: bop.load_model_points(models_dir, o) for o in obj_ids}
    return evaluate_bop19(
        dataset, results, targets, points, models_info, image_width_of(root, dataset), vsd_error_fn=vsd_error_fn
    )
