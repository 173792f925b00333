"""Shared test helpers: seeded randomness and pose comparison that handles quaternion sign."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# Offscreen rendering must never look for a display in tests.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

settings.register_profile(
    "default", deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("ci", deadline=None, max_examples=150, derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "default")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def _shared_dir():
    from pathlib import Path

    env = os.environ.get("WORKBENCH_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"


#: Data no part of the project made (scanned meshes, real photos): ``shared/`` beside the
#: checkout (CI lays a copy there), or the folder named by ``WORKBENCH_SHARED``.
SHARED_DIR = _shared_dir()


@pytest.fixture
def shared_dir():
    """The ``shared/`` data folder; the test fails (not skips) when it is missing, since the
    figures measured on data the project did not make must not silently disappear."""
    if not SHARED_DIR.is_dir():
        pytest.fail(f"shared data folder not found at {SHARED_DIR} (set WORKBENCH_SHARED)")
    return SHARED_DIR
