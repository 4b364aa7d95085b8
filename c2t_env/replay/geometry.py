"""World geometry of an engine's drivables: lane and lane-link polylines, and the point and
heading of a vehicle ``dis`` metres along one.

The polylines are CityFlow's (``Road::initLanesPoints``: the road polyline trimmed by the width of
each non-virtual end intersection, then moved to the right of travel by each lane's centre
offset), built with the loader's own :func:`c2t_env.scenarios.loader._lane_polylines` so that a
lane is drawn where the engine measures it; lane links keep the points the loader stored
(``Network.lanelink_points``). Drivable ``d`` follows :mod:`c2t_env.core.state`: lanes first, then
lane links at ``n_lanes + l``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from c2t_env.scenarios.loader import _lane_polylines
from c2t_env.scenarios.network import Network


def _unit(dx: float, dy: float) -> tuple[float, float]:
    norm = math.hypot(dx, dy) or 1.0
    return dx / norm, dy / norm


def lane_polylines(network: Network) -> list[np.ndarray]:
    """Each lane's centre polyline, ``float64[n_points, 2]`` per lane, in global lane order."""
    out: list[np.ndarray] = []
    for r in range(network.n_roads):
        pts = network.road_points[network.road_point_offsets[r] : network.road_point_offsets[r + 1]]
        trimmed = [(float(x), float(y)) for x, y in pts]
        w_start = float(network.intersection_width[network.road_start[r]])
        w_end = float(network.intersection_width[network.road_end[r]])
        if w_start > 0.0:  # as the loader: virtual intersections have width 0
            ux, uy = _unit(trimmed[1][0] - trimmed[0][0], trimmed[1][1] - trimmed[0][1])
            trimmed[0] = (trimmed[0][0] + ux * w_start, trimmed[0][1] + uy * w_start)
        if w_end > 0.0:
            ux, uy = _unit(trimmed[-1][0] - trimmed[-2][0], trimmed[-1][1] - trimmed[-2][1])
            trimmed[-1] = (trimmed[-1][0] - ux * w_end, trimmed[-1][1] - uy * w_end)
        lo, hi = network.road_lane_offsets[r], network.road_lane_offsets[r + 1]
        widths = network.lane_width[lo:hi]
        offsets, dsum = [], 0.0
        for w in widths.tolist():
            offsets.append((dsum + (dsum + w)) / 2.0)  # the loader's (and CityFlow's) rounding
            dsum += w
        out.extend(np.asarray(lane, dtype=np.float64) for lane in _lane_polylines(trimmed, offsets))
    return out


@dataclass(frozen=True, eq=False)
class DrivableGeometry:
    """Every drivable's polyline in one CSR table, for vectorised point look-ups.

    Attributes:
        point_offsets: CSR offsets into ``points``, ``int64[n_drivables + 1]``.
        points: Polyline vertices, ``float64[n_points, 2]`` (m).
        cumulative: Distance of each vertex from its polyline's start, ``float64[n_points]``.
        n_lanes: Drivables below this index are lanes.
    """

    point_offsets: np.ndarray
    points: np.ndarray
    cumulative: np.ndarray
    n_lanes: int

    @classmethod
    def build(cls, network: Network) -> DrivableGeometry:
        """The lanes' (:func:`lane_polylines`) and the lane links' polylines of ``network``."""
        lanes = lane_polylines(network)
        links = [
            network.lanelink_points[
                network.lanelink_point_offsets[k] : network.lanelink_point_offsets[k + 1]
            ]
            for k in range(network.n_lanelinks)
        ]
        return cls.from_polylines([*lanes, *links], network.n_lanes)

    @classmethod
    def from_polylines(cls, polylines: list[np.ndarray], n_lanes: int) -> DrivableGeometry:
        """A table of the given polylines (each at least two points)."""
        sizes = np.array([len(p) for p in polylines], dtype=np.int64)
        offsets = np.zeros(len(polylines) + 1, dtype=np.int64)
        np.cumsum(sizes, out=offsets[1:])
        points = (
            np.concatenate([np.asarray(p, dtype=np.float64) for p in polylines])
            if polylines
            else np.zeros((0, 2))
        )
        seg = np.hypot(*np.diff(points, axis=0).T) if len(points) else np.zeros(0)
        cumulative = np.zeros(len(points))
        if len(points):
            cumulative[1:] = np.cumsum(seg)
            # restart at each polyline's first vertex
            cumulative -= np.repeat(cumulative[offsets[:-1]], sizes)
        return cls(offsets, points, cumulative, int(n_lanes))

    @property
    def n_drivables(self) -> int:
        """Lanes plus lane links."""
        return len(self.point_offsets) - 1

    def polyline(self, d: int) -> np.ndarray:
        """Drivable ``d``'s vertices, ``float64[n, 2]``."""
        return self.points[self.point_offsets[d] : self.point_offsets[d + 1]]

    def length(self) -> np.ndarray:
        """Each drivable's polyline length, ``float64[n_drivables]``."""
        return self.cumulative[self.point_offsets[1:] - 1]

    def locate(self, drivable: np.ndarray, dis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and headings of vehicles ``dis`` m along their drivables.

        As CityFlow's ``getPointByDistance`` (clamped to the polyline) and
        ``getDirectionByDistance`` (the direction of the segment that holds ``dis``).

        Args:
            drivable: ``int[n]`` drivable indices.
            dis: ``float[n]`` distances from each drivable's start (m).

        Returns:
            ``(xy float64[n, 2], heading float64[n])``, the heading in radians
            (``atan2(dy, dx)``).
        """
        drivable = np.asarray(drivable, dtype=np.int64)
        dis = np.asarray(dis, dtype=np.float64)
        if len(drivable) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        start = self.point_offsets[drivable]
        last = self.point_offsets[drivable + 1] - 1
        length = self.cumulative[last]
        d = np.clip(dis, 0.0, length)
        # the segment [k, k + 1] whose cumulative range holds d, searched in one sorted key:
        # every polyline's distances shifted past the previous polyline's
        shift = np.zeros(self.n_drivables)
        np.cumsum(self.length()[:-1] + 1.0, out=shift[1:])
        key = self.cumulative + np.repeat(shift, np.diff(self.point_offsets))
        k = np.searchsorted(key, shift[drivable] + d, side="right") - 1
        k = np.clip(k, start, np.maximum(last - 1, start))
        a, b = self.points[k], self.points[k + 1]
        seg = np.maximum(self.cumulative[k + 1] - self.cumulative[k], 1e-12)
        s = ((d - self.cumulative[k]) / seg)[:, None]
        xy = a + (b - a) * s
        # CityFlow's direction: the segment with remaining distance strictly inside it, else the
        # last one; at a vertex (d == cumulative[k+1]) that is the next segment, as searched
        heading = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0])
        return xy, heading
