"""A tiny pose run shared by the pipeline, evaluate, overlays and t-SNE tests (built once per session).

tiny_dataset (tests/conftest.py) -> data_prep.prep shards at 32 px (object 2: train_pbr with
targets, test with the LineMod-like targets file, test_lmo with the BOP19 targets; object 4:
test only, for the t-SNE) -> one epoch of the tiny autoencoder (latent 128, the heads' input
size) -> encode -> heads (a short tiny schedule) -> evaluate test and test_lmo.
Import the fixture into a test module with `from pose_run_fixture import tiny_pose_run`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import pytest

OBJ = 2  # 6 train_pbr instances in the tiny dataset: 5 train / 1 validation
OTHER_OBJ = 4  # crate: a discrete symmetry; test shards only
SIZE = 32
SPLITS = ("train_pbr", "test", "test_lmo")


def ae_config():
    from cvmljax.core import config

    return config.with_overrides(
        config.tiny(),
        "model.latent_dim=128",
        "train.batch_size=2",
        "train.max_epochs=1",
        "train.recon_grid_every=0",
        "train.checkpoint_every_steps=0",
        "train.augment=false",
    )


def heads_config():
    from cvmljax.pose import heads

    return dataclasses.replace(heads.tiny(), max_epochs=300, epochs_per_chunk=300)


@pytest.fixture(scope="session")
def tiny_pose_run(tiny_dataset, tmp_path_factory) -> SimpleNamespace:
    from cvmljax.data import shards
    from cvmljax.run import ae_latents, evaluate, pipeline
    from data_prep import plan, prep

    root = Path(tiny_dataset)
    work = tmp_path_factory.mktemp("pose_run")
    shard_root, run_dir = work / "shards", work / "run"
    targets = {"test": str(root / "test_targets_lm.json"), "test_lmo": str(root / "test_targets_bop19.json")}
    for split in SPLITS:
        objs = [OBJ] if split == "train_pbr" else [OBJ, OTHER_OBJ]
        prep.prep_dataset(
            root, split, objs, shard_root, plan.PrepOptions(image_size=SIZE, targets_file=targets.get(split)), workers=1
        )
    shard = {
        (split, o): shards.shard_dir(shard_root, root.name, split, o, SIZE)
        for split in SPLITS
        for o in (OBJ, OTHER_OBJ)
        if (split, o) != ("train_pbr", OTHER_OBJ)
    }
    ae_latents.train_ae(run_dir, OBJ, shard[("train_pbr", OBJ)], ae_config())
    for split in SPLITS:
        # One batch size for every split: one encoder compile.
        ae_latents.encode_split(run_dir, OBJ, shard[(split, OBJ)], split, batch_size=2)
    pipeline.train_heads(run_dir, OBJ, heads_config())
    reports = {
        split: evaluate.evaluate_run(run_dir, split, crops_per_object=4, images=2) for split in ("test", "test_lmo")
    }
    return SimpleNamespace(
        root=root,
        run_dir=run_dir,
        shard=shard,
        obj_id=OBJ,
        other_obj=OTHER_OBJ,
        reports=reports,
        heads_cfg=heads_config(),
    )
