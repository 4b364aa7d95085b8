"""CityFlow's replay format: the roadnet log and the replay log its frontend plays.

Written as CityFlow's engine writes them (``src/engine/engine.cpp`` and
``src/roadnet/roadnet.cpp`` of CityFlow 0.1), so that CityFlow's own frontend
(``frontend/index.html``) shows a C2T run:

* the roadnet log (``roadnetLogFile``): one JSON object ``{"static": {"nodes": [...], "edges":
  [...]}}`` without spaces (``RoadNet::convertToJson``): per intersection ``id``, ``point``
  ``[x, y]``, ``virtual``, ``width`` (non-virtual ones only) and ``outline`` (the convex hull of
  ``Intersection::getOutline``, flattened ``[x0, y0, x1, y1, ...]``); per road ``id``, ``from``,
  ``to``, ``points`` ``[[x, y], ...]``, ``nLane`` and ``laneWidths``;
* the replay log (``replayLogFile``): one line per step after the first (``Engine::updateLog``):
  every running vehicle as ``x y heading id laneChange length width,``, then ``;``, then every road
  whose end intersection is not virtual as ``roadId`` followed by one letter per lane, ``g`` (all
  its lane links may go), ``r`` (not) or ``i`` (its intersection has at most one phase), and
  ``,``. Numbers are written as the shortest decimal that reads back to the same double (CityFlow's
  ``double2string``, Milo Yip's Grisu).

C2T's yellow is not a CityFlow state: a road link in yellow is written as ``r`` (its vehicles
should stop). Lane changes are not recorded, so ``laneChange`` is always 0. Vehicle positions come
from the distances the replay holds (1 cm steps).
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from c2t_env.core.state import GREEN
from c2t_env.files import atomic_write, atomic_write_text
from c2t_env.replay.format import ReplayError, ReplayReader
from c2t_env.replay.geometry import DrivableGeometry

#: CityFlow's default names of the two logs (its example config's).
ROADNET_LOG = "roadnetLogFile.json"
REPLAY_LOG = "replayLogFile.txt"


def double2string(x: float) -> str:
    """A double as CityFlow's ``double2string`` writes it: shortest round-trip digits,
    ``.0`` on whole numbers below 1e21, plain decimals down to 1e-6, else ``1.5e-7``."""
    x = float(x)
    if not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    text = repr(x)
    if "e" not in text:
        return text
    mantissa, exponent = text.split("e")
    exp = int(exponent)
    if -7 < exp < 21:  # Grisu's Prettify writes these without an exponent
        return np.format_float_positional(x, unique=True, trim="0" if exp >= 0 else "-")
    return f"{mantissa}e{exp}"


def _outline(header_net: dict[str, Any], i: int, lane_length: np.ndarray) -> list[float]:
    """``Intersection::getOutline``: the convex hull of the points where its roads meet it."""
    inters = header_net["intersections"]
    inter = inters[i]
    roads = header_net["roads"]
    widths = np.asarray(header_net["lane_width"])
    pos = np.asarray(inter["point"], dtype=np.float64)
    width = float(inter["width"])
    points = [pos]
    for r in inter["roads"]:
        road = roads[r]
        start = np.asarray(inters[road["start"]]["point"], dtype=np.float64)
        end = np.asarray(inters[road["end"]]["point"], dtype=np.float64)
        direct = end - start
        direct = direct / math.hypot(*direct)
        normal = np.array([-direct[1], direct[0]])
        if road["start"] == i:
            direct = -direct
        lo, hi = road["lanes"]
        road_width = float(widths[lo:hi].sum())
        delta = max(0.5 * min(width, road_width), 5.0)
        a = pos - direct * width
        b = a - normal * road_width
        points += [a, b]
        if delta < float(lane_length[lo:hi].mean()):
            points += [a - direct * delta, b - direct * delta]
    # Graham scan from the lowest point (the first of the lowest), by angle, as CityFlow
    lowest = min(range(len(points)), key=lambda k: points[k][1])
    p0 = points.pop(lowest)
    keyed = [(math.atan2(p[1] - p0[1], p[0] - p0[0]), p) for p in points]
    std_sort(keyed, lambda a, b: a[0] < b[0])
    points = [p for _, p in keyed]
    stack = [p0]
    for p in points:
        p2 = stack[-1]
        if len(stack) < 2:
            if p[0] != p2[0] or p[1] != p2[1]:
                stack.append(p)
            continue
        p1 = stack[-2]
        while len(stack) > 1 and _cross(p - p2, p2 - p1) >= 0:
            p2 = p1
            stack.pop()
            if len(stack) > 1:
                p1 = stack[-2]
        stack.append(p)
    return [float(c) for p in stack for c in p]


_SORT_THRESHOLD = 16  # libstdc++'s _S_threshold


def std_sort(items: list, less) -> None:
    """Sort ``items`` in place as libstdc++'s ``std::sort`` does (introsort: median-of-three
    quicksort down to 16 elements, then insertion sort), so that equal elements end up in the
    same order as in CityFlow (``std::sort`` is not stable, and the outline's hull keeps one of
    two points at the same angle depending on it)."""

    def median_to_first(result: int, a: int, b: int, c: int) -> None:
        x = items
        if less(x[a], x[b]):
            if less(x[b], x[c]):
                x[result], x[b] = x[b], x[result]
            elif less(x[a], x[c]):
                x[result], x[c] = x[c], x[result]
            else:
                x[result], x[a] = x[a], x[result]
        elif less(x[a], x[c]):
            x[result], x[a] = x[a], x[result]
        elif less(x[b], x[c]):
            x[result], x[c] = x[c], x[result]
        else:
            x[result], x[b] = x[b], x[result]

    def partition(first: int, last: int, pivot: int) -> int:
        x = items
        while True:
            while less(x[first], x[pivot]):
                first += 1
            last -= 1
            while less(x[pivot], x[last]):
                last -= 1
            if not first < last:
                return first
            x[first], x[last] = x[last], x[first]
            first += 1

    def introsort(first: int, last: int, depth: int) -> None:
        while last - first > _SORT_THRESHOLD:
            if depth == 0:
                # libstdc++ heap-sorts here; not reached by outlines (a few dozen points)
                items[first:last] = sorted(
                    items[first:last],
                    key=functools.cmp_to_key(
                        lambda a, b: -1 if less(a, b) else (1 if less(b, a) else 0)
                    ),
                )
                return
            depth -= 1
            mid = first + (last - first) // 2
            median_to_first(first, first + 1, mid, last - 1)
            cut = partition(first + 1, last, first)
            introsort(cut, last, depth)
            last = cut

    def linear_insert(last: int) -> None:
        val = items[last]
        nxt = last - 1
        while less(val, items[nxt]):
            items[last] = items[nxt]
            last = nxt
            nxt -= 1
        items[last] = val

    def insertion_sort(first: int, last: int) -> None:
        for i in range(first + 1, last):
            if less(items[i], items[first]):
                val = items[i]
                items[first + 1 : i + 1] = items[first:i]
                items[first] = val
            else:
                linear_insert(i)

    n = len(items)
    if n < 2:
        return
    introsort(0, n, 2 * (n.bit_length() - 1))
    if n > _SORT_THRESHOLD:
        insertion_sort(0, _SORT_THRESHOLD)
        for i in range(_SORT_THRESHOLD, n):
            linear_insert(i)
    else:
        insertion_sort(0, n)


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def roadnet_log(header: dict[str, Any]) -> dict[str, Any]:
    """The roadnet log's JSON object of a replay header (see the module doc)."""
    net = header["network"]
    lane_length = np.asarray(net["lane_length"], dtype=np.float64)
    widths = net["lane_width"]
    inters = net["intersections"]
    nodes = []
    for i, inter in enumerate(inters):
        node: dict[str, Any] = {"id": inter["id"], "point": [float(c) for c in inter["point"]]}
        node["virtual"] = bool(inter["virtual"])
        if not inter["virtual"]:
            node["width"] = float(inter["width"])
        node["outline"] = _outline(net, i, lane_length)
        nodes.append(node)
    edges = []
    for road in net["roads"]:
        lo, hi = road["lanes"]
        edges.append(
            {
                "id": road["id"],
                "from": inters[road["start"]]["id"],
                "to": inters[road["end"]]["id"],
                "points": [[float(x), float(y)] for x, y in road["points"]],
                "nLane": hi - lo,
                "laneWidths": [float(w) for w in widths[lo:hi]],
            }
        )
    return {"static": {"nodes": nodes, "edges": edges}}


class _LaneLights:
    """Per step, each signalled road's lane letters from the road links' lights."""

    def __init__(self, net: dict[str, Any]) -> None:
        inters = net["intersections"]
        self.roads = [
            (road["id"], road["lanes"], inters[road["end"]])
            for road in net["roads"]
            if not inters[road["end"]]["virtual"]
        ]
        n_lanes = net["n_lanes"]
        self.lane_links: list[list[int]] = [[] for _ in range(n_lanes)]
        for link, lane in enumerate(net["lanelink_start_lane"]):
            self.lane_links[lane].append(net["lanelink_roadlink"][link])

    def line(self, light: np.ndarray) -> str:
        parts = []
        for road_id, (lo, hi), end in self.roads:
            letters = [road_id]
            for lane in range(lo, hi):
                if end["n_phases"] <= 1:  # Intersection::isImplicitIntersection
                    letters.append("i")
                else:
                    ok = all(light[rl] == GREEN for rl in self.lane_links[lane])
                    letters.append("g" if ok else "r")
            parts.append(" ".join(letters) + ",")
        return "".join(parts)


def replay_lines(reader: ReplayReader) -> Iterator[str]:
    """The replay log's lines (no newline), one per recorded step after the first."""
    net = reader.header["network"]
    geometry = DrivableGeometry.from_polylines(
        [
            np.asarray(net["drivable_points"][lo:hi])
            for lo, hi in itertools.pairwise(net["drivable_point_offsets"])
        ],
        net["n_lanes"],
    )
    table = reader.vehicles
    names = [
        f"flow_{f}_{k}"
        for f, k in zip(table["flow"].tolist(), table["index_in_flow"].tolist(), strict=True)
    ]
    length = [double2string(v) for v in table["length"].astype(np.float64).tolist()]
    width = [double2string(v) for v in table["width"].astype(np.float64).tolist()]
    lights = _LaneLights(net)
    first = reader.first_step
    for chunk in reader.iter_chunks():
        for k in range(chunk.n_steps):
            if chunk.first_step + k == first:  # CityFlow logs after each step, not the start
                continue
            step = chunk.step(k)
            xy, heading = geometry.locate(step["drivable"], step["dis_cm"] / 100.0)
            cars = "".join(
                f"{double2string(x)} {double2string(y)} {double2string(h)} {names[v]} 0 "
                f"{length[v]} {width[v]},"
                for (x, y), h, v in zip(
                    xy.tolist(), heading.tolist(), step["vehicle"].tolist(), strict=True
                )
            )
            yield f"{cars};{lights.line(step['light'])}"


def export_cityflow(
    replay: str | Path | ReplayReader,
    out_dir: str | Path,
    *,
    roadnet_name: str = ROADNET_LOG,
    replay_name: str = REPLAY_LOG,
) -> tuple[Path, Path]:
    """Write a replay's CityFlow roadnet log and replay log into ``out_dir`` (created).

    Returns:
        The two paths written.

    Raises:
        ReplayError: An unreadable replay, or a folder that cannot be written.
    """
    reader = replay if isinstance(replay, ReplayReader) else ReplayReader(replay)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        roadnet_path = atomic_write_text(
            out / roadnet_name,
            json.dumps(roadnet_log(reader.header), separators=(",", ":"), allow_nan=False),
        )

        def write(tmp: Path) -> None:
            with open(tmp, "w", encoding="utf-8") as f:
                for line in replay_lines(reader):
                    f.write(line + "\n")

        replay_path = atomic_write(out / replay_name, write)
    except OSError as exc:
        raise ReplayError(f"--out: cannot write into {out}: {exc.strerror or exc}") from None
    return roadnet_path, replay_path
