"""Shared test fixtures. Tests make their own tiny data; real data in ../shared/data is optional."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent


def _shared_data() -> Path | None:
    env = os.environ.get("PANOSCAN_SHARED_DATA")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "data"]:
        if cand.is_dir():
            return cand
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (or $PANOSCAN_SHARED_DATA); the test is skipped when it is absent."""
    path = _shared_data()
    if path is None:
        pytest.skip("../shared/data not present (real test material is optional)")
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    """A fixed-seed generator."""
    return np.random.default_rng(12345)
