"""Shared fixtures: real-data fixtures from ../shared/data/real skip cleanly when that folder is absent."""

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
REAL_DATA = REPO_ROOT.parent / "shared" / "data" / "real"


@pytest.fixture
def real_data() -> Path:
    """Folder of the real scans (../shared/data/real); skips the test when it is not beside the clone."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real-data fixtures not present at {REAL_DATA}")
    return REAL_DATA


@pytest.fixture
def rng():
    import numpy as np

    return np.random.default_rng(12345)
