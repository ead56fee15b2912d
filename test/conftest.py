"""Shared fixtures: real-data fixtures from ../shared/data/real skip cleanly when that folder is absent; tests
marked ``cuda`` skip cleanly without a CUDA device (``pytest -m cuda`` runs them alone: scripts/gpu_check.sh)."""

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


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: needs a CUDA device (skipped without one; scripts/gpu_check.sh)")


def pytest_collection_modifyitems(config, items):
    marked = [item for item in items if item.get_closest_marker("cuda")]
    if not marked:
        return
    import torch

    if not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="no CUDA device")
        for item in marked:
            item.add_marker(skip)
