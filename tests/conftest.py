"""Shared test configuration: strict JAX numerics, the ../shared data, a temporary workspace."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
LMO_ROOT = SHARED / "data" / "lmo"


# The slowest files first: pytest-xdist's loadfile hands out whole files in collection order, so a
# long file taken last would keep one worker busy after the other has finished.
SLOWEST_FIRST = ("test_demo.py", "test_train.py", "test_ae_pool.py", "test_pipeline.py", "test_track.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOWEST_FIRST)))  # stable: files keep their order


@pytest.fixture(scope="session", autouse=True)
def shared_compilation_cache(tmp_path_factory):
    """One persistent jax compilation cache for the whole run, shared by both xdist workers and
    the subprocesses they start (the same tiny steps compile in many files): a compile is the
    same executable from the cache as fresh, so no figure depends on it. Tests that set their
    own cache restore this one."""
    root = tmp_path_factory.getbasetemp()
    shared = root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root
    cache = shared / "jax_compilation_cache"
    cache.mkdir(exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    yield cache


@pytest.fixture(scope="session")
def lmo_root() -> Path:
    """The real LM-O data of ../shared; tests using it skip where it is absent (a user's clone)."""
    if not (LMO_ROOT / "test_targets_bop19.json").is_file():
        pytest.skip(f"real LM-O data not found at {LMO_ROOT} (only present in the project checkout)")
    return LMO_ROOT


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A synthetic BOP dataset root (tiny preset, seed 0: 6 built-in objects; train_pbr, test
    (LineMod-like, scene_id = obj_id) and test_lmo (LM-O-like, targets in
    test_targets_bop19.json)), generated once per session by data_prep.synth. The plane recipe
    (generator version 1) keeps the counts the pose-run tests were written for; the room recipe
    has its own tests (test_rooms, test_synth, test_demo)."""
    from data_prep import synth

    root = tmp_path_factory.mktemp("tiny_dataset") / "synth"
    synth.generate(root, preset="tiny", seed=0, workers=1, scene_recipe="plane", progress=False)
    return root


@pytest.fixture(scope="session")
def train_shard(tiny_dataset, tmp_path_factory) -> Path:
    """prep's training shard folder of one object of the tiny dataset (pose_run_fixture.OBJ at
    SIZE px: 6 instances, 5 train / 1 validation), with its visible masks and the photo-bank
    patches; read-only for the tests that train on it."""
    from pose_run_fixture import OBJ, SIZE

    from cvmljax.data import shards
    from data_prep import plan, prep

    out = tmp_path_factory.mktemp("train_shard")
    prep.prep_dataset(tiny_dataset, "train_pbr", [OBJ], out, plan.PrepOptions(image_size=SIZE), workers=1)
    return shards.shard_dir(out, tiny_dataset.name, "train_pbr", OBJ, SIZE)
