"""Shared test helpers: the third-party data folder (skipped cleanly when absent)."""
import os
from pathlib import Path

import pytest

_CANDIDATES = [
    os.environ.get("SPACEDEFORM_SHARED_DATA", ""),
    str(Path(__file__).resolve().parents[2] / "shared" / "data"),
    "/work/shared/data",
]


def shared_data_dir():
    """The folder of real third-party test files, or None when this machine has none."""
    for candidate in _CANDIDATES:
        if candidate and Path(candidate, "SOURCES.md").is_file():
            return Path(candidate)
    return None


def shared_data(relative):
    """Path of ``relative`` inside the shared data folder; skips the test when it is absent."""
    root = shared_data_dir()
    if root is None or not (root / relative).is_file():
        pytest.skip(f"shared test data {relative} not available")
    return root / relative
