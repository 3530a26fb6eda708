"""A pose run's autoencoder stage (train or resume it in RUN_DIR/obj/ae) and its latents stage
(encode a shard folder's crops with the frozen autoencoder -> RUN_DIR/obj/latents/<split>.npz);
the layout and the stage records are cvmljax.run.run_layout's."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cvmljax.core import atomic, stages
from cvmljax.data import batches, shards
from cvmljax.run.run_layout import (
    PipelineError,
    ae_dir,
    latents_path,
    read_run,
    recorded_path,
    resolved_path,
    update_run,
)
from cvmljax.training import checkpoint, encode, train

_LATENTS_VERSION = 1


def ae_fingerprint(run_dir, obj_id: int, which: str) -> dict:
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
    validation. register=False: run.json already records it (`register_ae`; cvmljax.run.ae_pool's
    workers, which must not write run.json side by side). Returns cvmljax.training.train.TrainResult.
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


def encode_split(
    run_dir, obj_id: int, shard_dir, split_name: str, *, which: str = "best", batch_size: int = 256, force: bool = False
) -> Path:
    """Encode a shard folder's crops with the object's frozen AE -> RUN_DIR/obj/latents/<split>.npz.

    The npz (cvmljax.training.encode.save_latents) holds mu (N, L) float32, every shard metadata field
    (cvmljax.data.shards.META_FIELDS), `row` (shard row of each latent) and, for training splits,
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
        "ae": ae_fingerprint(run_dir, obj_id, which),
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
    atomic.write_json(latents_info_path(out), info)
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


def latents_info_path(latents_npz: Path) -> Path:
    return latents_npz.with_suffix(".json")


def _recorded_or_none(run_dir, path) -> str | None:
    return None if path is None else recorded_path(run_dir, path)


_INFO_PATHS = ("shard_dir", "source_root", "targets_file")


def read_latents_info(run_dir, obj_id: int, split: str) -> dict:
    """The latents' info dict (<split>.json beside the npz), its recorded paths resolved."""
    info = json.loads(latents_info_path(latents_path(run_dir, obj_id, split)).read_text())
    return {k: resolved_path(run_dir, v) if k in _INFO_PATHS else v for k, v in info.items()}


def load_latents(run_dir, obj_id: int, split: str) -> Latents:
    path = latents_path(run_dir, obj_id, split)
    if not path.is_file() or not latents_info_path(path).is_file():
        raise PipelineError(f"{path}: no latents of split {split!r} (run cvml encode first)")
    mu, z = encode.load_latents(path)
    missing = set(shards.META_FIELDS) - set(z)
    if missing:
        raise PipelineError(f"{path}: not a pose-run latents file, missing {sorted(missing)}")
    meta = {k: z[k] for k in shards.META_FIELDS}
    info = read_latents_info(run_dir, obj_id, split)
    return Latents(mu=mu, meta=meta, info=info, is_val=z.get("is_val"))
