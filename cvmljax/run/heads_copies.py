"""The copies of a training split's crops that the heads fit on besides the crops themselves:
augmented ones (the autoencoder's own training input, cvmljax.training.augmented_latents) and
occluded ones (cut anew at full resolution, cvmljax.data.occlusion), each through the frozen
autoencoder -> RUN_DIR/obj/latents_augmented/; skipped when current."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import atomic, images, stages
from cvmljax.data import occlusion, shards
from cvmljax.pose import readout
from cvmljax.run.ae_latents import ae_fingerprint, latents_info_path, load_latents, read_latents_info
from cvmljax.run.run_layout import (
    PipelineError,
    ae_dir,
    augmented_latents_path,
    latents_path,
    load_npz,
    occluded_latents_path,
)
from cvmljax.training import augmented_latents, encode, train

_AUGMENTED_VERSION = 1


_OCCLUDED_VERSION = 1


def _copies_record(run_dir, obj_id: int, split: str, stage: str, version: int, copies: int, seed: int):
    """(latents path, latents info, stage record) of a set of copies of an encoded split's crops: the
    shards and the autoencoder they come from, how many and which seed."""
    lat_path = latents_path(run_dir, obj_id, split)
    if not lat_path.is_file() or not latents_info_path(lat_path).is_file():
        raise PipelineError(f"{lat_path}: no latents of split {split!r} (run cvml encode first)")
    info = read_latents_info(run_dir, obj_id, split)
    record = {
        "stage": stage,
        "version": version,
        "obj_id": int(obj_id),
        "split": split,
        "shards": stages.sha256_file(Path(info["shard_dir"]) / shards.MANIFEST),
        "ae": ae_fingerprint(run_dir, obj_id, info.get("ae_which", "best")),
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
    its frozen autoencoder (cvmljax.training.augmented_latents: the autoencoder's own training input, the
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


def encode_occluded(run_dir, obj_id: int, split: str, copies: int, seed: int = 0, *, force: bool = False) -> Path:
    """`copies` versions of every crop of the object's encoded training split with an occluder over
    one side of the object, cut at full resolution from the split's images around the visible box
    that leaves (cvmljax.data.occlusion), through its frozen autoencoder (inference mode, no augmentation)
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
            f"{latents_info_path(lat_path)}: no source dataset recorded; occluded copies are cut from its images"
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
COPIES_RECORD = {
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
    return {**paths, **encode_translation_copies(run_dir, obj_id, split, heads_cfg, seed)}


def encode_translation_copies(run_dir, obj_id: int, split: str, heads_cfg, seed: int = 0) -> dict[str, Path]:
    """The copies that the translation read-outs (the centre MLP, the depth KNN) fit on, as
    encode_heads_copies: augmented_box_mu and occluded_mu, where the config has them."""
    copies, prob = heads_cfg.augmented_copies, heads_cfg.augmented_background_prob
    paths = {}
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


def depth_rows(run_dir, obj_id: int, split: str, copy_paths: dict) -> readout.DepthRows:
    """An encoded split's crops as more rows of the depth KNN (heads fitted with knn_splits): their
    latents and metadata, and the translation copies of encode_translation_copies (copy_paths)
    stacked as the training rows' are (the box-keeping copies, then the occluded ones)."""
    lat = load_latents(run_dir, obj_id, split)
    if np.any(np.asarray(lat.meta["inst_idx"]) < 0):
        raise PipelineError(f"split {split!r} of object {obj_id}: crops without a GT pose cannot be KNN rows")
    arrays = heads_copies_arrays(copy_paths)
    pairs = readout.translation_copies(
        lat.mu,
        lat.meta["crop_box"],
        arrays.get("augmented_box_mu"),
        arrays.get("occluded_mu"),
        arrays.get("occluded_boxes"),
    )
    return readout.DepthRows(
        mu=lat.mu,
        meta=lat.meta,
        copies=np.stack([mu for mu, _ in pairs]) if pairs else None,
        copy_boxes=np.stack([box for _, box in pairs]) if pairs else None,
    )
