"""How far the depth KNN alone lets ADD(S) go, against training crops per object.

    .venv/bin/python studies/depth_ceiling.py runs/bench [--sizes 300,1000,3000] [--splits test,test_lmo]

For each object of a pose run (its encoded latents) and each training-set size n (the learning
curve's nested random subsets of the training latents, then all of them), the depth KNN of
docs/method.md, Heads and KNN (distance-weighted, K picked on validation rows from 1..19) predicts
t_z of the test crops, and t_x, t_y follow from the GT 2D centre (Eq. 5-6). With the GT rotation
as well, ADD is then just the translation error, so
the share of test instances under 10 % of the diameter is the ceiling of ADD(S) accuracy that
the depth read-out leaves any rotation read-out (cvml or codebook) with. Three feature sets:

  latent   [mu, w, h, s]: the method's own features (docs/method.md, Heads and KNN: unscaled, as the reference);
  box      [w, h, s]: the box alone;
  oracle   [c R_gt, w, h, s]: a perfect orientation code in place of mu (c makes its distances
           the size of mu's), what the best possible autoencoder would give the KNN;
  size_ratio  the size-ratio read-out (`train-heads --set heads.depth_readout=size_ratio`,
           cvmljax.pose.readout.predict_depth): neighbours in [standardised mu, log(w / h)], each
           neighbour's t_z times its box diagonal over the query's: depth from "same view,
           other size" instead of a neighbour at the same depth.

Prints a table per split, then `depth_ceiling SPLIT latent=A box=B oracle=C size_ratio=D` for the largest n
(mean over objects, 0..1).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import geometry
from cvmljax.pose import readout
from cvmljax.run import ae_latents, learning_curve, run_layout


def _features(kind: str, lat: ae_latents.Latents, rot_scale: float) -> np.ndarray:
    m = lat.meta
    full = readout.knn_features(lat.mu, m["crop_box"], m["crop_scale"])
    box = full[:, -3:]
    if kind == "latent":
        return full
    if kind == "box":
        return box
    return np.concatenate([rot_scale * m["cam_R_m2c"].reshape(len(lat), 9), box], axis=1)


KINDS = ("latent", "box", "oracle", "size_ratio")


def _typical_distance(x: np.ndarray, rng, pairs: int = 2000) -> float:
    i, j = rng.integers(0, len(x), (2, pairs))
    return float(np.median(np.linalg.norm(x[i] - x[j], axis=1)))


def ceiling(run_dir: Path, obj_id: int, sizes, splits, seed: int = 0) -> dict:
    """{split: {kind: [accuracy per size]}}, plus the sizes used, for one object. The subsets are
    the learning curve's (cvmljax.run.learning_curve.nested_subsets), then every training crop."""
    rng = np.random.default_rng([seed, obj_id])
    train_lat = ae_latents.load_latents(run_dir, obj_id, "train_pbr")
    tests = {s: ae_latents.load_latents(run_dir, obj_id, s) for s in splits}
    root = Path(train_lat.info["source_root"])
    info = bop.load_models_info(bop.eval_models_dir(root) / "models_info.json")[obj_id]
    # A rotation code as far apart as the latents are: mu's typical pair distance over R's.
    mu_d = _typical_distance(train_lat.mu, rng)
    R_d = _typical_distance(train_lat.meta["cam_R_m2c"].reshape(len(train_lat), 9), rng)
    rot_scale = mu_d / R_d
    subsets = list(learning_curve.nested_subsets(train_lat, sizes, seed, obj_id))
    subsets.append((int((~train_lat.is_val).sum()), ~train_lat.is_val, train_lat.is_val))
    out = {"sizes": [n for n, _, _ in subsets], "splits": {}}
    for kind in KINDS:
        f_train = None if kind == "size_ratio" else _features(kind, train_lat, rot_scale)
        for _, tr, va in subsets:
            if kind == "size_ratio":
                model, _, K_train = readout.fit_depth(train_lat.mu, train_lat.meta, tr, va, "size_ratio")
            else:
                model, _, K_train = readout.fit_depth_on(f_train, train_lat.meta, tr, va)
            for s, t in tests.items():
                tm = t.meta
                if kind == "size_ratio":
                    t_z = readout.predict_depth(model, t.mu, tm["crop_box"], tm["crop_scale"])
                else:
                    t_z = model.predict(_features(kind, t, rot_scale))
                t_z = t_z * geometry.depth_camera_ratio(tm["K"], K_train)
                c_gt = geometry.centre_from_translation(tm["cam_t_m2c"], tm["K"])
                t_est = geometry.translation_from_centre_depth(c_gt, t_z, tm["K"])
                err = np.linalg.norm(t_est - tm["cam_t_m2c"], axis=1)
                out["splits"].setdefault(s, {}).setdefault(kind, []).append(float(np.mean(err < 0.1 * info.diameter)))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--sizes", default="100,300,1000,3000")
    parser.add_argument("--splits", default="test,test_lmo")
    args = parser.parse_args(argv)
    sizes = sorted(int(s) for s in args.sizes.split(","))
    splits = [s for s in args.splits.split(",") if s]
    results = {o: ceiling(args.run_dir, o, sizes, splits) for o in run_layout.run_objects(args.run_dir)}
    for s in splits:
        print(
            f"\n{s}: share of test instances with the translation error under 10 % of the diameter "
            f"(GT rotation and centre, KNN depth)"
        )
        print(f"{'object':>7}{'crops':>8}" + "".join(f"{k:>11}" for k in KINDS))
        for o, r in results.items():
            for i, n in enumerate(r["sizes"]):
                row = r["splits"][s]
                print(f"{o:>7}{n:>8}" + "".join(f"{row[k][i]:>11.3f}" for k in KINDS))
    for s in splits:
        last = {k: np.mean([r["splits"][s][k][-1] for r in results.values()]) for k in KINDS}
        print(f"depth_ceiling {s} " + " ".join(f"{k}={last[k]:.3f}" for k in KINDS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
