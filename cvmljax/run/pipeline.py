"""A pose run's last stages: the heads fitted on the latents (and their copies) and the poses
of a split estimated with them, files to files; the run's layout is cvmljax.run.run_layout, its
earlier stages cvmljax.run.ae_latents and cvmljax.run.heads_copies."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cvmljax.core import atomic, stages
from cvmljax.pose import codebook, heads, knn, readout
from cvmljax.pose.readout import READOUTS, Heads, SplitPoses
from cvmljax.run.ae_latents import load_latents
from cvmljax.run.heads_copies import (
    COPIES_RECORD,
    depth_rows,
    encode_heads_copies,
    encode_translation_copies,
    heads_copies_arrays,
)
from cvmljax.run.run_layout import PipelineError, heads_dir, latents_path, load_npz, obj_dir, poses_path, read_run

_HEADS_VERSION = 1


_POSES_VERSION = 1


def _train_latents_split(run_dir, obj_id: int, train_split: str | None) -> str:
    if train_split:
        return train_split
    if read_run(run_dir).get("train_split"):
        return str(read_run(run_dir)["train_split"])
    folder = obj_dir(run_dir, obj_id) / "latents"
    candidates = []
    for p in sorted(folder.glob("*.npz")):
        with np.load(p, allow_pickle=False) as z:
            if "is_val" in z.files:
                candidates.append(p.stem)
    if len(candidates) != 1:
        raise PipelineError(
            f"{folder}: expected exactly one training-split latents file (with a "
            f"validation split), found {candidates or 'none'}; name the training split"
        )
    return candidates[0]


def _heads_curves(path: Path, rot_hist: dict, cen_hist: dict, knn_errors: np.ndarray, k: int) -> None:
    from cvmljax.viz import plots

    plt = plots.plt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, hist, title, unit in (
        (axes[0], rot_hist, "rotation MLP", "mean |R - R_gt|"),
        (axes[1], cen_hist, "centre MLP", "mean |c - c_gt| px"),
    ):
        epochs = np.arange(1, len(hist["train_loss"]) + 1)
        ax.plot(epochs, hist["train_loss"], label="train")
        ax.plot(epochs, hist["val_loss"], label="validation")
        ax.axvline(hist["best_epoch"] + 1, color="k", linestyle=":", label=f"best epoch {hist['best_epoch'] + 1}")
        ax.set(xlabel="epoch", ylabel=unit, title=title, yscale="log")
        ax.legend(fontsize=7)
    ks = np.arange(1, len(knn_errors) + 1)
    axes[2].plot(ks, knn_errors, marker="o")
    axes[2].axvline(k, color="k", linestyle=":", label=f"K = {k}")
    axes[2].set(xlabel="K", ylabel="validation translation MAE (mm)", title="depth KNN")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    plots.save_figure_atomic(fig, path)


HEADS_FILES = ("heads_config.json", "rotation.npz", "centre.npz", "knn.npz", "codebook.npz", "history.npz")


def train_heads(
    run_dir,
    obj_id: int,
    heads_cfg,
    *,
    train_split: str | None = None,
    seed: int = 0,
    progress: bool = False,
    force: bool = False,
    knn_splits: tuple[str, ...] = (),
) -> Path:
    """Fit the rotation MLP, centre MLP, depth KNN and AAE codebook on the training latents.

    Train/validation rows are the autoencoder's own split (`is_val` of the latents file).
    heads_cfg: cvmljax.pose.heads.HeadsConfig (symmetry_aware takes the object's symmetries from
    models_info.json). K of the KNN: 1..min(19, N_train), by the validation translation MAE
    (docs/method.md, Heads and KNN). knn_splits: other encoded splits of the object (crops with GT
    poses, e.g. more renders) whose crops, and their translation copies, the depth KNN holds as well
    (more neighbours; the MLPs, the codebook and the choice of K stay on the training split).
    Writes RUN_DIR/obj/heads/; skipped when it is current. Returns the folder.
    """
    split = _train_latents_split(run_dir, obj_id, train_split)
    lat_path = latents_path(run_dir, obj_id, split)
    if not lat_path.is_file():
        raise PipelineError(f"{lat_path}: no training latents; run cvml encode for split {split!r} first")
    folder = heads_dir(run_dir, obj_id)
    config = heads.config_dict(heads_cfg)
    for name in ("augmented_copies", "augmented_background_prob", "augmented_translation", "augmented_occluded_copies"):
        if not config[name]:
            del config[name]  # heads fitted before the option stay current
    record = {
        "stage": "train_heads",
        "version": _HEADS_VERSION,
        "obj_id": int(obj_id),
        "split": split,
        "latents": stages.sha256_file(lat_path),
        "heads": config,
        "seed": int(seed),
    }
    copy_paths = encode_heads_copies(run_dir, obj_id, split, heads_cfg, seed)
    for name, path in copy_paths.items():
        record[COPIES_RECORD[name]] = stages.sha256_file(path)
    knn_splits = tuple(dict.fromkeys(knn_splits))
    if split in knn_splits:
        raise PipelineError(f"knn split {split!r}: is the training split itself; name other encoded splits")
    extra_copies = {}
    for extra in knn_splits:
        extra_path = latents_path(run_dir, obj_id, extra)
        if not extra_path.is_file():
            raise PipelineError(f"{extra_path}: no latents of knn split {extra!r}; run cvml encode for it first")
        extra_copies[extra] = encode_translation_copies(run_dir, obj_id, extra, heads_cfg, seed)
        record.setdefault("knn_splits", {})[extra] = {
            "latents": stages.sha256_file(extra_path),
            **{COPIES_RECORD[n]: stages.sha256_file(p) for n, p in extra_copies[extra].items()},
        }
    marker = folder / "heads_config.json"
    if not force and stages.stage_is_current(marker, record) and all((folder / f).is_file() for f in HEADS_FILES):
        return folder
    # Read only when the heads are fitted: a current stage needs the copies' digest, not the copies.
    copies = heads_copies_arrays(copy_paths)
    lat = load_latents(run_dir, obj_id, split)
    if lat.is_val is None:
        raise PipelineError(
            f"{lat_path}: has no validation split (is_val); encode a training split "
            f"(shards with targets) to train heads on"
        )
    tr, va = ~lat.is_val, lat.is_val
    if tr.sum() < 1 or va.sum() < 1:
        raise PipelineError(
            f"{lat_path}: {int(tr.sum())} training and {int(va.sum())} validation latents; both need at least one"
        )
    fitted = readout.fit_heads(
        lat,
        tr,
        va,
        heads_cfg,
        obj_id=obj_id,
        seed=seed,
        progress=progress,
        extra_depth_rows=tuple(depth_rows(run_dir, obj_id, e, paths) for e, paths in extra_copies.items()),
        **copies,
    )
    rot_hist, cen_hist, knn_errors = fitted.rotation_history, fitted.centre_history, fitted.knn_errors
    fit = fitted.heads

    folder.mkdir(parents=True, exist_ok=True)
    meta = {"obj_id": int(obj_id), "train_split": split, "heads": heads.config_dict(heads_cfg)}
    heads.save_head(folder / "rotation.npz", fit.rotation, {**meta, "best_val_loss": rot_hist["best_val_loss"]})
    heads.save_head(folder / "centre.npz", fit.centre, {**meta, "best_val_loss": cen_hist["best_val_loss"]})
    fit.depth.save(folder / "knn.npz")
    codebook.save_codebook(folder / "codebook.npz", fit.codebook)
    atomic.write_npz(
        folder / "history.npz",
        {
            **{f"rotation_{k}": np.asarray(rot_hist[k]) for k in ("train_loss", "val_loss", "lr")},
            **{f"centre_{k}": np.asarray(cen_hist[k]) for k in ("train_loss", "val_loss", "lr")},
            "knn_val_mae_mm": knn_errors,
            "mean_rotation": fit.mean_rotation,
        },
    )
    _heads_curves(folder / "curves.png", rot_hist, cen_hist, knn_errors, fit.depth.k)
    summary = {
        **meta,
        "seed": int(seed),
        "n_train": int(tr.sum()),
        "n_val": int(va.sum()),
        "augmented_copies": int(heads_cfg.augmented_copies),
        "augmented_background_prob": float(heads_cfg.augmented_background_prob),
        "augmented_translation": bool(heads_cfg.augmented_translation),
        "augmented_occluded_copies": int(heads_cfg.augmented_occluded_copies),
        "image_size": int(lat.info["image_size"]),
        "latent_dim": int(lat.mu.shape[1]),
        "K_train": fit.K_train.tolist(),
        "cameras_in_training": int(len(np.unique(lat.meta["K"][tr].reshape(-1, 9), axis=0))),
        "symmetry_rotations": 0 if fitted.symmetries is None else int(len(fitted.symmetries)),
        "rotation": {k: rot_hist[k] for k in ("best_epoch", "best_val_loss", "epochs", "stopped_early")},
        "centre": {k: cen_hist[k] for k in ("best_epoch", "best_val_loss", "epochs", "stopped_early")},
        "knn": {
            "k": fit.depth.k,
            "k_max": len(knn_errors),
            "val_translation_mae_mm": knn_errors.tolist(),
            "rows": int(len(fit.depth.features)),
            "extra_splits": list(knn_splits),
        },
    }
    atomic.write_json(marker, summary)
    stages.write_stage(marker, record)
    return folder


def load_heads(run_dir, obj_id: int) -> Heads:
    folder = heads_dir(run_dir, obj_id)
    missing = [f for f in HEADS_FILES if not (folder / f).is_file()]
    if missing:
        raise PipelineError(f"{folder}: missing {missing}; run cvml train-heads first")
    cfg = json.loads((folder / "heads_config.json").read_text())
    rotation, _ = heads.load_head(folder / "rotation.npz")
    centre, _ = heads.load_head(folder / "centre.npz")
    history = load_npz(folder / "history.npz", "heads history")
    return Heads(
        rotation=rotation,
        centre=centre,
        depth=knn.KnnDepthModel.load(folder / "knn.npz"),
        codebook=codebook.load_codebook(folder / "codebook.npz"),
        K_train=np.asarray(cfg["K_train"], np.float64),
        mean_rotation=history["mean_rotation"],
        config=cfg,
    )


def predict_split(run_dir, obj_id: int, split: str, *, seed: int = 0, force: bool = False) -> SplitPoses:
    """Poses of every read-out for a split's latents -> RUN_DIR/obj/poses/<split>.npz (cached).

    Read-outs: "cvml" (rotation MLP), "codebook" (AAE-style cosine codebook), "chance" (uniform
    random rotations, seeded), "mean_rotation" (the training rotations' mean); all with the
    same translation (centre MLP + KNN depth scaled by the test/train camera ratio, Eq. 5-6).
    """
    out = poses_path(run_dir, obj_id, split)
    lat_path = latents_path(run_dir, obj_id, split)
    if not lat_path.is_file():
        raise PipelineError(f"{lat_path}: no latents for split {split!r}; run cvml encode first")
    marker = heads_dir(run_dir, obj_id) / "heads_config.json"
    if not marker.is_file():
        raise PipelineError(f"{marker}: no heads; run cvml train-heads first")
    record = {
        "stage": "predict",
        "version": _POSES_VERSION,
        "obj_id": int(obj_id),
        "split": split,
        "latents": stages.sha256_file(lat_path),
        "seed": int(seed),
        "heads": stages.sha256_file(stages.stage_path(marker))
        if stages.stage_path(marker).is_file()
        else stages.sha256_file(marker),
    }
    latents = load_latents(run_dir, obj_id, split)
    if not force and stages.stage_is_current(out, record):
        z = load_npz(out, "poses")
        R = {name: z[f"R_{name}"] for name in READOUTS}
        return SplitPoses(obj_id=int(obj_id), split=split, R=R, t=z["t"], meta=latents.meta, info=latents.info)
    poses = readout.estimate_poses(latents, load_heads(run_dir, obj_id), obj_id, split, seed)
    atomic.write_npz(
        out,
        {
            **{f"R_{name}": poses.R[name] for name in READOUTS},
            "t": poses.t,
            "scene_id": latents.meta["scene_id"],
            "im_id": latents.meta["im_id"],
            "inst_idx": latents.meta["inst_idx"],
        },
    )
    stages.write_stage(out, record)
    return poses


def pose_results(poses: list[SplitPoses], readout: str) -> dict:
    """BOP results arrays (cvmljax.bopkit.bop_results.write_results_csv) of one read-out over several objects.

    score: the detector's where the crops came from detections, else 1; time -1 (unknown).
    """
    if readout not in READOUTS:
        raise PipelineError(f"unknown read-out {readout!r} (known: {READOUTS})")
    cat = lambda key: np.concatenate([p.meta[key] for p in poses]) if poses else np.zeros(0)  # noqa: E731
    score = cat("det_score").astype(np.float64)
    return {
        "scene_id": cat("scene_id").astype(np.int64),
        "im_id": cat("im_id").astype(np.int64),
        "obj_id": cat("obj_id").astype(np.int64),
        "score": np.where(np.isfinite(score), score, 1.0),
        "R": np.concatenate([p.R[readout] for p in poses]) if poses else np.zeros((0, 3, 3)),
        "t": np.concatenate([p.t for p in poses]) if poses else np.zeros((0, 3)),
        "time": -np.ones(len(score)),
    }
