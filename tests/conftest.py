"""Shared test fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path | None:
    """The folder of small real recordings: $VISIODOMETRY_SHARED_DATA or ../shared/data."""
    env = os.environ.get("VISIODOMETRY_SHARED_DATA")
    path = Path(env) if env else ROOT.parent / "shared" / "data"
    return path if path.is_dir() else None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ``../shared/data``; skips the test, saying why, where it is absent (session
    scope, so that module fixtures may read real data once)."""
    path = shared_data_dir()
    if path is None:
        pytest.skip(
            "real recordings not found: ../shared/data is absent in this clone "
            "(set VISIODOMETRY_SHARED_DATA to its location to run this test)"
        )
    return path
