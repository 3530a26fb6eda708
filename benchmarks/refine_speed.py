"""Cost of the mesh refinement (cvmljax.pose.refine) on this CPU, and of the ways to draw an outline.

Per mesh of a BOP models folder (default: the built-in objects, rendered here): one pose's outline
three ways (the refinement's point splat, cv2.fillPoly over every triangle, a pyrender silhouette
through data_prep.render), with the pixels where the splat and fillPoly masks differ; then whole
refinements of renders at known poses (a start 10 % off in depth, 5 degrees off in rotation), one
and eight starting rotations, in ms per instance.

    python benchmarks/refine_speed.py                       # the built-in objects
    python benchmarks/refine_speed.py --models ../shared/data/lmo/models --objects 1 5 8
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import crop, geometry
from cvmljax.pose import refine

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
W, H = 640, 480


def _timed(fn, repeats: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1e3 * (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", help="a BOP models folder (default: the built-in objects)")
    parser.add_argument("--objects", nargs="+", type=int, help="obj_ids of --models (default all)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()

    from data_prep import objects
    from data_prep.render import Renderer, mask_bbox

    if args.models:
        infos = bop.load_models_info(f"{args.models}/models_info.json")
        ids = args.objects or sorted(infos)
        renderer = Renderer.from_models_dir(args.models, ids)
        diameters = {o: float(infos[o].diameter) for o in ids}
    else:
        builtin = objects.builtin_objects()
        renderer = Renderer({o.obj_id: o.mesh for o in builtin})
        ids = [o.obj_id for o in builtin]
        diameters = {o.obj_id: objects.mesh_diameter(o.mesh.vertices) for o in builtin}
    rng = np.random.default_rng(0)
    config = refine.RefineConfig()
    rows = []
    for o in ids:
        vertices = renderer.vertices(o)
        faces = np.asarray(renderer.trimesh(o).faces)
        mesh = refine.make_mesh(o, vertices, diameters[o])
        R = cv2.Rodrigues(rng.normal(size=3))[0]
        t = np.array([0.0, 0.0, 6.0 * diameters[o]])
        projected = crop.bbox_from_points(geometry.project_points(vertices, R, t, K))
        window = refine.refinement_window(projected, mesh, R, t, K, config)
        S = config.window_size
        Kw = crop.window_intrinsics(K, *window, S)

        def splat():
            return refine.outline_points(mesh, R, t, Kw, S, config.contour_points)

        def fill():
            X = vertices @ R.T + t
            uv = X[:, :2] / X[:, 2:] * np.diag(Kw)[:2] + Kw[:2, 2]
            mask = np.zeros((S, S), np.uint8)
            cv2.fillPoly(mask, np.round(uv[faces] * 16).astype(np.int32), 1, shift=4)
            return mask

        def gl():
            return renderer.object_mask(o, R, t, Kw, S, S).mask

        points = splat()[0]
        splat_mask = np.zeros((S, S), np.uint8)
        cv2.fillPoly(splat_mask, [np.round(points * 16).astype(np.int32)], 1, shift=4)
        exact = fill()
        row = {
            "obj_id": o,
            "vertices": len(vertices),
            "faces": len(faces),
            "outline_points_ms": _timed(splat, args.repeats),
            "fillpoly_ms": _timed(fill, max(1, args.repeats // 4)),
            "pyrender_mask_ms": _timed(gl, max(1, args.repeats // 4)),
            "splat_vs_fillpoly_pixels_differing": int(np.sum(splat_mask != exact)),
            "silhouette_pixels": int(exact.sum()),
        }
        # Whole refinements of a render at a known pose.
        fg = renderer.render_target(o, R, t, K, W, H)
        mask = renderer.object_mask(o, R, t, K, W, H).mask
        backdrop = cv2.resize(rng.integers(0, 256, (H // 24, W // 24, 3)).astype(np.uint8), (W, H))
        image = np.where(mask[:, :, None] > 0, fg, backdrop).astype(np.uint8)
        box = np.asarray(mask_bbox(mask), np.float64)
        tilt = cv2.Rodrigues(np.radians(5.0) * np.array([0.6, 0.8, 0.0]))[0]
        starts = np.stack([tilt @ R] + [cv2.Rodrigues(rng.normal(size=3))[0] for _ in range(7)])
        for n in (1, 8):
            row[f"refine_{n}_hypotheses_ms"] = _timed(
                lambda n=n: refine.refine_pose(image, box, K, mesh, starts[:n], t * 1.1, config),
                max(1, args.repeats // 4),
            )
        r = refine.refine_pose(image, box, K, mesh, starts, t * 1.1, config)
        row["refined_depth_error_pct"] = float(100 * abs(r.t[2] - t[2]) / t[2])
        rows.append(row)
        print(" ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
    if args.json:
        from cvmljax.core import atomic

        atomic.write_json(args.json, rows)
    print(json.dumps({k: float(np.median([r[k] for r in rows])) for k in rows[0] if k != "obj_id"}))


if __name__ == "__main__":
    main()
