"""``c2t replay serve``: the replay viewer, a static page served with the replays' data on
127.0.0.1 by the standard library's HTTP server.

The page (``static/index.html``, ``viewer.js``, ``viewer.css``: package data, nothing fetched
from elsewhere) asks for:

* ``GET /api/replays``: every replay's run, steps, chunk table and summary (JSON);
* ``GET /api/<k>/network``: what to draw of replay ``k``'s network (JSON): lane polylines and
  widths, junction outlines, signals, which road links each incoming lane's light depends on, the
  vehicles' sizes;
* ``GET /api/<k>/records``: its decisions' records, with captions and C2T streams where recorded
  (JSON);
* ``GET /api/<k>/chunk/<i>``: chunk ``i``'s steps as binary: ``uint32`` length of a JSON
  description, the JSON (``{"first_step", "n_steps", "arrays": [[name, type, length, offset],
  ...]}``, type one of ``f4 i4 i2 i1``), then the arrays, each at a multiple of 4 bytes from the
  start: vehicle ``x``, ``y``, ``heading``, ``speed`` (``f4``), ``vehicle``, ``n_vehicles`` and
  the event columns (``i4``), and the per-step signal, light, queue and statistics columns.

Vehicle points are computed here from the drivable and distance the file holds
(:class:`~c2t_env.replay.geometry.DrivableGeometry`), so the page only draws.
"""

from __future__ import annotations

import itertools
import json
import re
import struct
import threading
from functools import cached_property
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from c2t_env.replay.cityflow import _outline
from c2t_env.replay.format import ReplayError, ReplayReader, json_safe
from c2t_env.replay.geometry import DrivableGeometry

#: Files of the page, and their content types.
STATIC_FILES = {
    "index.html": "text/html; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "viewer.css": "text/css; charset=utf-8",
}
_CHUNK_ARRAYS = (
    ("n_vehicles", "i4"),
    ("x", "f4"),
    ("y", "f4"),
    ("heading", "f4"),
    ("speed", "f4"),
    ("vehicle", "i4"),
    ("phase", "i1"),
    ("mode", "i1"),
    ("light", "i1"),
    ("stopped", "i2"),
    ("stats", "f4"),
    ("harsh_count", "i4"),
    ("harsh", "i4"),
    ("red_count", "i4"),
    ("red", "i4"),
    ("ttc_count", "i4"),
    ("ttc_follower", "i4"),
    ("ttc_leader", "i4"),
    ("ttc_ms", "i4"),
)


class ServedReplay:
    """One replay as the page sees it (the JSON documents are built once)."""

    def __init__(self, path: str | Path) -> None:
        self.reader = ReplayReader(path)
        net = self.reader.header["network"]
        offsets = net["drivable_point_offsets"]
        points = np.asarray(net["drivable_points"], dtype=np.float64)
        self.geometry = DrivableGeometry.from_polylines(
            [points[lo:hi] for lo, hi in itertools.pairwise(offsets)],
            net["n_lanes"],
        )

    @cached_property
    def info(self) -> dict[str, Any]:
        """The ``/api/replays`` entry."""
        r = self.reader
        return json_safe(
            {
                "name": r.path.name,
                "run": r.header.get("run", {}),
                "n_steps": r.n_steps,
                "first_step": r.first_step,
                "chunks": [[c[2], c[3]] for c in r.chunks],
                "complete": r.complete,
                "summary": r.summary,
            }
        )

    @cached_property
    def network(self) -> dict[str, Any]:
        """The ``/api/<k>/network`` document."""
        net = self.reader.header["network"]
        n_lanes = net["n_lanes"]
        lane_length = np.asarray(net["lane_length"], dtype=np.float64)
        inters = net["intersections"]
        lane_roadlinks: list[list[int]] = [[] for _ in range(n_lanes)]
        for link, lane in enumerate(net["lanelink_start_lane"]):
            rl = net["lanelink_roadlink"][link]
            if net["roadlink_signal"][rl] >= 0 and rl not in lane_roadlinks[lane]:
                lane_roadlinks[lane].append(rl)
        lanes = [np.round(self.geometry.polyline(d), 2).ravel().tolist() for d in range(n_lanes)]
        junctions = [
            _outline(net, i, lane_length) for i, it in enumerate(inters) if not it["virtual"]
        ]
        xy = np.asarray([it["point"] for it in inters], dtype=np.float64)
        pts = self.geometry.points
        lo = pts.min(axis=0) if len(pts) else xy.min(axis=0)
        hi = pts.max(axis=0) if len(pts) else xy.max(axis=0)
        table = self.reader.vehicles
        return json_safe(
            {
                "lanes": lanes,
                "lane_width": net["lane_width"],
                "lane_roadlinks": lane_roadlinks,
                "junctions": junctions,
                "signals": [
                    {
                        "id": net["signal_ids"][s],
                        "point": inters[i]["point"],
                        "width": inters[i]["width"],
                        "n_green": len(net["green_phases"][s]),
                    }
                    for s, i in enumerate(net["signals"])
                ],
                "bounds": [lo.tolist(), hi.tolist()],
                "vehicle_length": np.round(table["length"], 2).tolist(),
                "vehicle_width": np.round(table["width"], 2).tolist(),
            }
        )

    @cached_property
    def records(self) -> list[dict[str, Any]]:
        """The ``/api/<k>/records`` document."""
        return self.reader.records()

    def chunk_bytes(self, i: int) -> bytes:
        """The ``/api/<k>/chunk/<i>`` body (see the module doc)."""
        chunk = self.reader.chunk(i)
        a = chunk.arrays
        xy, heading = self.geometry.locate(a["drivable"], a["dis_cm"] / 100.0)
        columns = {
            "n_vehicles": a["n_vehicles"],
            "x": xy[:, 0],
            "y": xy[:, 1],
            "heading": heading,
            "speed": a["speed_cms"] / 100.0,
            **{name: a[name] for name, _ in _CHUNK_ARRAYS if name in a},
        }
        specs, parts, offset = [], [], 0
        for name, kind in _CHUNK_ARRAYS:
            raw = np.ascontiguousarray(columns[name], dtype="<" + kind).tobytes()
            raw += b"\0" * (-len(raw) % 4)
            specs.append([name, kind, int(np.asarray(columns[name]).size), offset])
            parts.append(raw)
            offset += len(raw)
        meta = {"first_step": chunk.first_step, "n_steps": chunk.n_steps, "arrays": specs}
        text = json.dumps(meta, separators=(",", ":")).encode()
        text += b" " * (-(len(text) + 4) % 4)
        # offsets above are from the start of the arrays; the page adds 4 + len(text)
        return struct.pack("<I", len(text)) + text + b"".join(parts)


def _make_handler(replays: list[ServedReplay]):
    static = resources.files("c2t_env.replay") / "static"
    route = re.compile(r"^/api/(\d+)/(network|records|chunk/(\d+))$")

    class Handler(BaseHTTPRequestHandler):
        server_version = "c2t-replay"

        def log_message(self, format: str, *args: Any) -> None:
            pass  # quiet: the page asks for a chunk a second while playing

        def _send(self, body: bytes, content_type: str, status=HTTPStatus.OK) -> None:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, value: Any, status=HTTPStatus.OK) -> None:
            body = json.dumps(json_safe(value), separators=(",", ":"), allow_nan=False)
            self._send(body.encode(), "application/json", status)

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            try:
                if path in ("/", "/index.html"):
                    path = "/index.html"
                name = path.lstrip("/")
                if name in STATIC_FILES:
                    self._send((static / name).read_bytes(), STATIC_FILES[name])
                    return
                if path == "/api/replays":
                    self._json([r.info for r in replays])
                    return
                match = route.match(path)
                if match is None or int(match.group(1)) >= len(replays):
                    self._json({"error": f"no such resource {path}"}, HTTPStatus.NOT_FOUND)
                    return
                replay = replays[int(match.group(1))]
                what = match.group(2)
                if what == "network":
                    self._json(replay.network)
                elif what == "records":
                    self._json(replay.records)
                else:
                    body = replay.chunk_bytes(int(match.group(3)))
                    self._send(body, "application/octet-stream")
            except ReplayError as exc:
                self._json({"error": str(exc)}, HTTPStatus.NOT_FOUND)
            except (BrokenPipeError, ConnectionResetError):
                pass  # the page went away mid-answer

    return Handler


class ReplayServer:
    """The viewer's HTTP server over one or more replays.

    Args:
        paths: The ``.c2treplay`` files (the page shows them side by side, in sync).
        host: The address to listen on (127.0.0.1: this machine only).
        port: The port (0: any free one; see :attr:`url`).

    Raises:
        ReplayError: A replay that cannot be read, none given, or more than four.
    """

    def __init__(self, paths: list[str | Path], host: str = "127.0.0.1", port: int = 0) -> None:
        if not paths:
            raise ReplayError("give at least one .c2treplay file to serve")
        if len(paths) > 4:
            raise ReplayError(f"the viewer shows at most 4 replays side by side, got {len(paths)}")
        self.replays = [ServedReplay(p) for p in paths]
        try:
            self.httpd = ThreadingHTTPServer((host, int(port)), _make_handler(self.replays))
        except OSError as exc:
            raise ReplayError(f"--port {port}: cannot listen on {host}: {exc.strerror}") from None
        self.httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """The page's address."""
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def serve_forever(self) -> None:
        """Serve until interrupted (Ctrl-C)."""
        self.httpd.serve_forever()

    def start(self) -> ReplayServer:
        """Serve from a background thread (tests); returns ``self``."""
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving and release the port."""
        if self._thread is not None:
            self.httpd.shutdown()
            self._thread.join()
            self._thread = None
        self.httpd.server_close()

    def __enter__(self) -> ReplayServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
