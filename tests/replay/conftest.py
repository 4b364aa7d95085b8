"""Fixtures of the replay tests: a short recorded episode, CityFlow, headless Chromium."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from c2t_env.oracle import OracleUnavailableError, install_cityflow

#: The recorded episode: MaxPressure on grid_3x4 for 120 s (121 states, 2 chunks of 60 steps).
SECONDS = 120.0


@pytest.fixture(scope="session")
def grid_replay(tmp_path_factory) -> Path:
    """A replay of MaxPressure on grid_3x4, 120 s, with captions (as ``c2t replay record``)."""
    from c2t_env.replay.cli import record_controller
    from recipes.replay import caption_annotator

    out = tmp_path_factory.mktemp("replay") / "grid_mp.c2treplay"
    record_controller("grid_3x4", "maxpressure", out, seconds=SECONDS, annotate=caption_annotator())
    return out


@pytest.fixture(scope="session")
def cityflow():
    """The ``cityflow`` module; skipped where it cannot be had, failed under
    ``C2T_REQUIRE_ORACLE=1`` (CI)."""
    try:
        return install_cityflow()
    except OracleUnavailableError as exc:
        if os.environ.get("C2T_REQUIRE_ORACLE") == "1":
            pytest.fail(f"C2T_REQUIRE_ORACLE=1 but CityFlow is unavailable: {exc}")
        pytest.skip(str(exc))


@pytest.fixture(scope="session")
def chromium() -> str:
    """The headless browser (Debian's ``chromium``); skipped where it is missing, failed under
    ``C2T_REQUIRE_BROWSER=1`` (CI)."""
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        msg = "chromium is not installed (apt-get install -y chromium); the viewer test needs it"
        if os.environ.get("C2T_REQUIRE_BROWSER") == "1":
            pytest.fail(f"C2T_REQUIRE_BROWSER=1 but {msg}")
        pytest.skip(msg)
    return path
