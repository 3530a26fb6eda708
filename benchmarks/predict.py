"""Inference speed of cvmljax.serve.predictor.estimate_poses on this machine, per architecture.

Paper-size networks (128x128 crops, latent 128, full width) with random weights, paper-size
heads, and a depth KNN over --knn-points random training features (36,000 ~ the 90 % training
share of LineMod's ~40k PBR crops per object). Timings are wall-clock medians after warm-up
(the first calls compile every bucket used).

  single crop     estimate_poses with one box on a 640x480 image: crop, jitted network (batch
                  bucket 1), KNN depth, Eq. 5-6 (and its parts: crop, network, KNN)
  batched         estimate_poses with --batch boxes on one image: crops per second

    .venv/bin/python benchmarks/predict.py                      # base, resnet18
    .venv/bin/python benchmarks/predict.py --archs base --repeats 50 --json out.json
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import numpy as np
from flax import nnx

from cvmljax.core import atomic, crop
from cvmljax.core.config import ModelConfig
from cvmljax.nn import models
from cvmljax.pose import heads, knn, readout
from cvmljax.serve import network
from cvmljax.serve import predictor as pred

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def build_object(arch: str, image_size: int, knn_points: int, seed: int = 0) -> pred.ObjectPredictor:
    cfg = ModelConfig(arch=arch, image_size=image_size)
    model = models.build_autoencoder(cfg, nnx.Rngs(seed))
    k_rot, k_cen = jax.random.split(jax.random.key(seed))
    rng = np.random.default_rng(seed)
    L = cfg.latent_dim
    features = np.concatenate(
        [
            rng.normal(size=(knn_points, L)),
            rng.uniform(20, 200, (knn_points, 2)),
            rng.uniform(0.5, 5.0, (knn_points, 1)),
        ],
        axis=1,
    )
    depth = knn.KnnDepthModel(features, rng.uniform(400, 1500, knn_points), k=5)
    return pred.ObjectPredictor(
        obj_id=1,
        model_config=cfg,
        weights=network.weights_from_model(model, cfg, heads.init_rotation_head(k_rot), heads.init_centre_head(k_cen)),
        network=network.jitted_network(cfg),
        depth=depth,
        codebook=None,
        K_train=K,
        heads_config={},
    )


def median_seconds(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_arch(arch: str, image_size: int, knn_points: int, repeats: int, batch: int, batch_repeats: int) -> dict:
    obj = build_object(arch, image_size, knn_points)
    predictor = pred.Predictor(objects={1: obj}, backend="model", source="benchmark")
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    box = np.array([[250.0, 180.0, 90.0, 110.0]])
    xy = rng.uniform(0, 400, (batch, 2))
    boxes = np.concatenate([xy, rng.uniform(40, 200, (batch, 2))], axis=1)
    boxes[:, 2] = np.minimum(boxes[:, 2], 640 - boxes[:, 0])
    boxes[:, 3] = np.minimum(boxes[:, 3], 480 - boxes[:, 1])

    crop1 = pred.cut_crops(image, box, image_size)
    mu1 = pred.run_network(obj, crop1, box)[0]
    single = median_seconds(lambda: pred.estimate_poses(predictor, image, box, K, [1]), repeats)
    part_crop = median_seconds(lambda: pred.cut_crops(image, box, image_size), repeats)
    part_net = median_seconds(lambda: pred.run_network(obj, crop1, box), repeats)
    part_knn = median_seconds(
        lambda: readout.predict_depth(obj.depth, mu1, box, crop.crop_scale(box, image_size)), repeats
    )
    batched = median_seconds(
        lambda: pred.estimate_poses(predictor, image, boxes, K, np.ones(batch, np.int64)), batch_repeats, warmup=1
    )
    return {
        "arch": arch,
        "image_size": image_size,
        "params": models.count_params(models.build_autoencoder(obj.model_config, nnx.Rngs(0))),
        "single_ms": 1e3 * single,
        "crop_ms": 1e3 * part_crop,
        "network_ms": 1e3 * part_net,
        "knn_ms": 1e3 * part_knn,
        "batch": batch,
        "batched_crops_per_s": batch / batched,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--archs", default="base,resnet18", help="comma-separated: base, resnet18, resnet34, aae")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--knn-points", type=int, default=36000)
    parser.add_argument("--repeats", type=int, default=30, help="timed single-crop calls (median)")
    parser.add_argument("--batch", type=int, default=32, help="boxes per image in the batched run")
    parser.add_argument("--batch-repeats", type=int, default=3)
    parser.add_argument("--json", help="also write the rows as JSON here")
    args = parser.parse_args(argv)

    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPU(s), jax {jax.__version__} "
        f"on {jax.devices()[0].platform}; load average {os.getloadavg()[0]:.1f} (shared machine)"
    )
    rows = []
    header = (
        f"{'arch':9} {'px':>4} {'params':>11} {'single ms':>10} {'crop':>6} {'net':>8} {'knn':>6} "
        f"{'batch':>6} {'crops/s':>8}"
    )
    print(header)
    for arch in args.archs.split(","):
        r = bench_arch(arch.strip(), args.image_size, args.knn_points, args.repeats, args.batch, args.batch_repeats)
        rows.append(r)
        print(
            f"{r['arch']:9} {r['image_size']:4d} {r['params']:11,d} {r['single_ms']:10.1f} {r['crop_ms']:6.2f} "
            f"{r['network_ms']:8.1f} {r['knn_ms']:6.1f} {r['batch']:6d} {r['batched_crops_per_s']:8.1f}",
            flush=True,
        )
    print(f"# load average after: {os.getloadavg()[0]:.1f}")
    if args.json:
        atomic.write_json(args.json, {"rows": rows, "load_average": os.getloadavg()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
