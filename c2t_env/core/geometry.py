"""numba kernels for the junction geometry computed once at load: crossing points of lane links.

CityFlow (``Intersection::initCrosses``) makes vehicles yield at every point where the polylines
of two lane links of one intersection meet: true crossings, the common end point of two links
into the same lane (a merge) and the common start point of two links out of the same lane (a
diverge). For each pair of lane links ``(a, b)`` of an intersection, ``a`` before ``b`` in file
order, it walks the segments of ``a`` and, inside, those of ``b``, and keeps the *first* pair of
non-parallel segments that intersect (CityFlow's ``goto FOUND``), with the distance of the point
along each link. The tests use CityFlow's own tolerance: ``sign(x)`` is 0 for ``|x| < 1e-8``.

:func:`find_crosses` reproduces that walk with the same floating-point operations, so the crosses
and their distances are CityFlow's.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

POINT_EPS = 1e-8  # CityFlow's Point::eps

_jit = njit(cache=True, error_model="numpy", nogil=True)
_inline = njit(cache=True, error_model="numpy", nogil=True, inline="always")


@_inline
def _sign(x):
    """CityFlow's ``Point::sign``: -1, 0 or 1 with a dead band of ``1e-8``."""
    return (1 if x + POINT_EPS > 0.0 else 0) - (1 if x < POINT_EPS else 0)


@_jit
def _pair_cross(pts, a_lo, a_hi, b_lo, b_hi, out):
    """First crossing of polylines ``pts[a_lo:a_hi]`` and ``pts[b_lo:b_hi]`` in CityFlow's walk.

    Writes the distances of the point along each polyline into ``out[0:2]`` and returns True, or
    returns False when the polylines never meet.
    """
    dis_a = 0.0
    for ia in range(a_lo, a_hi - 1):
        a1x = pts[ia, 0]
        a1y = pts[ia, 1]
        a2x = pts[ia + 1, 0]
        a2y = pts[ia + 1, 1]
        ux = a2x - a1x
        uy = a2y - a1y
        dis_b = 0.0
        for ib in range(b_lo, b_hi - 1):
            b1x = pts[ib, 0]
            b1y = pts[ib, 1]
            b2x = pts[ib + 1, 0]
            b2y = pts[ib + 1, 1]
            vx = b2x - b1x
            vy = b2y - b1y
            denom = ux * vy - uy * vx
            if _sign(denom) == 0:
                # Sic: CityFlow's `continue` skips the distance update of a segment of ``b``
                # parallel to the current segment of ``a``; kept for the same distances.
                continue
            # calcIntersectPoint: A1 + u * (cross(B1 - A1, v) / cross(u, v))
            k = ((b1x - a1x) * vy - (b1y - a1y) * vx) / denom
            px = a1x + ux * k
            py = a1y + uy * k
            on_a = _sign(ux * (py - a1y) - uy * (px - a1x)) == 0 and (
                _sign((px - a1x) * (px - a2x) + (py - a1y) * (py - a2y)) <= 0
            )
            if on_a:
                on_b = _sign(vx * (py - b1y) - vy * (px - b1x)) == 0 and (
                    _sign((px - b1x) * (px - b2x) + (py - b1y) * (py - b2y)) <= 0
                )
                if on_b:
                    dax = px - a1x
                    day = py - a1y
                    dbx = px - b1x
                    dby = py - b1y
                    out[0] = dis_a + math.sqrt(dax * dax + day * day)
                    out[1] = dis_b + math.sqrt(dbx * dbx + dby * dby)
                    return True
            dis_b += math.sqrt(vx * vx + vy * vy)
        dis_a += math.sqrt(ux * ux + uy * uy)
    return False


@_jit
def find_crosses(inter_link_offsets, link_point_offsets, link_points):
    """Every crossing between two lane links of the same intersection, CityFlow's way.

    Args:
        inter_link_offsets: int64[n_groups + 1]: lane links ``inter_link_offsets[g] ..
            inter_link_offsets[g + 1] - 1`` belong to one intersection (global lane-link ids,
            contiguous, in file order).
        link_point_offsets: int32[n_links + 1]: CSR offsets of each lane link's polyline.
        link_points: float64[n_points, 2]: the polylines' vertices (m).

    Returns:
        ``(links int32[n_crosses, 2], distance float64[n_crosses, 2])``: the two lane links of
        each cross (lower id first, as CityFlow's ``laneLinks[0]``) and the distance of the cross
        from each link's start (m), ordered by intersection, then link pair.
    """
    n_groups = inter_link_offsets.shape[0] - 1
    total = 0
    for g in range(n_groups):
        k = inter_link_offsets[g + 1] - inter_link_offsets[g]
        total += k * (k - 1) // 2
    links = np.empty((total, 2), dtype=np.int32)
    distance = np.empty((total, 2), dtype=np.float64)
    out = np.empty(2, dtype=np.float64)
    n = 0
    for g in range(n_groups):
        lo = inter_link_offsets[g]
        hi = inter_link_offsets[g + 1]
        for a in range(lo, hi):
            for b in range(a + 1, hi):
                if _pair_cross(
                    link_points,
                    link_point_offsets[a],
                    link_point_offsets[a + 1],
                    link_point_offsets[b],
                    link_point_offsets[b + 1],
                    out,
                ):
                    links[n, 0] = a
                    links[n, 1] = b
                    distance[n, 0] = out[0]
                    distance[n, 1] = out[1]
                    n += 1
    return links[:n].copy(), distance[:n].copy()
