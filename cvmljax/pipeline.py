"""Stage functions over a pose run: autoencoder -> latents -> heads -> poses (files to files).

The pose-run layout (notes/interfaces.md, "the pose run layout"):

    RUN_DIR/run.json                      objects, dataset root, shard dirs, presets, versions
    RUN_DIR/obj_%06d/ae/                  cvmljax.train run directory of the object's autoencoder
    RUN_DIR/obj_%06d/latents/<split>.npz  mu (N, L) float32 + the shard metadata used downstream
    RUN_DIR/obj_%06d/heads/               heads_config.json, rotation.npz, centre.npz, knn.npz,
                                          codebook.npz, history.npz, curves.png
    RUN_DIR/obj_%06d/poses/<split>.npz    the estimated poses of every read-out (this module)
    RUN_DIR/eval/<split>/                 reports (cvmljax.evaluate)

Every stage writes its outputs atomically and, last, a small `<output>.stage.json` holding a
fingerprint of its inputs (file contents, or a shard folder's manifest, which already digests
its samples) and of its config. A stage whose outputs exist with a matching fingerprint is
skipped; a changed input or config redoes it. Same inputs and seeds -> the same files.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvmljax import atomic, bop, geometry, shards

RUN_JSON = "run.json"
STAGE_SUFFIX = ".stage.json"
# The rotation read-outs compared in every report; all share one translation estimate.
READOUTS = ("cvml", "codebook", "chance", "mean_rotation")
_LATENTS_VERSION = 1
_HEADS_VERSION = 1
_POSES_VERSION = 1


class PipelineError(ValueError):
    """A stage that cannot run on what is in the run directory, in one line naming the file."""


# ---------------------------------------------------------------------------------- layout


def obj_dir(run_dir, obj_id: int) -> Path:
    return Path(run_dir) / f"obj_{int(obj_id):06d}"


def ae_dir(run_dir, obj_id: int) -> Path:
    return obj_dir(run_dir, obj_id) / "ae"


def latents_path(run_dir, obj_id: int, split: str) -> Path:
    return obj_dir(run_dir, obj_id) / "latents" / f"{split}.npz"


def heads_dir(run_dir, obj_id: int) -> Path:
    return obj_dir(run_dir, obj_id) / "heads"


def poses_path(run_dir, obj_id: int, split: str) -> Path:
    return obj_dir(run_dir, obj_id) / "poses" / f"{split}.npz"


def eval_dir(run_dir, split: str) -> Path:
    return Path(run_dir) / "eval" / split


def run_objects(run_dir) -> list[int]:
    """The object ids of a run: run.json's "objects", else every obj_%06d folder present."""
    info = read_run(run_dir)
    if info.get("objects"):
        return sorted(int(o) for o in info["objects"])
    found = []
    for p in sorted(Path(run_dir).glob("obj_*")):
        try:
            found.append(int(p.name[4:]))
        except ValueError:
            continue
    return found


def read_run(run_dir) -> dict:
    """RUN_DIR/run.json as a dict ({} when absent)."""
    path = Path(run_dir) / RUN_JSON
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise PipelineError(f"{path}: not valid JSON ({err})") from None


def _versions() -> dict:
    from importlib import metadata

    out = {}
    for name in ("jax", "flax", "optax", "orbax-checkpoint", "numpy", "scikit-learn"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def update_run(run_dir, **fields) -> dict:
    """Merge fields into RUN_DIR/run.json (dicts merged one level deep), atomically; returns it.

    Known fields: objects (list of ids), dataset_root, train_split, shard_dirs
    ({split: {obj_id: folder}}), ae_preset, heads_preset; versions is refreshed on every write.
    """
    run_dir = Path(run_dir)
    info = read_run(run_dir)
    for key, value in fields.items():
        if isinstance(value, dict) and isinstance(info.get(key), dict):
            merged = dict(info[key])
            for k, v in value.items():
                merged[str(k)] = ({**merged[str(k)], **{str(a): b for a, b in v.items()}}
                                  if isinstance(v, dict) and isinstance(merged.get(str(k)), dict) else v)
            info[key] = merged
        else:
            info[key] = value
    if "objects" in info:
        info["objects"] = sorted({int(o) for o in info["objects"]})
    info["versions"] = _versions()
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic.write_json(run_dir / RUN_JSON, info)
    return info


# ------------------------------------------------------------------------ files and records


def load_npz(path, what: str) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: no {what} (run the stage that writes it first)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise PipelineError(f"{path}: cannot read {what} ({err})") from None


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sha256_tree(folder) -> str:
    """Digest of every file under a folder: relative paths and contents, in sorted order."""
    folder = Path(folder)
    h = hashlib.sha256()
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(folder)).encode() + b"\0" + sha256_file(p).encode())
    return h.hexdigest()


def fingerprint(record: dict) -> str:
    return hashlib.sha256(json.dumps(record, sort_keys=True, default=str).encode()).hexdigest()


def _stage_path(output: Path) -> Path:
    return output.with_name(output.name + STAGE_SUFFIX)


def stage_is_current(output, record: dict) -> bool:
    """True when `output` exists and its stage record holds the fingerprint of `record`."""
    output = Path(output)
    stage = _stage_path(output)
    if not output.exists() or not stage.is_file():
        return False
    try:
        return json.loads(stage.read_text()).get("fingerprint") == fingerprint(record)
    except json.JSONDecodeError:
        return False


def write_stage(output: Path, record: dict) -> None:
    """Record `record`'s fingerprint beside output (read by stage_is_current); write it last."""
    atomic.write_json(_stage_path(Path(output)), {"fingerprint": fingerprint(record), "inputs": record})


# ---------------------------------------------------------------------------- autoencoder


def _ae_fingerprint(run_dir, obj_id: int, which: str) -> dict:
    folder = ae_dir(run_dir, obj_id)
    ckpt = folder / "checkpoints" / which
    if not (folder / "config.json").is_file() or not ckpt.is_dir():
        raise PipelineError(f"{folder}: no trained autoencoder (config.json and checkpoints/{which}); "
                            f"train it first (cvml train-ae SHARD_DIR --out {folder})")
    return {"config": sha256_file(folder / "config.json"), "checkpoint": sha256_tree(ckpt), "which": which}


def ae_config_of(run_dir, obj_id: int):
    """The AEConfig of the object's autoencoder (RUN_DIR/obj/ae/config.json)."""
    from cvmljax import checkpoint

    return checkpoint.read_config(ae_dir(run_dir, obj_id))


def train_ae(run_dir, obj_id: int, shard_dir, ae_cfg, *, progress: bool = False, max_steps: int | None = None):
    """Train (or resume, or find finished) the object's autoencoder in RUN_DIR/obj/ae.

    The same train/validation split as `cvml train-ae` (ShardSet.split with the config's seed
    and val_fraction), so the heads later see the very crops the AE did not train on as
    validation. Returns cvmljax.train.TrainResult.
    """
    from cvmljax import train

    data = shards.open_shards(shard_dir)
    if data.image_size != ae_cfg.model.image_size:
        raise PipelineError(f"{shard_dir}: crops are {data.image_size} px, the AE config has "
                            f"model.image_size={ae_cfg.model.image_size}")
    train_idx, val_idx = data.split(seed=ae_cfg.train.seed, val_fraction=ae_cfg.train.val_fraction)
    update_run(run_dir, objects=sorted(set(read_run(run_dir).get("objects", [])) | {int(obj_id)}),
               ae={str(int(obj_id)): {"shard_dir": str(Path(shard_dir).resolve()), "arch": ae_cfg.model.arch,
                                      "image_size": ae_cfg.model.image_size}})
    return train.train_autoencoder(ae_cfg, train.Subset(data, train_idx), train.Subset(data, val_idx),
                                   ae_dir(run_dir, obj_id), resume=True, progress=progress,
                                   max_steps=max_steps)


# -------------------------------------------------------------------------------- latents


def encode_split(run_dir, obj_id: int, shard_dir, split_name: str, *, which: str = "best",
                 batch_size: int = 256, force: bool = False) -> Path:
    """Encode a shard folder's crops with the object's frozen AE -> RUN_DIR/obj/latents/<split>.npz.

    The npz (cvmljax.encode.save_latents) holds mu (N, L) float32, every shard metadata field
    (cvmljax.shards.META_FIELDS), `row` (shard row of each latent) and, for training splits,
    `is_val` (the AE's validation rows); <split>.json beside it the split, shard folder,
    dataset, source root, targets file and image size.
    Skipped when the file exists for the same checkpoint, shard folder and options.
    """
    shard_dir = Path(shard_dir)
    out = latents_path(run_dir, obj_id, split_name)
    data = shards.open_shards(shard_dir)
    manifest_digest = sha256_file(shard_dir / shards.MANIFEST)
    record = {"stage": "encode", "version": _LATENTS_VERSION, "obj_id": int(obj_id), "split": split_name,
              "shards": manifest_digest, "ae": _ae_fingerprint(run_dir, obj_id, which)}
    if not force and stage_is_current(out, record):
        return out
    from cvmljax import checkpoint, encode

    objs = np.unique(data.meta["obj_id"])
    if objs.tolist() != [int(obj_id)]:
        raise PipelineError(f"{shard_dir}: holds object(s) {objs.tolist()}, expected only {int(obj_id)}")
    model, cfg = checkpoint.load_autoencoder(ae_dir(run_dir, obj_id), which=which)
    if data.image_size != cfg.model.image_size:
        raise PipelineError(f"{shard_dir}: crops are {data.image_size} px, the autoencoder in "
                            f"{ae_dir(run_dir, obj_id)} takes {cfg.model.image_size} px")
    mu = encode.encode_shards(model, data.crops, batch_size)
    arrays = {"row": np.arange(len(data), dtype=np.int64)}
    arrays.update({k: np.asarray(v) for k, v in data.meta.items()})
    if data.targets is not None:
        _, val_idx = data.split(seed=cfg.train.seed, val_fraction=cfg.train.val_fraction)
        is_val = np.zeros(len(data), bool)
        is_val[val_idx] = True
        arrays["is_val"] = is_val
    manifest = data.manifest
    info = {"split": split_name, "shard_dir": str(shard_dir.resolve()), "dataset": manifest.get("dataset"),
            "shard_split": manifest.get("split"), "source_root": manifest.get("source_root"),
            "source_split": (manifest.get("arguments") or {}).get("split", manifest.get("split")),
            "targets_file": (manifest.get("arguments") or {}).get("targets_file"),
            "has_targets": data.targets is not None, "image_size": data.image_size,
            "latent_dim": int(mu.shape[1]), "obj_id": int(obj_id), "ae_which": which}
    atomic.write_json(_info_path(out), info)
    encode.save_latents(out, mu, arrays)
    write_stage(out, record)
    update_run(run_dir, objects=sorted(set(read_run(run_dir).get("objects", [])) | {int(obj_id)}),
               shard_dirs={split_name: {str(int(obj_id)): str(shard_dir.resolve())}})
    return out


@dataclass(frozen=True)
class Latents:
    """A latents file: mu (N, L), the shard metadata arrays, and its info dict."""

    mu: np.ndarray
    meta: dict
    info: dict
    is_val: np.ndarray | None

    def __len__(self) -> int:
        return len(self.mu)


def _info_path(latents_npz: Path) -> Path:
    return latents_npz.with_suffix(".json")


def load_latents(run_dir, obj_id: int, split: str) -> Latents:
    from cvmljax import encode

    path = latents_path(run_dir, obj_id, split)
    if not path.is_file() or not _info_path(path).is_file():
        raise PipelineError(f"{path}: no latents of split {split!r} (run cvml encode first)")
    mu, z = encode.load_latents(path)
    missing = set(shards.META_FIELDS) - set(z)
    if missing:
        raise PipelineError(f"{path}: not a pose-run latents file, missing {sorted(missing)}")
    meta = {k: z[k] for k in shards.META_FIELDS}
    info = json.loads(_info_path(path).read_text())
    return Latents(mu=mu, meta=meta, info=info, is_val=z.get("is_val"))


# ----------------------------------------------------------------------------------- heads


def knn_features(mu_NxL, crop_box_Nx4, crop_scale_N) -> np.ndarray:
    """The depth KNN's features [mu, w, h, s] (N, L + 3): box size (px) and scale s = S / side."""
    box = np.asarray(crop_box_Nx4, np.float64)
    return np.concatenate([np.asarray(mu_NxL, np.float64), box[:, 2:4],
                           np.asarray(crop_scale_N, np.float64)[:, None]], axis=1)


def symmetry_rotations(info: bop.ModelInfo, max_sym_disc_step: float = 0.01) -> np.ndarray:
    """The rotation parts (S, 3, 3) of the object's symmetry transformations, identity left out
    (the symmetry-aware loss adds it): cvmljax.metrics.symmetry_transformations, bop_toolkit's
    discretisation. Translations do not enter a rotation loss."""
    from cvmljax import metrics

    R_s, _ = metrics.symmetry_transformations(info, max_sym_disc_step)
    keep = np.abs(R_s - np.eye(3)).max(axis=(1, 2)) > 1e-12
    return R_s[keep]


def _models_info_for(latents: Latents) -> dict:
    root = latents.info.get("source_root")
    path = Path(root or ".") / "models" / "models_info.json"
    if not root or not path.is_file():
        raise PipelineError(f"models_info.json not found at {path} (source root of the shards)")
    return bop.load_models_info(path)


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
        raise PipelineError(f"{folder}: expected exactly one training-split latents file (with a "
                            f"validation split), found {candidates or 'none'}; name the training split")
    return candidates[0]


def _reference_camera(K_Nx3x3: np.ndarray) -> np.ndarray:
    # The first training camera; depths of samples seen through another camera are rescaled to
    # it (the same focal-length ratio the test-time correction uses), a no-op for one camera.
    return np.asarray(K_Nx3x3[0], np.float64)


def _mean_rotation(R_Nx3x3: np.ndarray) -> np.ndarray:
    """The chordal L2 mean of rotations: the SO(3) projection of their arithmetic mean."""
    U, _, Vt = np.linalg.svd(np.mean(np.asarray(R_Nx3x3, np.float64), axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _heads_curves(path: Path, rot_hist: dict, cen_hist: dict, knn_errors: np.ndarray, k: int) -> None:
    from cvmljax import plots

    plt = plots.plt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, hist, title, unit in ((axes[0], rot_hist, "rotation MLP", "mean |R - R_gt|"),
                                  (axes[1], cen_hist, "centre MLP", "mean |c - c_gt| px")):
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


@dataclass(frozen=True)
class FittedHeads:
    """What fit_heads learnt (the read-outs, config empty) and how: training histories."""

    heads: Heads
    rotation_history: dict
    centre_history: dict
    knn_errors: np.ndarray  # validation translation MAE (mm) for K = 1..k_max
    symmetries: np.ndarray | None  # the symmetry-aware loss's rotations, None for the plain loss


def fit_depth(features_NxF, meta: dict, train_rows, val_rows):
    """The depth KNN of SPEC section 5 on features (N, F) of samples with shard metadata `meta`:
    depths rescaled to the first training camera, K from 1..19 by the validation translation MAE.
    Returns (cvmljax.knn.KnnDepthModel, validation MAE (mm) per K, K_train 3x3)."""
    from cvmljax import knn

    features = np.asarray(features_NxF)
    K_train = _reference_camera(meta["K"][train_rows])
    ratio = geometry.depth_camera_ratio(meta["K"], K_train)
    depth_ref = meta["cam_t_m2c"][:, 2] / ratio
    centres = geometry.centre_from_translation(meta["cam_t_m2c"][val_rows], meta["K"][val_rows])
    mae = knn.translation_mae_fn(centres, meta["K"][val_rows], meta["cam_t_m2c"][val_rows])
    k_max = int(min(knn.K_MAX, len(features[train_rows])))
    model, errors = knn.fit_depth_knn(features[train_rows], depth_ref[train_rows], features[val_rows],
                                      lambda t_z: mae(t_z * ratio[val_rows]), k_max=k_max)
    return model, errors, K_train


def fit_heads(lat: Latents, train_rows, val_rows, heads_cfg, *, obj_id: int, seed: int = 0,
              progress: bool = False) -> FittedHeads:
    """Fit the rotation MLP, centre MLP, depth KNN and codebook on lat's train_rows (boolean or
    index arrays), selecting by val_rows: arrays in, arrays out (train_heads writes them)."""
    import jax

    from cvmljax import codebook, heads

    tr = np.zeros(len(lat), bool)
    tr[np.asarray(train_rows)] = True
    va = np.zeros(len(lat), bool)
    va[np.asarray(val_rows)] = True
    if tr.sum() < 1 or va.sum() < 1 or (tr & va).any():
        raise PipelineError(f"fit_heads: {int(tr.sum())} training and {int(va.sum())} validation rows "
                            f"({int((tr & va).sum())} in both); need disjoint, non-empty sets")
    m, S = lat.meta, int(lat.info["image_size"])
    symmetries, rot_cfg = None, heads_cfg
    if heads_cfg.symmetry_aware:
        info = _models_info_for(lat).get(int(obj_id))
        if info is None:
            raise PipelineError(f"object {obj_id} is not in the models_info.json of {lat.info.get('source_root')}")
        symmetries = symmetry_rotations(info)
        if len(symmetries) == 0:  # nothing to be aware of: the plain loss is the same loss
            symmetries, rot_cfg = None, dataclasses.replace(heads_cfg, symmetry_aware=False)
    key_rot, key_cen = jax.random.split(jax.random.key(seed))
    rot_head, rot_hist = heads.train_rotation_head(
        lat.mu[tr], m["cam_R_m2c"][tr], lat.mu[va], m["cam_R_m2c"][va], rot_cfg, key_rot,
        symmetries=symmetries, progress=progress)
    feats = heads.centre_features(lat.mu, m["crop_box"], crop_size=S)
    centres = geometry.centre_from_translation(m["cam_t_m2c"], m["K"])
    cen_head, cen_hist = heads.train_centre_head(feats[tr], centres[tr], feats[va], centres[va], heads_cfg,
                                                 key_cen, progress=progress)

    depth_model, knn_errors, K_train = fit_depth(knn_features(lat.mu, m["crop_box"], m["crop_scale"]), m, tr, va)
    book = codebook.build_codebook(lat.mu[tr], m["cam_R_m2c"][tr])
    fitted = Heads(rotation=rot_head, centre=cen_head, depth=depth_model, codebook=book, K_train=K_train,
                   mean_rotation=_mean_rotation(m["cam_R_m2c"][tr]), config={})
    return FittedHeads(heads=fitted, rotation_history=rot_hist, centre_history=cen_hist, knn_errors=knn_errors,
                       symmetries=symmetries)


def train_heads(run_dir, obj_id: int, heads_cfg, *, train_split: str | None = None, seed: int = 0,
                progress: bool = False, force: bool = False) -> Path:
    """Fit the rotation MLP, centre MLP, depth KNN and AAE codebook on the training latents.

    Train/validation rows are the autoencoder's own split (`is_val` of the latents file).
    heads_cfg: cvmljax.heads.HeadsConfig (symmetry_aware takes the object's symmetries from
    models_info.json). K of the KNN: 1..min(19, N_train), by the validation translation MAE
    (SPEC section 5). Writes RUN_DIR/obj/heads/; skipped when it is current. Returns the folder.
    """
    from cvmljax import codebook, heads

    split = _train_latents_split(run_dir, obj_id, train_split)
    lat_path = latents_path(run_dir, obj_id, split)
    if not lat_path.is_file():
        raise PipelineError(f"{lat_path}: no training latents; run cvml encode for split {split!r} first")
    folder = heads_dir(run_dir, obj_id)
    record = {"stage": "train_heads", "version": _HEADS_VERSION, "obj_id": int(obj_id), "split": split,
              "latents": sha256_file(lat_path), "heads": heads.config_dict(heads_cfg), "seed": int(seed)}
    marker = folder / "heads_config.json"
    if not force and stage_is_current(marker, record) and all((folder / f).is_file() for f in HEADS_FILES):
        return folder
    lat = load_latents(run_dir, obj_id, split)
    if lat.is_val is None:
        raise PipelineError(f"{lat_path}: has no validation split (is_val); encode a training split "
                            f"(shards with targets) to train heads on")
    tr, va = ~lat.is_val, lat.is_val
    if tr.sum() < 1 or va.sum() < 1:
        raise PipelineError(f"{lat_path}: {int(tr.sum())} training and {int(va.sum())} validation "
                            f"latents; both need at least one")
    fitted = fit_heads(lat, tr, va, heads_cfg, obj_id=obj_id, seed=seed, progress=progress)
    rot_hist, cen_hist, knn_errors = fitted.rotation_history, fitted.centre_history, fitted.knn_errors
    fit = fitted.heads

    folder.mkdir(parents=True, exist_ok=True)
    meta = {"obj_id": int(obj_id), "train_split": split, "heads": heads.config_dict(heads_cfg)}
    heads.save_head(folder / "rotation.npz", fit.rotation, {**meta, "best_val_loss": rot_hist["best_val_loss"]})
    heads.save_head(folder / "centre.npz", fit.centre, {**meta, "best_val_loss": cen_hist["best_val_loss"]})
    fit.depth.save(folder / "knn.npz")
    codebook.save_codebook(folder / "codebook.npz", fit.codebook)
    atomic.write_npz(folder / "history.npz", {
        **{f"rotation_{k}": np.asarray(rot_hist[k]) for k in ("train_loss", "val_loss", "lr")},
        **{f"centre_{k}": np.asarray(cen_hist[k]) for k in ("train_loss", "val_loss", "lr")},
        "knn_val_mae_mm": knn_errors, "mean_rotation": fit.mean_rotation})
    _heads_curves(folder / "curves.png", rot_hist, cen_hist, knn_errors, fit.depth.k)
    summary = {
        **meta, "seed": int(seed), "n_train": int(tr.sum()), "n_val": int(va.sum()),
        "image_size": int(lat.info["image_size"]), "latent_dim": int(lat.mu.shape[1]),
        "K_train": fit.K_train.tolist(),
        "cameras_in_training": int(len(np.unique(lat.meta["K"][tr].reshape(-1, 9), axis=0))),
        "symmetry_rotations": 0 if fitted.symmetries is None else int(len(fitted.symmetries)),
        "rotation": {k: rot_hist[k] for k in ("best_epoch", "best_val_loss", "epochs", "stopped_early")},
        "centre": {k: cen_hist[k] for k in ("best_epoch", "best_val_loss", "epochs", "stopped_early")},
        "knn": {"k": fit.depth.k, "k_max": len(knn_errors), "val_translation_mae_mm": knn_errors.tolist()},
    }
    atomic.write_json(marker, summary)
    write_stage(marker, record)
    return folder


@dataclass(frozen=True)
class Heads:
    """The fitted read-outs of one object, loaded from RUN_DIR/obj/heads/."""

    rotation: object  # cvmljax.heads.MLPHead
    centre: object  # cvmljax.heads.MLPHead
    depth: object  # cvmljax.knn.KnnDepthModel
    codebook: object  # cvmljax.codebook codebook
    K_train: np.ndarray  # (3, 3) the camera the depths were learnt with
    mean_rotation: np.ndarray  # (3, 3) chordal mean of the training rotations
    config: dict  # heads_config.json


def load_heads(run_dir, obj_id: int) -> Heads:
    from cvmljax import codebook, heads, knn

    folder = heads_dir(run_dir, obj_id)
    missing = [f for f in HEADS_FILES if not (folder / f).is_file()]
    if missing:
        raise PipelineError(f"{folder}: missing {missing}; run cvml train-heads first")
    cfg = json.loads((folder / "heads_config.json").read_text())
    rotation, _ = heads.load_head(folder / "rotation.npz")
    centre, _ = heads.load_head(folder / "centre.npz")
    history = load_npz(folder / "history.npz", "heads history")
    return Heads(rotation=rotation, centre=centre, depth=knn.KnnDepthModel.load(folder / "knn.npz"),
                 codebook=codebook.load_codebook(folder / "codebook.npz"),
                 K_train=np.asarray(cfg["K_train"], np.float64), mean_rotation=history["mean_rotation"],
                 config=cfg)


# ----------------------------------------------------------------------------------- poses


def random_rotations(n: int, seed) -> np.ndarray:
    """n rotations uniform on SO(3) (normalised Gaussian quaternions), (n, 3, 3) float64."""
    q = np.random.default_rng(seed).normal(size=(n, 4))
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def _orthonormal(R_Nx3x3) -> np.ndarray:
    """Nearest rotations (SVD projection) in float64: float32 Gram-Schmidt output made exact."""
    U, _, Vt = np.linalg.svd(np.asarray(R_Nx3x3, np.float64))
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    return U @ Vt


@dataclass(frozen=True)
class SplitPoses:
    """Estimated poses of one object on one split: a rotation per read-out, one translation.

    R: read-out name (READOUTS) -> cam_R_m2c (N, 3, 3); t: cam_t_m2c (N, 3) mm (centre MLP +
    KNN depth, Eq. 5-6 with each sample's camera); meta: the latents' shard metadata (GT pose,
    K, ids, crop windows, det_score); info: the latents' info dict.
    """

    obj_id: int
    split: str
    R: dict
    t: np.ndarray
    meta: dict
    info: dict

    def __len__(self) -> int:
        return len(self.t)


def estimate_poses(latents: Latents, fitted: Heads, obj_id: int, split: str, seed: int = 0) -> SplitPoses:
    """All read-outs of SPEC section 5 on a latents set (arrays in, arrays out)."""
    from cvmljax import codebook, heads

    m, S = latents.meta, int(latents.info["image_size"])
    n = len(latents)
    R_cvml = _orthonormal(heads.predict_rotation(fitted.rotation, latents.mu))
    R_book = _orthonormal(codebook.query_codebook(fitted.codebook, latents.mu)[0])
    centre = heads.predict_centre(fitted.centre, heads.centre_features(latents.mu, m["crop_box"], crop_size=S))
    t_z = fitted.depth.predict(knn_features(latents.mu, m["crop_box"], m["crop_scale"]))
    t_z = t_z * geometry.depth_camera_ratio(m["K"], fitted.K_train)
    t = geometry.translation_from_centre_depth(np.asarray(centre, np.float64), t_z, m["K"])
    chance_seed = [int(seed), int(obj_id), zlib.crc32(split.encode())]
    R = {"cvml": R_cvml, "codebook": R_book, "chance": random_rotations(n, chance_seed),
         "mean_rotation": np.broadcast_to(fitted.mean_rotation, (n, 3, 3)).copy()}
    return SplitPoses(obj_id=int(obj_id), split=split, R=R, t=t, meta=dict(m), info=dict(latents.info))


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
    record = {"stage": "predict", "version": _POSES_VERSION, "obj_id": int(obj_id), "split": split,
              "latents": sha256_file(lat_path), "seed": int(seed),
              "heads": sha256_file(_stage_path(marker)) if _stage_path(marker).is_file() else sha256_file(marker)}
    latents = load_latents(run_dir, obj_id, split)
    if not force and stage_is_current(out, record):
        z = load_npz(out, "poses")
        R = {name: z[f"R_{name}"] for name in READOUTS}
        return SplitPoses(obj_id=int(obj_id), split=split, R=R, t=z["t"], meta=latents.meta, info=latents.info)
    poses = estimate_poses(latents, load_heads(run_dir, obj_id), obj_id, split, seed)
    atomic.write_npz(out, {**{f"R_{name}": poses.R[name] for name in READOUTS}, "t": poses.t,
                           "scene_id": latents.meta["scene_id"], "im_id": latents.meta["im_id"],
                           "inst_idx": latents.meta["inst_idx"]})
    write_stage(out, record)
    return poses


def pose_results(poses: list[SplitPoses], readout: str) -> dict:
    """BOP results arrays (cvmljax.bop.write_results_csv) of one read-out over several objects.

    score: the detector's where the crops came from detections, else 1; time -1 (unknown).
    """
    if readout not in READOUTS:
        raise PipelineError(f"unknown read-out {readout!r} (known: {READOUTS})")
    cat = lambda key: np.concatenate([p.meta[key] for p in poses]) if poses else np.zeros(0)  # noqa: E731
    score = cat("det_score").astype(np.float64)
    return {"scene_id": cat("scene_id").astype(np.int64), "im_id": cat("im_id").astype(np.int64),
            "obj_id": cat("obj_id").astype(np.int64), "score": np.where(np.isfinite(score), score, 1.0),
            "R": np.concatenate([p.R[readout] for p in poses]) if poses else np.zeros((0, 3, 3)),
            "t": np.concatenate([p.t for p in poses]) if poses else np.zeros((0, 3)),
            "time": -np.ones(len(score))}
