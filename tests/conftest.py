"""Shared test fixtures.

Tests that need the real CityFlow datasets use the ``data_dir`` fixture. Where ``C2T_DATA_DIR`` is
unset or missing they are skipped, except when ``C2T_REQUIRE_DATA=1`` (set by ``.ci/run``): then a
missing dataset fails the test, so CI never silently skips what it is meant to check.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import c2t_env  # noqa: F401  (first: it sets the OpenMP wait policy before torch loads)


def _data_dir() -> Path | None:
    value = os.environ.get("C2T_DATA_DIR")
    if not value:
        return None
    path = Path(value)
    return path if path.is_dir() else None


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The real datasets' folder (``C2T_DATA_DIR``)."""
    path = _data_dir()
    if path is None:
        msg = "C2T_DATA_DIR is not set to an existing folder; the real CityFlow datasets are needed"
        if os.environ.get("C2T_REQUIRE_DATA") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return path
