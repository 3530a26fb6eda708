"""The layout of a pose run on disk, its run.json, and the paths it records.

The pose-run layout:

    RUN_DIR/run.json                      objects, dataset root, shard dirs, presets, versions
    RUN_DIR/obj_%06d/ae/                  cvmljax.training.train run directory of the object's autoencoder
    RUN_DIR/obj_%06d/latents/<split>.npz  mu (N, L) float32 + the shard metadata used downstream
    RUN_DIR/obj_%06d/latents_augmented/<split>_c<C>_s<seed>[_bg<P>][_box].npz  mu (C, N, L) of augmented copies (heads)
    RUN_DIR/obj_%06d/heads/               heads_config.json, rotation.npz, centre.npz, knn.npz,
                                          codebook.npz, history.npz, curves.png
    RUN_DIR/obj_%06d/poses/<split>.npz    the estimated poses of every read-out (pipeline)
    RUN_DIR/eval/<split>/                 reports (cvmljax.run.evaluate)

Stages: the autoencoder and its latents (ae_latents), the augmented and occluded copies the
heads fit on (heads_copies), the heads and the poses (pipeline), imported in that order.
Every stage writes its outputs atomically and, last, a small `<output>.stage.json` holding a
fingerprint of its inputs (file contents, or a shard folder's manifest, which already digests
its samples) and of its config. A stage whose outputs exist with a matching fingerprint is
skipped; a changed input or config redoes it. Same inputs and seeds -> the same files.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cvmljax.core import atomic, stages

RUN_JSON = "run.json"


class PipelineError(ValueError):
    """A stage that cannot run on what is in the run directory, in one line naming the file."""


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


def occluded_latents_path(run_dir, obj_id: int, split: str, copies: int, seed: int) -> Path:
    return obj_dir(run_dir, obj_id) / "latents_augmented" / f"{split}_c{int(copies)}_s{int(seed)}_occl.npz"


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


def load_npz(path, what: str) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: no {what} (run the stage that writes it first)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise PipelineError(f"{path}: cannot read {what} ({err})") from None
