"""Fixtures of the differential tests against CityFlow.

The ``cityflow`` fixture imports CityFlow, building it first from its source folder
(``$C2T_CITYFLOW_SRC``, default ``../shared/oracles/cityflow``) into the test environment if it is
not installed; the build is a ``pip install``, so an environment builds it once. Where it cannot
be had the tests are skipped, except when ``C2T_REQUIRE_ORACLE=1`` (set by ``.ci/run``): then they
fail, so CI never silently skips the comparison with CityFlow.
"""

from __future__ import annotations

import os

import pytest

from c2t_env.oracle import OracleUnavailableError, install_cityflow


@pytest.fixture(scope="session")
def cityflow():
    """The ``cityflow`` module (built on first use)."""
    try:
        return install_cityflow()
    except OracleUnavailableError as exc:
        if os.environ.get("C2T_REQUIRE_ORACLE") == "1":
            pytest.fail(f"C2T_REQUIRE_ORACLE=1 but CityFlow is unavailable: {exc}")
        pytest.skip(str(exc))
