"""BOP results CSV files (a method's poses) and BOP detections JSON files, in and out, validated.

The same rules as cvmljax.bopkit.bop: every reader checks what it reads and raises
bop.BopFormatError with one line naming the file and the line or entry; the writer runs the
same checks and writes atomically.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cvmljax.bopkit.bop_format import (  # the readers' shared checks
    BopFormatError,
    check_rotations,
    fail,
    number_rows,
    read_json,
    require_file,
    require_keys,
    scalar_column,
)
from cvmljax.core import atomic

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def load_detections(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """BOP detections JSON (list of {scene_id, image_id, category_id, bbox, score, time}) ->
    arrays scene_id, im_id, obj_id (int64), bbox (N,4) [x, y, w, h] px, score, time
    (s per image; -1 where the file gives none). im_id / obj_id are accepted as key names."""
    path = Path(path)
    raw = read_json(path)
    if not isinstance(raw, list):
        raise fail(path, None, "expected a JSON list of {scene_id, image_id, category_id, bbox, score}")

    def locate(i: int) -> str:
        return f"detection {i}"

    im_key = "image_id" if raw and "image_id" in raw[0] else "im_id"
    obj_key = "category_id" if raw and "category_id" in raw[0] else "obj_id"
    for i, det in enumerate(raw):
        require_keys(det, ("scene_id", im_key, obj_key, "bbox", "score"), path, locate(i))
    out = {
        "scene_id": scalar_column([d["scene_id"] for d in raw], path, "scene_id", locate, True),
        "im_id": scalar_column([d[im_key] for d in raw], path, im_key, locate, True),
        "obj_id": scalar_column([d[obj_key] for d in raw], path, obj_key, locate, True),
        "bbox": number_rows([d["bbox"] for d in raw], 4, path, "bbox", locate),
        "score": scalar_column([d["score"] for d in raw], path, "score", locate, False),
        "time": scalar_column([d.get("time", -1.0) for d in raw], path, "time", locate, False),
    }
    bad = np.flatnonzero((out["bbox"][:, 2] <= 0) | (out["bbox"][:, 3] <= 0))
    if bad.size:
        raise fail(
            path, locate(int(bad[0])), f"bbox {out['bbox'][bad[0]].tolist()}: expected [x, y, w, h] with w, h > 0"
        )
    return out


def best_detections(dets: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Keep per (scene_id, im_id, obj_id) the highest-scoring detection (first on ties),
    rows sorted by (scene_id, im_id, obj_id)."""
    n = len(dets["score"])
    order = np.lexsort((np.arange(n), -np.asarray(dets["score"]), dets["obj_id"], dets["im_id"], dets["scene_id"]))
    key = np.stack([np.asarray(dets[k])[order] for k in ("scene_id", "im_id", "obj_id")], axis=1)
    first = np.ones(n, bool)
    first[1:] = (key[1:] != key[:-1]).any(axis=1)
    keep = order[first]
    return {k: np.asarray(v)[keep] for k, v in dets.items()}


def gt_detections(scene_id: int, scene_gt: Mapping, scene_gt_info: Mapping, obj_ids=None) -> list[dict]:
    """The ground truth as BOP detections: one {scene_id, image_id, category_id, bbox, score 1,
    time -1} per instance (of obj_ids, default all) whose visible box (bbox_visib) is not empty,
    from scene_gt / scene_gt_info records ({im_id: [GtPose]}, {im_id: [GtInfo]})."""
    dets = []
    for im_id in sorted(scene_gt):
        for pose, info in zip(scene_gt[im_id], scene_gt_info[im_id]):
            box = [float(v) for v in np.asarray(info.bbox_visib).reshape(4)]
            if (obj_ids is None or int(pose.obj_id) in obj_ids) and box[2] > 0 and box[3] > 0:
                dets.append(
                    {
                        "scene_id": int(scene_id),
                        "image_id": int(im_id),
                        "category_id": int(pose.obj_id),
                        "bbox": box,
                        "score": 1.0,
                        "time": -1.0,
                    }
                )
    return dets


# --------------------------------------------------------------------------------------------
# Results CSV (BOP19 format)


def results_filename(method: str, dataset: str, split: str = "test") -> str:
    """METHOD_DATASET-SPLIT.csv, the name the BOP evaluation parses (so no "_" in METHOD)."""
    if not method or "_" in method:
        raise BopFormatError(
            f"method name {method!r}: must be non-empty without '_' "
            "(BOP splits the file name METHOD_DATASET-SPLIT.csv at '_')"
        )
    for name, value in (("dataset", dataset), ("split", split)):
        if not value or "_" in value or (name == "dataset" and "-" in value):
            raise BopFormatError(
                f"{name} name {value!r}: must be non-empty without '_'" + (" or '-'" if name == "dataset" else "")
            )
    return f"{method}_{dataset}-{split}.csv"


def _check_time_per_image(res: Mapping[str, np.ndarray], source: Any, locate: Callable[[int], str]) -> None:
    # The BOP evaluation rejects a file whose rows of one image disagree on the time.
    n = len(res["time"])
    order = np.lexsort((np.arange(n), res["im_id"], res["scene_id"]))
    s, im, tm = res["scene_id"][order], res["im_id"][order], res["time"][order]
    same = (s[1:] == s[:-1]) & (im[1:] == im[:-1])
    bad = np.flatnonzero(same & (tm[1:] != tm[:-1]))
    if bad.size:
        i = int(order[bad[0] + 1])
        raise fail(
            source,
            locate(i),
            f"time {res['time'][i]} differs from another row of "
            f"scene {res['scene_id'][i]}, im_id {res['im_id'][i]}; expected one time "
            "per image",
        )


def _check_results(res: Mapping[str, Any], source: Any, locate: Callable[[int], str]) -> dict[str, np.ndarray]:
    missing = [k for k in ("scene_id", "im_id", "obj_id", "score", "R", "t", "time") if k not in res]
    if missing:
        raise fail(source, None, f"results miss key(s) {missing}")
    n = len(res["score"])
    out = {k: np.asarray(res[k], np.int64).reshape(-1) for k in ("scene_id", "im_id", "obj_id")}
    out["score"] = np.asarray(res["score"], np.float64).reshape(-1)
    out["time"] = np.asarray(res["time"], np.float64).reshape(-1)
    out["R"] = np.asarray(res["R"], np.float64)
    out["t"] = np.asarray(res["t"], np.float64)
    for k, shape in (
        ("scene_id", (n,)),
        ("im_id", (n,)),
        ("obj_id", (n,)),
        ("score", (n,)),
        ("time", (n,)),
        ("R", (n, 3, 3)),
        ("t", (n, 3)),
    ):
        if out[k].shape != shape:
            raise fail(source, None, f"results {k} has shape {out[k].shape}, expected {shape}")
    for k in ("score", "time", "R", "t"):
        bad = np.flatnonzero(~np.isfinite(out[k].reshape(n, -1 if n else 1)).all(axis=1))
        if bad.size:
            raise fail(source, locate(int(bad[0])), f"{k} must be finite")
    check_rotations(out["R"], source, "R", locate)
    _check_time_per_image(out, source, locate)
    return out


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same float64


def write_results_csv(path: str | os.PathLike, results: Mapping[str, Any]) -> None:
    """Write BOP19 results (scene_id, im_id, obj_id, score, R (N,3,3), t (N,3) mm, time s per
    image, -1 unknown) as CSV, atomically."""
    path = Path(path)
    res = _check_results(results, path, lambda i: f"row {i}")
    lines = [RESULTS_HEADER]
    for i in range(len(res["score"])):
        lines.append(
            ",".join(
                (
                    str(res["scene_id"][i]),
                    str(res["im_id"][i]),
                    str(res["obj_id"][i]),
                    _fmt(res["score"][i]),
                    " ".join(map(_fmt, res["R"][i].ravel())),
                    " ".join(map(_fmt, res["t"][i])),
                    _fmt(res["time"][i]),
                )
            )
        )
    atomic.write_text(path, "\n".join(lines) + "\n")


def load_results_csv(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """BOP19 results CSV -> arrays scene_id, im_id, obj_id (int64), score, R (N,3,3),
    t (N,3) mm, time (s per image), in file order."""
    path = require_file(path)
    with open(path, encoding="utf-8-sig") as f:
        lines = f.read().splitlines()
    if not lines or lines[0].strip().replace(" ", "") != RESULTS_HEADER:
        got = lines[0][:80] if lines else "an empty file"
        raise BopFormatError(f"{path}: line 1: expected header {RESULTS_HEADER!r}, got {got!r}")
    line_numbers, cols = [], {k: [] for k in ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")}
    names = RESULTS_HEADER.split(",")
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != 7:
            raise BopFormatError(
                f"{path}: line {n}: expected 7 comma-separated columns ({RESULTS_HEADER}), got {len(fields)}"
            )
        for name, text, width in zip(names, fields, (0, 0, 0, 0, 9, 3, 0)):
            try:
                if width:
                    values = [float(v) for v in text.split()]
                    if len(values) != width:
                        raise BopFormatError(
                            f"{path}: line {n}: column {name}: expected {width} "
                            f"space-separated numbers, got {len(values)}"
                        )
                    cols[name].append(values)
                elif name in ("scene_id", "im_id", "obj_id"):
                    cols[name].append(int(text))
                else:
                    cols[name].append(float(text))
            except ValueError as err:
                if isinstance(err, BopFormatError):
                    raise
                kind = "an integer" if name.endswith("_id") else "numbers"
                raise BopFormatError(
                    f"{path}: line {n}: column {name}: expected {kind}, got {text.strip()[:40]!r}"
                ) from None
        line_numbers.append(n)
    count = len(line_numbers)
    res = {
        "scene_id": np.array(cols["scene_id"], np.int64).reshape(count),
        "im_id": np.array(cols["im_id"], np.int64).reshape(count),
        "obj_id": np.array(cols["obj_id"], np.int64).reshape(count),
        "score": np.array(cols["score"], np.float64).reshape(count),
        "R": np.array(cols["R"], np.float64).reshape(count, 3, 3),
        "t": np.array(cols["t"], np.float64).reshape(count, 3),
        "time": np.array(cols["time"], np.float64).reshape(count),
    }
    return _check_results(res, path, lambda i: f"line {line_numbers[i]}")
