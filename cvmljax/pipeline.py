"""Stage functions over a pose run: autoencoder -> latents -> heads -> poses (files to files).

The pose-run layout:

    RUN_DIR/run.json                      objects, dataset root, shard dirs, presets, versions
    RUN_DIR/obj_%06d/ae/                  cvmljax.train run directory of the object's autoencoder
    RUN_DIR/obj_%06d/latents/<split>.npz  mu (N, L) float32 + the shard metadata used downstream
    RUN_DIR/obj_%06d/latents_augmented/<split>_c<C>_s<seed>[_bg<P>][_box].npz  mu (C, N, L) of augmented copies (heads)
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
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvmljax import (
    atomic,
    augmented_latents,
    batches,
    bop,
    checkpoint,
    codebook,
    encode,
    heads,
    images,
    knn,
    occlusion,
    readout,
    shards,
    stages,
    train,
)
from cvmljax.readout import READOUTS, Heads, SplitPoses

RUN_JSON = "run.json"
_LATENTS_VERSION = 1
_HEADS_VERSION = 1
_AUGMENTED_VERSION = 1
_OCCLUDED_VERSION = 1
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


def augmented_latents_path(
    run_dir, obj_id: int, split: str, copies: int, seed: int, background_prob=0.0, keep_window: bool = False
) -> Path:
    """One file per (copies, seed, background_prob, keep_window), so heads fitted with another
    setting, or a benchmark's selection copies, never overwrite each other's."""
    tail = (f"_bg{float(background_prob):g}" if background_prob > 0 else "") + ("_box" if keep_window else "")
    return obj_dir(run_dir, obj_id) / "latents_augmented" / f"{split}_c{int(copies)}_s{int(seed)}{tail}.npz"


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


def recorded_path(run_dir, path) -> str:
    """How a run records a path: relative to the run folder when inside it, so that the run can be
    moved or shared with its shards and datasets; absolute otherwise (a dataset elsewhere)."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path(run_dir).resolve()))
    except ValueError:
        return str(p)


def resolved_path(run_dir, text: str | None) -> str | None:
    """A recorded path as an absolute one: relative ones are the run folder's (runs written before
    paths were recorded relative hold absolute ones, which stay as they are)."""
    if text is None:
        return None
    p = Path(text)
    return str(p if p.is_absolute() else (Path(run_dir) / p).resolve())


def _read_run_json(run_dir) -> dict:
    path = Path(run_dir) / RUN_JSON
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise PipelineError(f"{path}: not valid JSON ({err})") from None


def read_run(run_dir) -> dict:
    """RUN_DIR/run.json as a dict ({} when absent), its recorded paths resolved (resolved_path)."""
    info = _read_run_json(run_dir)
    if info.get("dataset_root"):
        info["dataset_root"] = resolved_path(run_dir, info["dataset_root"])
    for entry in (info.get("ae") or {}).values():
        if isinstance(entry, dict) and entry.get("shard_dir"):
            entry["shard_dir"] = resolved_path(run_dir, entry["shard_dir"])
    for by_obj in (info.get("shard_dirs") or {}).values():
        for o, folder in by_obj.items():
            by_obj[o] = resolved_path(run_dir, folder)
    return info


def update_run(run_dir, **fields) -> dict:
    """Merge fields into RUN_DIR/run.json (dicts merged one level deep), atomically; returns it.

    Known fields: objects (list of ids), dataset_root, train_split, shard_dirs
    ({split: {obj_id: folder}}), ae_preset, heads_preset; versions is refreshed on every write.
    """
    run_dir = Path(run_dir)
    info = _read_run_json(run_dir)
    for key, value in fields.items():
        if isinstance(value, dict) and isinstance(info.get(key), dict):
            merged = dict(info[key])
            for k, v in value.items():
                merged[str(k)] = (
                    {**merged[str(k)], **{str(a): b for a, b in v.items()}}
                    if isinstance(v, dict) and isinstance(merged.get(str(k)), dict)
                    else v
                )
            info[key] = merged
        else:
            info[key] = value
    if "objects" in info:
        info["objects"] = sorted({int(o) for o in info["objects"]})
    info["versions"] = stages.software_versions()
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


# ---------------------------------------------------------------------------- autoencoder


def _ae_fingerprint(run_dir, obj_id: int, which: str) -> dict:
    folder = ae_dir(run_dir, obj_id)
    ckpt = folder / "checkpoints" / which
    if not (folder / "config.json").is_file() or not ckpt.is_dir():
        raise PipelineError(
            f"{folder}: no trained autoencoder (config.json and checkpoints/{which}); "
            f"train it first (cvml train-ae SHARD_DIR --out {folder})"
        )
    return {
        "config": stages.sha256_file(folder / "config.json"),
        "checkpoint": stages.sha256_tree(ckpt),
        "which": which,
    }


def ae_config_of(run_dir, obj_id: int):
    """The AEConfig of the object's autoencoder (RUN_DIR/obj/ae/config.json)."""
    return checkpoint.read_config(ae_dir(run_dir, obj_id))


def _ae_shards(shard_dir, ae_cfg) -> shards.ShardSet:
    """The shard folder an autoencoder of ae_cfg trains on, refused if its crops are of another size."""
    data = shards.open_shards(shard_dir)
    if data.image_size != ae_cfg.model.image_size:
        raise PipelineError(
            f"{shard_dir}: crops are {data.image_size} px, the AE config has model.image_size={ae_cfg.model.image_size}"
        )
    return data


def register_ae(run_dir, obj_id: int, shard_dir, ae_cfg) -> None:
    """Record the object's autoencoder (its shard folder, architecture, crop size) in run.json,
    after checking that the shards hold crops of the config's size."""
    _ae_shards(shard_dir, ae_cfg)
    update_run(
        run_dir,
        objects=sorted(set(read_run(run_dir).get("objects", [])) | {int(obj_id)}),
        ae={
            str(int(obj_id)): {
                "shard_dir": recorded_path(run_dir, shard_dir),
                "arch": ae_cfg.model.arch,
                "image_size": ae_cfg.model.image_size,
            }
        },
    )


def train_ae(
    run_dir,
    obj_id: int,
    shard_dir,
    ae_cfg,
    *,
    progress: bool = False,
    max_steps: int | None = None,
    register: bool = True,
):
    """Train (or resume, or find finished) the object's autoencoder in RUN_DIR/obj/ae.

    The same train/validation split as `cvml train-ae` (ShardSet.split with the config's seed
    and val_fraction), so the heads later see the very crops the AE did not train on as
    validation. register=False: run.json already records it (`register_ae`; cvmljax.ae_pool's
    workers, which must not write run.json side by side). Returns cvmljax.train.TrainResult.
    """
    if register:
        register_ae(run_dir, obj_id, shard_dir, ae_cfg)
    data = _ae_shards(shard_dir, ae_cfg)
    train_idx, val_idx = batches.ae_split(data, ae_cfg.train)
    return train.train_autoencoder(
        ae_cfg,
        batches.Subset(data, train_idx),
        batches.Subset(data, val_idx),
        ae_dir(run_dir, obj_id),
        resume=True,
        progress=progress,
        max_steps=max_steps,
    )


# -------------------------------------------------------------------------------- latents


def encode_split(
    run_dir, obj_id: int, shard_dir, split_name: str, *, which: str = "best", batch_size: int = 256, force: bool = False
) -> Path:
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
    manifest_digest = stages.sha256_file(shard_dir / shards.MANIFEST)
    record = {
        "stage": "encode",
        "version": _LATENTS_VERSION,
        "obj_id": int(obj_id),
        "split": split_name,
        "shards": manifest_digest,
        "ae": _ae_fingerprint(run_dir, obj_id, which),
    }
    if not force and stages.stage_is_current(out, record):
        return out
    objs = np.unique(data.meta["obj_id"])
    if objs.tolist() != [int(obj_id)]:
        raise PipelineError(f"{shard_dir}: holds object(s) {objs.tolist()}, expected only {int(obj_id)}")
    model, cfg = train.load_autoencoder(ae_dir(run_dir, obj_id), which=which)
    if data.image_size != cfg.model.image_size:
        raise PipelineError(
            f"{shard_dir}: crops are {data.image_size} px, the autoencoder in "
            f"{ae_dir(run_dir, obj_id)} takes {cfg.model.image_size} px"
        )
    mu = encode.encode_shards(model, data.crops, batch_size)
    arrays = {"row": np.arange(len(data), dtype=np.int64)}
    arrays.update({k: np.asarray(v) for k, v in data.meta.items()})
    if data.targets is not None:
        _, val_idx = batches.ae_split(data, cfg.train)
        is_val = np.zeros(len(data), bool)
        is_val[val_idx] = True
        arrays["is_val"] = is_val
    manifest = data.manifest
    info = {
        "split": split_name,
        "shard_dir": recorded_path(run_dir, shard_dir),
        "dataset": manifest.get("dataset"),
        "shard_split": manifest.get("split"),
        "source_root": _recorded_or_none(run_dir, manifest.get("source_root")),
        "source_split": (manifest.get("arguments") or {}).get("split", manifest.get("split")),
        "targets_file": _recorded_or_none(run_dir, (manifest.get("arguments") or {}).get("targets_file")),
        "has_targets": data.targets is not None,
        "image_size": data.image_size,
        "latent_dim": int(mu.shape[1]),
        "obj_id": int(obj_id),
        "ae_which": which,
    }
    atomic.write_json(_info_path(out), info)
    encode.save_latents(out, mu, arrays)
    stages.write_stage(out, record)
    update_run(
        run_dir,
        objects=sorted(set(read_run(run_dir).get("objects", [])) | {int(obj_id)}),
        shard_dirs={split_name: {str(int(obj_id)): recorded_path(run_dir, shard_dir)}},
    )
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


def _recorded_or_none(run_dir, path) -> str | None:
    return None if path is None else recorded_path(run_dir, path)


_INFO_PATHS = ("shard_dir", "source_root", "targets_file")


def read_latents_info(run_dir, obj_id: int, split: str) -> dict:
    """The latents' info dict (<split>.json beside the npz), its recorded paths resolved."""
    info = json.loads(_info_path(latents_path(run_dir, obj_id, split)).read_text())
    return {k: resolved_path(run_dir, v) if k in _INFO_PATHS else v for k, v in info.items()}


def load_latents(run_dir, obj_id: int, split: str) -> Latents:
    path = latents_path(run_dir, obj_id, split)
    if not path.is_file() or not _info_path(path).is_file():
        raise PipelineError(f"{path}: no latents of split {split!r} (run cvml encode first)")
    mu, z = encode.load_latents(path)
    missing = set(shards.META_FIELDS) - set(z)
    if missing:
        raise PipelineError(f"{path}: not a pose-run latents file, missing {sorted(missing)}")
    meta = {k: z[k] for k in shards.META_FIELDS}
    info = read_latents_info(run_dir, obj_id, split)
    return Latents(mu=mu, meta=meta, info=info, is_val=z.get("is_val"))


def _copies_record(run_dir, obj_id: int, split: str, stage: str, version: int, copies: int, seed: int):
    """(latents path, latents info, stage record) of a set of copies of an encoded split's crops: the
    shards and the autoencoder they come from, how many and which seed."""
    lat_path = latents_path(run_dir, obj_id, split)
    if not lat_path.is_file() or not _info_path(lat_path).is_file():
        raise PipelineError(f"{lat_path}: no latents of split {split!r} (run cvml encode first)")
    info = read_latents_info(run_dir, obj_id, split)
    record = {
        "stage": stage,
        "version": version,
        "obj_id": int(obj_id),
        "split": split,
        "shards": stages.sha256_file(Path(info["shard_dir"]) / shards.MANIFEST),
        "ae": _ae_fingerprint(run_dir, obj_id, info.get("ae_which", "best")),
        "copies": int(copies),
        "seed": int(seed),
    }
    return lat_path, info, record


def encode_augmented(
    run_dir,
    obj_id: int,
    split: str,
    copies: int,
    seed: int = 0,
    *,
    background_prob: float = 0.0,
    keep_window: bool = False,
    force: bool = False,
) -> Path:
    """`copies` augmented versions of every crop of the object's encoded training split, through
    its frozen autoencoder (cvmljax.augmented_latents: the autoencoder's own training input, the
    same checkpoint as the latents) -> RUN_DIR/obj/latents_augmented/<split>_c<C>_s<seed>.npz, "mu"
    (C, N, L) float32 in the latents' row order. Skipped when current (same shards, checkpoint).

    background_prob > 0 (heads.augmented_background_prob): the copies also paste the object over the
    shards' photo patches with that probability per crop, whatever the autoencoder trained with
    (file ..._bg<p>.npz; the shards need masks, which `cvml prep` writes for training splits).
    keep_window (heads.augmented_translation): the preset's window shift and scale are left out, so
    every copy keeps its crop's box (file ..._box.npz)."""
    lat_path, info, record = _copies_record(
        run_dir, obj_id, split, "encode_augmented", _AUGMENTED_VERSION, copies, seed
    )
    shard_dir, which = Path(info["shard_dir"]), info.get("ae_which", "best")
    out = augmented_latents_path(run_dir, obj_id, split, copies, seed, background_prob, keep_window)
    if background_prob > 0:
        record["background_prob"] = float(background_prob)
    if keep_window:
        record["keep_window"] = True
    if not force and stages.stage_is_current(out, record):
        return out
    data = shards.open_shards(shard_dir)
    model, cfg = train.load_autoencoder(ae_dir(run_dir, obj_id), which=which)
    train_cfg = cfg.train
    if background_prob > 0:
        if data.masks is None or data.backgrounds is None:
            raise PipelineError(
                f"{shard_dir}: heads.augmented_background_prob needs shards with masks and photo patches "
                f"(made before masks existed: redo them with cvml prep --overwrite)"
            )
        train_cfg = dataclasses.replace(train_cfg, background_prob=float(background_prob))
    with np.load(lat_path, allow_pickle=False) as z:
        encoded = len(z["row"])
    if len(data) != encoded:
        raise PipelineError(f"{shard_dir}: {len(data)} crops, but {lat_path} holds {encoded}; re-encode the split")
    mu = augmented_latents.augmented_latents(
        model,
        train_cfg,
        data.crops,
        copies=copies,
        seed=seed,
        masks_NxSxS=data.masks,
        backgrounds=data.backgrounds,
        keep_window=keep_window,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_npz(out, {"mu": mu})
    stages.write_stage(out, record)
    return out


def load_augmented(
    run_dir,
    obj_id: int,
    split: str,
    copies: int,
    seed: int = 0,
    background_prob: float = 0.0,
    keep_window: bool = False,
) -> tuple[Path, np.ndarray]:
    """encode_augmented (reused when current), then its path and mu (C, N, L), for callers that always
    fit on them (the learning curve, the benchmarks; train_heads reads them only when it refits)."""
    path = encode_augmented(
        run_dir, obj_id, split, copies, seed, background_prob=background_prob, keep_window=keep_window
    )
    return path, load_npz(path, "augmented latents")["mu"]


def occluded_latents_path(run_dir, obj_id: int, split: str, copies: int, seed: int) -> Path:
    return obj_dir(run_dir, obj_id) / "latents_augmented" / f"{split}_c{int(copies)}_s{int(seed)}_occl.npz"


def encode_occluded(run_dir, obj_id: int, split: str, copies: int, seed: int = 0, *, force: bool = False) -> Path:
    """`copies` versions of every crop of the object's encoded training split with an occluder over
    one side of the object, cut at full resolution from the split's images around the visible box
    that leaves (cvmljax.occlusion), through its frozen autoencoder (inference mode, no augmentation)
    -> RUN_DIR/obj/latents_augmented/<split>_c<C>_s<seed>_occl.npz: "mu" (C, N, L) float32 and
    "crop_box" (C, N, 4) px, those boxes, in the latents' row order (heads.augmented_occluded_copies).
    Needs the source dataset's images and mask_visib PNGs. Skipped when current."""
    lat_path, info, record = _copies_record(run_dir, obj_id, split, "encode_occluded", _OCCLUDED_VERSION, copies, seed)
    which = info.get("ae_which", "best")
    out = occluded_latents_path(run_dir, obj_id, split, copies, seed)
    if not force and stages.stage_is_current(out, record):
        return out
    root, source_split = info.get("source_root"), info.get("source_split")
    if not root or not source_split:
        raise PipelineError(
            f"{_info_path(lat_path)}: no source dataset recorded; occluded copies are cut from its images"
        )
    lat = load_latents(run_dir, obj_id, split)
    try:
        dataset = bop.load_dataset(root, source_split, scene_ids=sorted(set(lat.meta["scene_id"].tolist())))
        crops, boxes, _ = occlusion.occluded_crops(dataset, lat.meta, copies, seed, int(info["image_size"]))
    except (bop.BopFormatError, occlusion.OcclusionError, images.ImageError) as err:
        raise PipelineError(f"occluded copies of object {obj_id}: {err}") from None
    model, _ = train.load_autoencoder(ae_dir(run_dir, obj_id), which=which)
    mu = np.stack([encode.encode_shards(model, c) for c in crops])
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_npz(out, {"mu": mu, "crop_box": boxes})
    stages.write_stage(out, record)
    return out


# What train_heads records of each set of copies (keyed as fit_heads's arguments): their digests.
_COPIES_RECORD = {
    "augmented_mu": "augmented_latents",
    "augmented_box_mu": "augmented_box_latents",
    "occluded_mu": "augmented_occluded_latents",
}


def encode_heads_copies(run_dir, obj_id: int, split: str, heads_cfg, seed: int = 0) -> dict[str, Path]:
    """The augmented copies that a heads config fits on, encoded if not current: their files, keyed
    as fit_heads's arguments, augmented_mu (heads.augmented_copies), augmented_box_mu (the copies
    that keep their boxes, heads.augmented_translation) and occluded_mu (the occluded copies with
    their boxes, heads.augmented_occluded_copies); only the sets the config has."""
    copies, prob = heads_cfg.augmented_copies, heads_cfg.augmented_background_prob
    paths = {}
    if copies:
        paths["augmented_mu"] = encode_augmented(run_dir, obj_id, split, copies, seed, background_prob=prob)
    if copies and heads_cfg.augmented_translation:
        paths["augmented_box_mu"] = encode_augmented(
            run_dir, obj_id, split, copies, seed, background_prob=prob, keep_window=True
        )
    if heads_cfg.augmented_occluded_copies:
        paths["occluded_mu"] = encode_occluded(run_dir, obj_id, split, heads_cfg.augmented_occluded_copies, seed)
    return paths


def heads_copies_arrays(paths: dict) -> dict:
    """The arrays of encode_heads_copies's files as fit_heads's keyword arguments: each set's mu
    (C, N, L), and for the occluded copies their boxes too (occluded_boxes (C, N, 4) px)."""
    out = {}
    for name, path in paths.items():
        arrays = load_npz(path, "augmented latents")
        out[name] = arrays["mu"]
        if name == "occluded_mu":
            if "crop_box" not in arrays:
                raise PipelineError(f"{path}: occluded copies without their boxes ('crop_box'); re-encode them")
            out["occluded_boxes"] = arrays["crop_box"]
    return out


def load_heads_copies(run_dir, obj_id: int, split: str, heads_cfg, seed: int = 0) -> dict:
    """encode_heads_copies, then their arrays as fit_heads's keyword arguments (heads_copies_arrays),
    for the callers that always fit (the learning curve, the benchmarks; train_heads reads them only
    when it refits)."""
    return heads_copies_arrays(encode_heads_copies(run_dir, obj_id, split, heads_cfg, seed))


# ----------------------------------------------------------------------------------- heads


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
    from cvmljax import plots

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
) -> Path:
    """Fit the rotation MLP, centre MLP, depth KNN and AAE codebook on the training latents.

    Train/validation rows are the autoencoder's own split (`is_val` of the latents file).
    heads_cfg: cvmljax.heads.HeadsConfig (symmetry_aware takes the object's symmetries from
    models_info.json). K of the KNN: 1..min(19, N_train), by the validation translation MAE
    (docs/method.md, Heads and KNN). Writes RUN_DIR/obj/heads/; skipped when it is current. Returns the folder.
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
        record[_COPIES_RECORD[name]] = stages.sha256_file(path)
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
        "knn": {"k": fit.depth.k, "k_max": len(knn_errors), "val_translation_mae_mm": knn_errors.tolist()},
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


# ----------------------------------------------------------------------------------- poses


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
    """BOP results arrays (cvmljax.bop_results.write_results_csv) of one read-out over several objects.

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
