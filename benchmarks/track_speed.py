"""End-to-end speed of `cvml track` (cvmljax.tracking.loop.track): 640 x 480 frames, one object.

Decode (an MP4, as a user's video), crop, encode + heads + depth KNN, draw, encode the video
(mp4v) and the outputs' rewrites, per frame, for the demo's network (32 px CVML-base, width 1/4)
and the lmo preset's (64 px), with the 3D box overlay and with the mesh drawn (--models), and
--follow with the mesh. The frames are a rendered sequence of the figure (data_prep.sequence).

Weights are random (speed does not depend on them) except where the poses land: the centre MLP's
last layer is set to give the object's true centre in the first frame and the depth KNN its true
depth, so that the mesh is drawn where and as large as the object is (a trained predictor's
figures: pass --predictor DIR). Prints one line per configuration:

    track_speed NET MODE frames=N fps=F cpu_ms_per_frame=C decode=MS crop=MS network=MS ...

(wall ms per frame per stage; C: the process's CPU time per frame, all threads, which moves less
than wall time when other work shares the cores) after a warm-up run of the same configuration
(compiling the network).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import numpy as np


def random_predictor(model_cfg, obj_id: int, K, model_box, centre_px, depth_mm, seed: int = 0):
    """A Predictor of one object with model_cfg's architecture, random weights, pinned centre and depth."""
    from flax import nnx

    from cvmljax.nn import models
    from cvmljax.pose import heads, knn
    from cvmljax.serve import network
    from cvmljax.serve import predictor as pred

    model = models.build_autoencoder(model_cfg, nnx.Rngs(seed))
    L = model_cfg.latent_dim
    k_rot, k_cen = jax.random.split(jax.random.key(seed))
    centre = heads.init_centre_head(k_cen, L)
    last = dict(centre.layers[-1])
    last["kernel"] = np.zeros_like(last["kernel"])
    last["bias"] = np.asarray(centre_px, np.float32)
    centre = centre._replace(layers=(*centre.layers[:-1], last))
    weights = network.weights_from_model(model, model_cfg, heads.init_rotation_head(k_rot, L), centre)
    rng = np.random.default_rng(seed)
    # The demo's ~1,400 training crops per object, all at the object's depth.
    features = np.concatenate(
        [rng.normal(size=(1400, L)), rng.uniform(40, 120, (1400, 2)), rng.uniform(0.2, 0.8, (1400, 1))], 1
    )
    depth = knn.KnnDepthModel(features, np.full(1400, float(depth_mm)), 5)
    obj = network.ObjectPredictor(
        obj_id, model_cfg, weights, network.jitted_network(model_cfg), depth, None, np.asarray(K), {}, model_box
    )
    return pred.Predictor(
        objects={obj_id: obj}, backend="model", source=f"random {model_cfg.arch} {model_cfg.image_size} px"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150, help="frames per timed run")
    parser.add_argument("--sequence", help="a sequence root (cvml synth --sequence) to reuse; default: render one")
    parser.add_argument("--predictor", help="time this predictor folder / run (its obj 1) instead of random nets")
    parser.add_argument("--nets", nargs="+", default=["demo", "lmo"], choices=["demo", "lmo"])
    args = parser.parse_args()

    from cvmljax.bopkit import bop
    from cvmljax.core import config as ae_config
    from cvmljax.core import geometry, images
    from cvmljax.core.presets import PRESETS
    from cvmljax.serve import network
    from cvmljax.serve import predictor as pred
    from cvmljax.tracking import boxes as track_boxes
    from cvmljax.tracking import loop as track_loop
    from cvmljax.tracking import mesh_overlay as mo
    from cvmljax.tracking import sequence as track_seq
    from cvmljax.tracking import video

    work = Path(tempfile.mkdtemp(prefix="track_speed_"))
    root = Path(args.sequence) if args.sequence else work / "seq"
    if not args.sequence:
        from data_prep import sequence

        start = time.perf_counter()
        sequence.generate_sequence(root, 60, objects=["figure"], progress=False)
        print(f"rendered a 60-frame sequence in {time.perf_counter() - start:.1f} s -> {root}")
    seq = track_seq.load_sequence(root)
    obj_id = 1
    pose = next(p for p in seq["gt"][0] if p.obj_id == obj_id)
    box = np.asarray(next(i for p, i in zip(seq["gt"][0], seq["info"][0]) if p.obj_id == obj_id).bbox_visib, float)
    frames = [images.read_rgb(seq["rgb"] / f"{i:06d}.jpg") for i in sorted(seq["gt"])]
    clip = work / "clip.mp4"
    with video.Mp4Writer(clip, 30.0, (frames[0].shape[1], frames[0].shape[0])) as writer:
        for k in range(args.frames):
            writer.write(frames[k % len(frames)])
    info = bop.load_models_info(root / "models" / "models_info.json")[obj_id]
    meshes = mo.load_draw_meshes(root / "models", [obj_id])
    centre = geometry.centre_from_translation(pose.cam_t_m2c, seq["K"])
    if args.predictor:
        predictors = {"given": pred.load_predictor(args.predictor)}
    else:
        nets = {"demo": PRESETS["demo"].ae().model, "lmo": ae_config.lmo().model}
        predictors = {
            name: random_predictor(
                nets[name], obj_id, seq["K"], network.ModelBox.from_info(info), centre, pose.cam_t_m2c[2]
            )
            for name in args.nets
        }
    modes = {
        "box": dict(follow=False, meshes=None),
        "mesh": dict(follow=False, meshes=meshes),
        "follow+mesh": dict(follow=True, meshes=meshes),
    }
    for name, predictor in predictors.items():
        for mode, opts in modes.items():
            for run in ("warm-up", "timed"):
                policy = (
                    track_boxes.FollowBoxes([box], [obj_id], track_boxes.model_extents(predictor, opts["meshes"]))
                    if opts["follow"]
                    else track_boxes.FixedBoxes([box], [obj_id])
                )
                cpu = time.process_time()
                with video.open_source(clip) as source:
                    summary = track_loop.track(
                        predictor,
                        source,
                        policy,
                        seq["K"],
                        work / f"{name}_{mode}",
                        meshes=opts["meshes"],
                        max_frames=10 if run == "warm-up" else None,
                        progress=False,
                        echo=lambda _: None,
                    )
                cpu = time.process_time() - cpu
            stages = " ".join(f"{k}={v['ms_per_frame']:.2f}" for k, v in summary["stages"].items())
            lost = f" lost_frames={summary['lost_frames']}" if opts["follow"] else ""
            cpu_ms = 1000.0 * cpu / summary["frames"]
            print(
                f"track_speed {name} {mode} frames={summary['frames']} fps={summary['frames_per_s']:.1f} "
                f"cpu_ms_per_frame={cpu_ms:.1f} {stages}{lost}"
            )
    cfg_note = {name: dataclasses.asdict(p.objects[obj_id].model_config) for name, p in predictors.items()}
    print(f"nets: {cfg_note}")


if __name__ == "__main__":
    main()
