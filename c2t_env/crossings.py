"""Junction crossings of a network, laid out for the kernels as CityFlow lays them out.

CityFlow makes vehicles yield where two lane links of one intersection meet. At load it finds
those points (``Intersection::initCrosses``, reproduced by
:func:`c2t_env.core.geometry.find_crosses`) and gives every lane link its crosses sorted by the
distance from the link's start with ``std::sort``. Several crosses of a link often lie at exactly
the same distance (the links out of one lane all meet at its end, distance 0), and ``std::sort``
is not stable: the order of such ties decides which vehicle a yielding vehicle records as its
blocker. :func:`std_sort` replays libstdc++'s introsort so that the order is CityFlow's.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from c2t_env.core.geometry import find_crosses
from c2t_env.errors import ScenarioError
from c2t_env.scenarios.network import Network

T = TypeVar("T")

#: libstdc++'s ``_S_threshold``: ranges up to this size are left to the final insertion sort.
_INSERTION_THRESHOLD = 16


def std_sort(items: Sequence[T], key: Callable[[T], float]) -> list[T]:
    """``items`` in the order libstdc++'s ``std::sort`` leaves them, comparing ``key`` with ``<``.

    Introsort (median-of-three pivot, unguarded partition) down to ranges of 16, then an
    insertion sort over the whole range. The depth-limit heapsort fallback never triggers on the
    short lists this is used for; where it would, Python's sort stands in.
    """
    a = list(items)
    keys = [key(x) for x in a]

    def less(i: int, j: int) -> bool:
        return keys[i] < keys[j]

    def swap(i: int, j: int) -> None:
        a[i], a[j] = a[j], a[i]
        keys[i], keys[j] = keys[j], keys[i]

    def median_to_first(result: int, i: int, j: int, k: int) -> None:
        if less(i, j):
            if less(j, k):
                swap(result, j)
            elif less(i, k):
                swap(result, k)
            else:
                swap(result, i)
        elif less(i, k):
            swap(result, i)
        elif less(j, k):
            swap(result, k)
        else:
            swap(result, j)

    def partition(first: int, last: int, pivot: int) -> int:
        while True:
            while less(first, pivot):
                first += 1
            last -= 1
            while less(pivot, last):
                last -= 1
            if not first < last:
                return first
            swap(first, last)
            first += 1

    def introsort(first: int, last: int, depth: int) -> None:
        while last - first > _INSERTION_THRESHOLD:
            if depth == 0:
                block = sorted(
                    zip(keys[first:last], a[first:last], strict=True), key=lambda p: p[0]
                )
                keys[first:last] = [p[0] for p in block]
                a[first:last] = [p[1] for p in block]
                return
            depth -= 1
            median_to_first(first, first + 1, first + (last - first) // 2, last - 1)
            cut = partition(first + 1, last, first)
            introsort(cut, last, depth)
            last = cut

    def insert(i: int, lo: int) -> None:
        # move element i left past every element (down to lo) that it is less than
        item, k = a[i], keys[i]
        j = i
        while j > lo and k < keys[j - 1]:
            a[j], keys[j] = a[j - 1], keys[j - 1]
            j -= 1
        a[j], keys[j] = item, k

    n = len(a)
    if n < 2:
        return a
    introsort(0, n, 2 * (n.bit_length() - 1))
    # __final_insertion_sort: a guarded insertion sort of the first 16, unguarded after that
    # (both move an element left only past strictly greater ones, so they agree with `insert`)
    for i in range(1, n):
        insert(i, 0)
    return a


@dataclass(frozen=True, eq=False)
class CrossTable:
    """The crossings of a network's lane links, in the kernels' layout.

    Attributes:
        links: The two lane links of each cross, lower id first, ``int32[n_crosses, 2]``.
        distance: Distance of the cross from each link's start (m), ``float64[n_crosses, 2]``.
        link_offsets: CSR over lane links into ``link_cross``, ``int32[n_lanelinks + 1]``.
        link_cross: Each lane link's crosses, nearest its start first (CityFlow's order),
            ``int32[...]``.
        link_slot: The side (0 or 1) of the lane link in each of those crosses, ``int8[...]``.
    """

    links: np.ndarray
    distance: np.ndarray
    link_offsets: np.ndarray
    link_cross: np.ndarray
    link_slot: np.ndarray

    @property
    def n_crosses(self) -> int:
        """Number of crossings in the network."""
        return int(self.links.shape[0])


def build_crosses(network: Network) -> CrossTable:
    """CityFlow's junction crossings of ``network`` (see the module docstring).

    Raises:
        ScenarioError: If a lane link's polyline has fewer than two points, so that no crossing
            can be computed from it (naming the intersection and the lane link).
    """
    net = network
    n_links = net.n_lanelinks
    n_points = np.diff(net.lanelink_point_offsets)
    short = np.flatnonzero(n_points < 2)
    if len(short):
        raise ScenarioError(
            net.source or None,
            _lanelink_path(net, int(short[0])) + ".points",
            "a polyline of at least 2 points, to find its crossings with the intersection's "
            f"other lane links (got {int(n_points[short[0]])})",
        )
    link_inter = net.roadlink_intersection[net.lanelink_roadlink]
    if n_links and np.any(np.diff(link_inter) < 0):  # pragma: no cover - the loader's order
        raise ScenarioError("lane links are not grouped by intersection")
    group_offsets = np.searchsorted(link_inter, np.arange(net.n_intersections + 1)).astype(np.int64)
    links, distance = find_crosses(
        group_offsets,
        net.lanelink_point_offsets.astype(np.int32),
        np.ascontiguousarray(net.lanelink_points, dtype=np.float64),
    )
    bad = np.flatnonzero(~np.isfinite(distance).all(axis=1))
    if len(bad):
        a, b = (int(x) for x in links[bad[0]])
        raise ScenarioError(
            net.source or None,
            _lanelink_path(net, a) + ".points",
            "coordinates small enough that its crossing with "
            f"{_lanelink_path(net, b)} has a finite position (got {distance[bad[0]].tolist()})",
        )
    per_link: list[list[tuple[int, int]]] = [[] for _ in range(n_links)]
    for c, (a, b) in enumerate(links.tolist()):
        per_link[a].append((c, 0))
        per_link[b].append((c, 1))
    offsets = [0]
    flat_cross: list[int] = []
    flat_slot: list[int] = []
    for entries in per_link:
        for c, slot in std_sort(entries, key=lambda e: float(distance[e[0], e[1]])):
            flat_cross.append(c)
            flat_slot.append(slot)
        offsets.append(len(flat_cross))
    return CrossTable(
        links=links.astype(np.int32),
        distance=distance.astype(np.float64),
        link_offsets=np.asarray(offsets, dtype=np.int32),
        link_cross=np.asarray(flat_cross, dtype=np.int32),
        link_slot=np.asarray(flat_slot, dtype=np.int8),
    )


def _lanelink_path(net: Network, link: int) -> str:
    """The roadnet JSON path of lane link ``link``, naming its intersection."""
    roadlink = int(net.lanelink_roadlink[link])
    inter = int(net.roadlink_intersection[roadlink])
    first_link = int(np.searchsorted(net.lanelink_roadlink, roadlink))
    k = roadlink - int(net.intersection_roadlink_offsets[inter])
    return (
        f"intersections[{inter}] (id {net.intersection_ids[inter]!r}).roadLinks[{k}]"
        f".laneLinks[{link - first_link}]"
    )
