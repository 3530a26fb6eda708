"""Images per second of one synthetic training scene, plane recipe against room recipe.

    .venv/bin/python benchmarks/synth_speed.py [--rounds 2]

One process, 640x480, the demo preset's first two training scenes of four built-in objects: the
first scene warms the renderer (GL context, meshes, photo bank), the second is timed. Rounds
alternate the recipes so that a change in the machine's load hits both.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from data_prep import objects, synth


def scene_rate(root: Path, recipe: str) -> float:
    """Images per second of the demo preset's second training scene under `recipe`."""
    built = objects.builtin_objects(["figure", "mug", "plate", "crate"])
    objects.write_models(root, built)
    for split in synth.SPLITS:
        (root / split).mkdir(exist_ok=True)
    jobs = synth.plan_jobs(
        root, synth.PRESETS["demo"], 0, "upright", tuple(o.obj_id for o in built), scene_recipe=recipe
    )[:2]
    synth.render_scene_job(jobs[0])
    start = time.perf_counter()
    synth.render_scene_job(jobs[1])
    return jobs[1].n_images / (time.perf_counter() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    for _ in range(args.rounds):
        for recipe in ("plane", "room"):
            root = Path(tempfile.mkdtemp(prefix=f"synth_speed_{recipe}_"))
            try:
                print(f"{recipe}: {scene_rate(root, recipe):.2f} images/s (one process, 640x480)", flush=True)
            finally:
                shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
