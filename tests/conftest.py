"""Shared test fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "issue12(case): the check of a case of issue 12 (tests/issue12.py)"
    )


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark the test of every case of issue 12 ``issue12``: ``pytest -m issue12`` runs the
    whole catalogue (``tests/issue12.py``), each check once, where it lives."""
    from tests.issue12 import CASES

    for item in items:
        node = item.nodeid.removeprefix("tests/")
        for case in CASES:
            whole = "::" not in case.test
            if (
                node == case.test
                or (whole and node.startswith(case.test))
                or ("[" not in case.test and node.split("[")[0] == case.test)
            ):
                item.add_marker(pytest.mark.issue12(case.name))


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
