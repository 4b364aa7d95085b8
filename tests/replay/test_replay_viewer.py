"""The viewer in a real browser: headless Chromium loads the served page, goes to a step, and
the screenshot shows roads, vehicles and signal lights; a script failure fails the test.

Set ``C2T_WRITE_DOCS=1`` to also save the screenshot as ``docs/replay_viewer.png`` (the README's
picture); otherwise the test writes nothing in the tree.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from c2t_env.replay.server import ReplayServer

WINDOW = (1400, 760)
STEP = 110
DOCS_SHOT = Path(__file__).resolve().parents[2] / "docs" / "replay_viewer.png"


def _browser(chromium: str, profile: Path, url: str, *action: str) -> subprocess.CompletedProcess:
    flags = [
        chromium,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--hide-scrollbars",
        f"--user-data-dir={profile}",
        f"--window-size={WINDOW[0]},{WINDOW[1]}",
        "--virtual-time-budget=20000",
        *action,
        url,
    ]
    return subprocess.run(flags, capture_output=True, text=True, timeout=90, check=False)


def _title(dom: str) -> str:
    found = re.search(r"<title>(.*?)</title>", dom, re.S)
    return found.group(1) if found else ""


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB")).astype(np.int32)


def _count(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 12) -> int:
    return int((np.abs(img - np.array(rgb)).max(axis=-1) <= tol).sum())


def test_endpoints_serve_the_page_and_the_data(grid_replay):
    with ReplayServer([grid_replay]) as server:
        page = urllib.request.urlopen(server.url).read().decode()
        assert "viewer.js" in page and "http" not in page.replace(server.url, "").split("<body")[1]
        info = json.load(urllib.request.urlopen(server.url + "api/replays"))
        assert info[0]["n_steps"] == 121 and info[0]["chunks"] == [[0, 60], [60, 60], [120, 1]]
        net = json.load(urllib.request.urlopen(server.url + "api/0/network"))
        assert len(net["signals"]) == 12 and len(net["lanes"]) == len(net["lane_width"])
        body = urllib.request.urlopen(server.url + "api/0/chunk/1").read()
        n = int.from_bytes(body[:4], "little")
        meta = json.loads(body[4 : 4 + n])
        assert meta["first_step"] == 60 and meta["n_steps"] == 60
        assert (4 + n) % 4 == 0 and all(spec[3] % 4 == 0 for spec in meta["arrays"])
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(server.url + "api/0/chunk/9")


def test_the_page_draws_the_episode_in_chromium(grid_replay, chromium, tmp_path):
    with ReplayServer([grid_replay, grid_replay]) as server:  # side by side, in sync
        url = f"{server.url}?step={STEP}"
        # ?hover=5: the tooltip of signal 5, its caption from the record
        dom = _browser(chromium, tmp_path / "profile", f"{url}&hover=5", "--dump-dom")
        title = _title(dom.stdout)
        assert title == f"c2t replay: ready step {STEP}", (title, dom.stderr[-2000:])
        assert 'data-status="ready"' in dom.stdout
        tooltip = re.search(r'<div id="tooltip"[^>]*>(.*?)</div>\s*<script', dom.stdout, re.S)
        assert tooltip and "(signal 5)" in tooltip.group(1) and "phase " in tooltip.group(1)
        shot = tmp_path / "viewer.png"
        run = _browser(chromium, tmp_path / "profile", url, f"--screenshot={shot}")
        assert shot.exists(), run.stderr[-2000:]
        if os.environ.get("C2T_WRITE_DOCS") == "1":
            DOCS_SHOT.parent.mkdir(exist_ok=True)
            _browser(chromium, tmp_path / "profile", f"{url}&hover=5", f"--screenshot={DOCS_SHOT}")
    img = _pixels(shot)
    assert img.shape[:2] == (WINDOW[1], WINDOW[0])
    # no error overlay; roads, vehicles by speed, green and red lights, signal discs
    assert _count(img, (213, 0, 0), 20) < 50
    assert _count(img, (0xA0, 0xA0, 0xA0), 6) > 3000  # lanes
    moving = _count(img, (0x00, 0xBC, 0xD4), 40) + _count(img, (0x1E, 0x88, 0xE5), 40)
    assert moving > 200  # vehicles, coloured by speed
    assert _count(img, (0x00, 0xC8, 0x53), 25) > 30  # green lights
    assert _count(img, (0xFF, 0x17, 0x44), 25) > 30  # red lights
    assert _count(img, (0x1B, 0x5E, 0x20), 10) + _count(img, (0x0D, 0x47, 0xA1), 10) > 50  # phases
    # both views drew: the right half holds as many lane pixels (grey, antialiased edges
    # included: the two canvases differ by a pixel in width) as the left
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    grey = (abs(r - g) < 10) & (abs(g - b) < 10) & (r >= 120) & (r <= 200)
    half = WINDOW[0] // 2
    left, right = int(grey[:, :half].sum()), int(grey[:, half:].sum())
    assert left > 5000 and abs(left - right) < 0.1 * left


def test_a_script_failure_shows_and_is_detected(grid_replay, chromium, tmp_path):
    with ReplayServer([grid_replay]) as server:
        dom = _browser(chromium, tmp_path / "profile", f"{server.url}?step=abc", "--dump-dom")
    title = _title(dom.stdout)
    assert title.startswith("c2t replay: error:") and "step=" in title, title
    assert 'data-status="error"' in dom.stdout
