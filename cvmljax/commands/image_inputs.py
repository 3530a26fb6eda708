"""What `cvml predict` and `cvml track` read alike from their command lines: boxes with their
object ids (`--box X,Y,W,H --obj-id N`, repeatable) and a camera (a JSON file, or the four
intrinsics --fx --fy --cx --cy). Each rule once, with the one-line errors both commands give."""

from __future__ import annotations

import json
from pathlib import Path


def parse_box(text: str) -> list[float]:
    """The four numbers of one --box X,Y,W,H (px)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4:
        raise ValueError(f"--box {text!r}: expected four numbers X,Y,W,H (px)")
    return values


def boxes_with_ids(box_texts, obj_ids):
    """(boxes (N, 4) float64, obj_ids (N,) int64) from the --box and --obj-id lists: one id per box,
    or one id for all."""
    import numpy as np

    boxes = np.array([parse_box(b) for b in box_texts], np.float64).reshape(-1, 4)
    ids = list(obj_ids)
    if len(ids) == 1:
        ids = ids * len(boxes)
    if len(ids) != len(boxes):
        raise ValueError(f"{len(boxes)} --box but {len(obj_ids)} --obj-id: give one id per box (or one for all)")
    return boxes, np.array(ids, np.int64)


def read_camera_json(path) -> object:
    """The parsed camera JSON file (for predictor.camera_from_json)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such camera file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None


def intrinsics(args) -> list:
    """[fx, fy, cx, cy] as given (None where not)."""
    return [getattr(args, k) for k in ("fx", "fy", "cx", "cy")]


def camera_from_intrinsics(fx: float, fy: float, cx: float, cy: float):
    """K (3, 3) of --fx --fy --cx --cy, checked (predictor.check_K)."""
    import numpy as np

    from cvmljax.serve import predictor as pred

    return pred.check_K(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), "--fx/--fy/--cx/--cy")
