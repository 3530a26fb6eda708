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


@pytest.fixture(scope="session")
def lmo_root() -> Path:
    """The real LM-O data of ../shared; tests using it skip where it is absent (a user's clone)."""
    if not (LMO_ROOT / "test_targets_bop19.json").is_file():
        pytest.skip(f"real LM-O data not found at {LMO_ROOT} (only present in the project checkout)")
    return LMO_ROOT
