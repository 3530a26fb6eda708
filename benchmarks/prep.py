"""Throughput of `cvml prep`'s two halves: crops (decode + cut + bicubic) and targets (render).

    .venv/bin/python benchmarks/prep.py [--lmo ../shared/data/lmo] [--seconds 5] [--workers N]

Targets: Renderer.render_target through crop-aware intrinsics at S = 128 (what prep's workers
run), for a ~10k-vertex mesh (an icosphere with vertex colours, 10,242 vertices) at random
poses, and for each real LM-O mesh at its GT poses. Crops: JPEG images (the LM-O test images
re-encoded as quality-95 JPEG, as LineMod PBR stores them) read, cut and resized per sample.
Each figure is measured with one process and with `--workers` processes (default all cores),
timed after a warm-up, all workers starting together. The last line reads
`targets_per_s X crops_per_s Y` (10k-vertex mesh, all workers).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

S = 128
WARMUP = 5


def _random_poses(n: int, seed: int, distance_mm: float = 700.0):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = np.stack([rng.uniform(-80, 80, n), rng.uniform(-60, 60, n), rng.uniform(0.7, 1.3, n) * distance_mm], 1)
    return R, t


def _icosphere_mesh():
    import trimesh

    from cvmljax.bopkit import bop

    sphere = trimesh.creation.icosphere(subdivisions=5, radius=60.0)  # 10,242 vertices, mm
    v = np.asarray(sphere.vertices)
    colors = np.clip(127 + v / 60.0 * 120, 0, 255).astype(np.uint8)
    return bop.PlyMesh(v, np.asarray(sphere.faces, np.int64), colors, np.asarray(sphere.vertex_normals))


def _target_worker(job, barrier, queue):
    """Render job["n"] targets after a warm-up; report (start, end, count) seconds."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if job["pool"]:
        os.environ.setdefault("LP_NUM_THREADS", "0")  # as prep's pool workers
    if job.get("no_msaa"):
        import pyrender.renderer as pr

        ms = pr.glRenderbufferStorageMultisample
        pr.glRenderbufferStorageMultisample = lambda target, samples, *a: ms(target, 0, *a)
    from data_prep import prep
    from data_prep.render import Renderer

    mesh = job["mesh"]() if callable(job["mesh"]) else job["mesh"]
    renderer = Renderer({1: mesh})
    R, t, K = job["R"], job["t"], job["K"]
    n = len(R)

    def one(i):
        window = prep.target_window(mesh.vertices, R[i % n], t[i % n], K)
        return prep.render_window_target(renderer, 1, R[i % n], t[i % n], K, window, S)

    for i in range(WARMUP):
        one(i)
    if barrier is not None:
        barrier.wait()
    start, cpu, count = time.perf_counter(), time.process_time(), 0
    while count < job["count"]:
        one(job["offset"] + count)
        count += 1
    queue.put((start, time.perf_counter(), count, time.process_time() - cpu))


def _crop_worker(job, barrier, queue):
    import cv2

    from cvmljax.core import crop
    from cvmljax.core.images import read_rgb

    if job["pool"]:
        cv2.setNumThreads(1)
    paths, boxes = job["paths"], job["boxes"]

    def one(i):
        image = read_rgb(paths[i % len(paths)])
        return crop.crop_and_resize(image, crop.square_window(boxes[i % len(boxes)]), S)

    for i in range(WARMUP):
        one(i)
    if barrier is not None:
        barrier.wait()
    start, cpu, count = time.perf_counter(), time.process_time(), 0
    while count < job["count"]:
        one(job["offset"] + count)
        count += 1
    queue.put((start, time.perf_counter(), count, time.process_time() - cpu))


def _run(worker, job: dict, workers: int, cpu_ms: list | None = None) -> float:
    """Items per second of `workers` processes running `worker` together (wall clock); appends
    the CPU milliseconds per item (all threads of the processes) to cpu_ms."""
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(workers)
    queue = ctx.Queue()
    procs = []
    for w in range(workers):
        j = {**job, "offset": w * 7919, "pool": True}  # configured as prep's pool workers
        procs.append(ctx.Process(target=worker, args=(j, barrier, queue)))
    for p in procs:
        p.start()
    results = [queue.get() for _ in procs]
    for p in procs:
        p.join()
        if p.exitcode:
            raise RuntimeError(f"benchmark worker failed with exit code {p.exitcode}")
    start = min(r[0] for r in results)
    end = max(r[1] for r in results)
    count = sum(r[2] for r in results)
    if cpu_ms is not None:
        cpu_ms.append(1000 * sum(r[3] for r in results) / count)
    return count / (end - start)


def _calibrate(worker, job: dict, seconds: float, cpu_ms: list) -> tuple[int, float]:
    """One process for about `seconds`: (items per W-process run, items per second)."""
    probe = max(4, int(job.get("probe", 8)))
    rate = _run(worker, {**job, "count": probe}, 1)
    count = max(probe, int(rate * seconds))
    return count, _run(worker, {**job, "count": count}, 1, cpu_ms)


def _jpeg_images(lmo: Path, out: Path):
    import cv2

    from cvmljax.bopkit import bop
    from cvmljax.core.images import read_rgb

    dataset = bop.load_dataset(lmo, "test")
    table = bop.gt_table(dataset)
    paths, boxes = [], []
    for scene_id, im_id, box in zip(table["scene_id"], table["im_id"], table["bbox_visib"]):
        try:
            src = dataset.image_path(int(scene_id), int(im_id))
        except ValueError:
            continue
        dst = out / f"{scene_id:06d}_{im_id:06d}.jpg"
        if not dst.exists():
            cv2.imwrite(str(dst), read_rgb(src)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        if box[2] > 0 and box[3] > 0:
            paths.append(str(dst))
            boxes.append(box.astype(np.float64))
    return paths, boxes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lmo", default=str(REPO.parent / "shared" / "data" / "lmo"))
    parser.add_argument("--seconds", type=float, default=4.0, help="timed seconds per measurement")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument(
        "--no-msaa-row", action="store_true", help="also time the 10k mesh with pyrender's 4x MSAA switched off"
    )
    args = parser.parse_args(argv)
    lmo = Path(args.lmo)
    W = args.workers
    rows = []  # (what, vertices, CPU ms per item, per-second 1 process, per-second W processes)
    K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])

    R, t = _random_poses(64, seed=0)
    job = {"mesh": _icosphere_mesh, "R": R, "t": t, "K": K}
    cpu = []
    count, one = _calibrate(_target_worker, job, args.seconds, cpu)
    many = _run(_target_worker, {**job, "count": count}, W)
    rows.append(("targets, 10k-vertex icosphere", 10242, cpu[-1], one, many))
    ico = (one, many)
    if args.no_msaa_row:
        j = {**job, "no_msaa": True}
        count, one = _calibrate(_target_worker, j, args.seconds, cpu)
        many = _run(_target_worker, {**j, "count": count}, W)
        rows.append(("targets, 10k-vertex, MSAA off*", 10242, cpu[-1], one, many))

    crops = (float("nan"), float("nan"))
    if (lmo / "test_targets_bop19.json").is_file():
        from cvmljax.bopkit import bop

        dataset = bop.load_dataset(lmo, "test")
        table = bop.gt_table(dataset)
        for obj_id in sorted(dataset.models_info):
            mesh = bop.load_ply(lmo / "models" / f"obj_{obj_id:06d}.ply")
            mine = table["obj_id"] == obj_id
            j = {"mesh": mesh, "R": table["cam_R_m2c"][mine][:64], "t": table["cam_t_m2c"][mine][:64], "K": K}
            count, one = _calibrate(_target_worker, {**j, "probe": 6}, args.seconds / 2, cpu)
            rows.append((f"targets, LM-O obj {obj_id}", len(mesh.vertices), cpu[-1], one, float("nan")))
        with tempfile.TemporaryDirectory() as tmp:
            paths, boxes = _jpeg_images(lmo, Path(tmp))
            j = {"paths": paths, "boxes": boxes, "probe": 20}
            count, one = _calibrate(_crop_worker, j, args.seconds, cpu)
            crops = (one, _run(_crop_worker, {**j, "count": count}, W))
            rows.append(("crops, 640x480 JPEG q95 (LM-O images)", 0, cpu[-1], *crops))
    else:
        print(f"(no LM-O data at {lmo}: crops and LM-O meshes not measured)")

    print(f"S = {S}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the end")
    print(f"{'what':<40} {'vertices':>9} {'CPU ms/item':>12} {'per s, 1 proc':>14} {f'per s, {W} procs':>15}")
    for what, nv, ms, a, b in rows:
        print(f"{what:<40} {nv:>9} {ms:>12.1f} {a:>14.1f} {b:>15.1f}")
    print(
        f"(CPU ms/item: all threads of one process; {os.cpu_count()} idle cores would give about "
        f"{os.cpu_count()} x 1000 / that per second)"
    )
    if args.no_msaa_row:
        print("* pyrender's multisampled framebuffer patched to 0 samples in this benchmark only")
    print(f"targets_per_s {ico[1]:.1f} crops_per_s {crops[1]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
