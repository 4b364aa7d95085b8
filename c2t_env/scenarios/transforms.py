"""Stress transforms of any scenario's demand: a surge window, and a day-long profile from one hour.

They take a :class:`~c2t_env.scenarios.network.Scenario` (a real dataset, a built-in grid, files)
and return a new one on the same network, so the paper's stress scenarios ("Extreme
High-traffic", a 24 h day) run on the real datasets, not only on the synthetic grids. The
registry names them ``<dataset>_surge`` and ``<dataset>_24h`` (``get_scenario("jinan_1_surge")``).

Two kinds of flow entries are treated apart:

* A *single-vehicle* entry emits one vehicle (``endTime`` set and ``endTime - startTime <
  interval``): every vehicle of the real datasets, and of ``synthetic.poisson_demand``, is one,
  with ``startTime == endTime``. Demand is scaled by replicating these: a vehicle with multiplier
  ``w`` gets ``floor(w)`` or ``ceil(w)`` replicas, itself included (0 removes it).
* A *periodic* entry emits one vehicle every ``interval`` seconds. Its rate is scaled exactly:
  it is split into pieces, the scaled piece with interval ``interval / w`` on a grid refined from
  the original emission times (so an integer ``w`` keeps every original emission and adds
  ``w - 1`` evenly spaced ones between each two).

Replica counts (seeded). The vehicles of one window are visited in a random order of the seed and
given counts by systematic sampling: with ``C_i`` the running sum of their multipliers in that
order and one uniform draw ``u``, vehicle ``i`` gets ``floor(C_i + u) - floor(C_{i-1} + u)``. Each
count is ``floor(w_i)`` or ``ceil(w_i)``, and the window's total is within one vehicle of the sum
of its multipliers (exactly ``n · factor`` for an integer factor), with no further sampling noise.

Copy departures (seeded). A vehicle that departs ``x`` s into a window of length ``L`` and gets
``N`` replicas keeps its own departure; its ``k``-th copy (``k = 1 .. N - 1``) departs at
``floor((x + (k + j_k) · L / N) mod L)`` s into the window, ``j_k`` uniform in ``[0, 1)``: the
copies are spread evenly over the whole window (one in each ``1/N`` of it after the original,
wrapping around the window's end; none in the original's own second when the window is at least
``N`` seconds long), and depart on whole seconds from the window's start, as the datasets'
vehicles do. Routes and vehicle parameters are the original's.

Flow ids. CityFlow names a vehicle after the index of its flow entry (``flow_<index>_<k>``). The
output lists the input's entries in their order (each periodic one replaced by its first piece;
removed vehicles left out), then the further pieces, then the copies by departure time
(``day_profile`` does so tile after tile): every new vehicle has an index, hence an id, of its
own, and the input's vehicles keep their order (``surge``: their very indices, unless some were
removed).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from numbers import Integral, Real
from types import MappingProxyType
from typing import Any

import numpy as np

from c2t_env import limits
from c2t_env.errors import ConfigError
from c2t_env.scenarios import synthetic
from c2t_env.scenarios.network import Flows, Scenario

__all__ = ["DAY_DEFAULTS", "SURGE_DEFAULTS", "day_profile", "demand_period", "surge"]

#: The paper's surge ("Extreme High-traffic"): arrivals ×4 for 5 minutes from 1200 s.
SURGE_DEFAULTS: Mapping[str, float] = MappingProxyType(
    {"start": 1200.0, "length": 300.0, "factor": 4.0}
)
#: The 24 h variant: one day of the diurnal profile (``synthetic.diurnal_profile``).
DAY_DEFAULTS: Mapping[str, Any] = MappingProxyType({"hours": 24, "profile": "diurnal"})

_HOUR = 3600.0  # the length of the demand that day_profile tiles
_EPS = 1e-9  # slack (in grid steps) for float times that should sit on an emission grid


# ------------------------------------------------------------------------------------ checks
def _number(value: object, where: str, *, low: float, strict: bool = False) -> float:
    """``value`` as a finite float ``≥ low`` (``> low`` if ``strict``), else a ConfigError."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(float(value))
    if ok:
        number = float(value)
        ok = number > low if strict else number >= low
    if not ok:
        bound = f"{'>' if strict else '≥'} {low:g}"
        raise ConfigError(f"{where}: expected a finite number {bound}, got {value!r}")
    return number


def _seed(seed: object, what: str) -> int:
    return limits.check_seed(seed, f"{what}: seed")


def demand_period(scenario: Scenario) -> float:
    """The period a scenario's demand covers: the whole hours holding every departure.

    Args:
        scenario: Any scenario.

    Returns:
        ``3600 · ceil((last departure + 1 s) / 3600)`` s, at least one hour (3600 s for the real
        datasets, whose last vehicles leave at 3597-3599 s; 86400 s for a 24 h variant), or
        ``inf`` when a flow never ends (``endTime`` -1).
    """
    end = scenario.flows.end_time
    if end.size == 0:
        return _HOUR
    if np.any(end == -1.0):
        return math.inf
    last = float(np.max(np.maximum(end, scenario.flows.start_time)))
    return _HOUR * max(1, math.ceil((last + 1.0) / _HOUR))


def _single_vehicle(flows: Flows) -> np.ndarray:
    """``bool[n_flows]``: entries that emit one vehicle (at ``startTime``)."""
    return (flows.end_time != -1.0) & (flows.end_time - flows.start_time < flows.interval)


def _check_total(vehicles: float, what: str, scenario: Scenario) -> None:
    if not vehicles <= limits.MAX_VEHICLES:
        raise ConfigError(
            f"{what}: would give {scenario.name} about {vehicles:,.0f} vehicles; at most "
            f"{limits.MAX_VEHICLES:,} fit the engine (c2t_env.limits.MAX_VEHICLES)"
        )


# ------------------------------------------------------------------------------ the building blocks
def _replica_counts(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic sampling in a random order (see the module docstring): ``int64[n]``, each
    ``floor(w)`` or ``ceil(w)``, summing to within one of ``sum(w)``."""
    n = weights.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = rng.permutation(n)
    u = float(rng.random())
    marks = np.floor(np.cumsum(weights[order]) + u)
    counts = np.empty(n, dtype=np.int64)
    counts[order] = np.diff(marks, prepend=0.0).astype(np.int64)
    # Rounding in the running sum could push a count one past floor/ceil; it never does for the
    # integer and half-integer factors of the stress tests, but the bound is the documented rule.
    return np.clip(counts, np.floor(weights), np.ceil(weights)).astype(np.int64)


def _copy_departures(
    offsets: np.ndarray, counts: np.ndarray, length: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The copies of vehicles ``offsets`` s into a window of ``length`` s, ``counts`` replicas
    each: ``(vehicle int64[n_copies], offset float64[n_copies])``, by the rule of the module
    docstring, ordered by vehicle then copy."""
    extra = np.maximum(counts - 1, 0)
    vehicle = np.repeat(np.arange(counts.shape[0]), extra)
    # k = 1 .. extra_i within each vehicle's run of copies
    k = np.arange(vehicle.shape[0]) - np.repeat(np.cumsum(extra) - extra, extra) + 1
    jitter = rng.random(vehicle.shape[0])
    spread = (k + jitter) * length / counts[vehicle]
    return vehicle, np.floor(np.mod(offsets[vehicle] + spread, length))


def _grid_pieces(
    start: float, interval: float, end: float, lo: float, hi: float, factor: float
) -> list[tuple[float, float, float]]:
    """A periodic flow's emissions in ``[lo, hi)`` at ``factor`` times its rate, as flow pieces
    ``(interval, startTime, endTime)``.

    The emissions lie on the original grid ``start + j · interval / factor`` (so with factor 1
    they are the original ones) and at most at ``end`` (-1: never ending). A piece's ``endTime``
    is half a grid step after its last emission, so that float drift in the engine's clock
    neither drops it nor adds the next. Intervals below ``limits.MIN_FLOW_INTERVAL`` are dealt
    over several interleaved pieces.
    """
    if factor <= 0.0:
        return []
    step = interval / factor
    j0 = 0 if lo <= start else math.ceil((lo - start) / step - _EPS)
    first = start + j0 * step
    last_allowed = math.inf if end == -1.0 else end
    if first >= hi or first > last_allowed + _EPS * step:
        return []
    count = math.inf
    if math.isfinite(hi):
        count = math.ceil((hi - first) / step - _EPS)
    if math.isfinite(last_allowed):
        count = min(count, math.floor((last_allowed - first) / step + _EPS) + 1)
    cutoff = -1.0 if math.isinf(count) else first + (count - 0.5) * step
    ways = max(1, math.ceil(limits.MIN_FLOW_INTERVAL / step - _EPS))
    pieces = []
    for p in range(min(ways, count)):
        pieces.append((ways * step, first + p * step, cutoff))
    return pieces


def _emissions_in(start: float, interval: float, end: float, lo: float, hi: float) -> float:
    """How many emissions of a periodic flow fall in ``[lo, hi)`` (an upper bound for limits)."""
    lo, hi = max(lo, start), hi if end == -1.0 else min(hi, end + interval)
    return max(0.0, (hi - lo) / interval + 1.0)


def _assemble(
    flows: Flows, origin: list[np.ndarray], timing: list[np.ndarray], source: str
) -> Flows:
    """New flows copying the routes and vehicles of ``flows[origin]``, with ``timing`` rows
    ``(interval, startTime, endTime)``; ``origin`` and ``timing`` are lists of parts, joined."""
    src = np.concatenate([np.asarray(o, dtype=np.int64) for o in origin]) if origin else None
    if src is None or src.size == 0:
        src = np.zeros(0, dtype=np.int64)
        rows = np.zeros((0, 3))
    else:
        rows = np.concatenate([np.asarray(t, dtype=np.float64).reshape(-1, 3) for t in timing])
    lengths = np.diff(flows.route_offsets).astype(np.int64)[src]
    offsets = np.zeros(src.size + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    first = flows.route_offsets[:-1].astype(np.int64)[src]
    roads = np.repeat(first - offsets[:-1], lengths) + np.arange(int(offsets[-1]))
    return Flows(
        vehicle=np.ascontiguousarray(flows.vehicle[src], dtype=np.float64),
        route_offsets=offsets.astype(np.int32),
        route_roads=flows.route_roads[roads].astype(np.int32),
        interval=np.ascontiguousarray(rows[:, 0]),
        start_time=np.ascontiguousarray(rows[:, 1]),
        end_time=np.ascontiguousarray(rows[:, 2]),
        source=source,
    )


def _single_rows(flows: Flows, index: np.ndarray, departure: np.ndarray) -> np.ndarray:
    """Timing rows of single vehicles ``index`` moved to ``departure``: ``float64[n, 3]``."""
    return np.column_stack([flows.interval[index], departure, departure])


def _derived(scenario: Scenario, flows: Flows, name: str, what: str, record: dict) -> Scenario:
    base = scenario.meta.get("description", scenario.name)
    meta = {
        **scenario.meta,
        "description": f"{base}; {what}",
        "transforms": (*scenario.meta.get("transforms", ()), record),
    }
    meta.pop("vehicles", None)
    if np.all(_single_vehicle(flows)):
        meta["vehicles"] = flows.n_flows
    # The network is the same; the flows are new, so no flow file describes them.
    return dataclasses.replace(scenario, name=name, flows=flows, flow_file=None, meta=meta)


def describe_surge(start: float, length: float, factor: float) -> str:
    """One line for a surge: ``arrivals ×4 during 1200-1500 s``."""
    return f"arrivals ×{factor:g} during {start:g}-{start + length:g} s"


def describe_day(hours: int, profile: str) -> str:
    """One line for a day profile of ``hours`` h."""
    peak = " (that hour at the 08:00 peak, 2nd peak 17:30)" if profile == "diurnal" else ""
    return f"{hours} h: its hour tiled {hours} times, scaled by the {profile} profile{peak}"


# ------------------------------------------------------------------------------------ surge
def surge(
    scenario: Scenario,
    start: float = SURGE_DEFAULTS["start"],
    length: float = SURGE_DEFAULTS["length"],
    factor: float = SURGE_DEFAULTS["factor"],
    seed: int = 0,
    *,
    name: str | None = None,
) -> Scenario:
    """Multiply a scenario's arrivals by ``factor`` during ``[start, start + length)``.

    Single-vehicle entries departing in the window get ``floor(factor)`` or ``ceil(factor)``
    replicas (themselves included), the copies spread over the window; periodic entries get
    ``factor`` times their rate there (rules in the module docstring). Nothing outside the window
    changes. A factor below 1 thins the window; 0 empties it.

    Args:
        scenario: Any scenario (``get_scenario``'s result).
        start: Start of the window (s, ≥ 0).
        length: Length of the window (s, > 0); ``start + length`` at most the demand's period
            (:func:`demand_period`, 3600 s for the real datasets).
        factor: Arrival multiplier in the window (finite, ≥ 0; fractions work).
        seed: Seed of the replica counts and the copies' departures (0 to 2**32 - 1).
        name: The new scenario's name; ``<name>_surge`` by default.

    Returns:
        The new scenario: same network, new flows (``flow_file`` None), ``meta`` extended with
        a ``transforms`` record and a description.

    Raises:
        ConfigError: For a parameter out of range (the message names it), a window outside the
            demand's period, or more vehicles than the engine takes.
    """
    start = _number(start, "surge: start", low=0.0)
    length = _number(length, "surge: length", low=0.0, strict=True)
    factor = _number(factor, "surge: factor", low=0.0)
    seed = _seed(seed, "surge")
    period = demand_period(scenario)
    if start + length > period:
        raise ConfigError(
            f"surge: start, length: expected a window inside {scenario.name}'s demand, 0 to "
            f"{period:g} s (start + length ≤ {period:g}), got [{start:g}, {start + length:g})"
        )
    lo, hi = start, start + length
    flows = scenario.flows
    single = _single_vehicle(flows)
    in_window = np.flatnonzero(single & (flows.start_time >= lo) & (flows.start_time < hi))
    periodic = np.flatnonzero(~single & (flows.start_time < hi))
    periodic = periodic[(flows.end_time[periodic] == -1.0) | (flows.end_time[periodic] >= lo)]
    estimate = flows.n_flows + factor * in_window.size
    for f in periodic.tolist():
        estimate += factor * _emissions_in(
            flows.start_time[f], flows.interval[f], flows.end_time[f], lo, hi
        )
    _check_total(estimate, f"surge: factor {factor:g}", scenario)

    rng = np.random.default_rng(seed)
    counts = _replica_counts(np.full(in_window.size, factor), rng)
    keep = np.ones(flows.n_flows, dtype=bool)
    keep[in_window[counts == 0]] = False
    timing = np.column_stack([flows.interval, flows.start_time, flows.end_time])
    first_pieces: dict[int, tuple[float, float, float]] = {}
    more_origin: list[int] = []
    more_timing: list[tuple[float, float, float]] = []
    if factor != 1.0:
        for f in periodic.tolist():
            s0, gap, end = flows.start_time[f], flows.interval[f], flows.end_time[f]
            pieces = [
                *_grid_pieces(s0, gap, end, -math.inf, lo, 1.0),
                *_grid_pieces(s0, gap, end, lo, hi, factor),
                *_grid_pieces(s0, gap, end, hi, math.inf, 1.0),
            ]
            if not pieces:
                keep[f] = False
                continue
            first_pieces[f] = pieces[0]
            more_origin += [f] * (len(pieces) - 1)
            more_timing += pieces[1:]
    for f, piece in first_pieces.items():
        timing[f] = piece
    vehicle, offset = _copy_departures(flows.start_time[in_window] - lo, counts, length, rng)
    copies = in_window[vehicle]
    departure = lo + offset
    order = np.lexsort((np.arange(copies.size), departure))
    copies, departure = copies[order], departure[order]
    kept = np.flatnonzero(keep)
    record = {"transform": "surge", "start": lo, "length": length, "factor": factor, "seed": seed}
    new = _assemble(
        flows,
        [kept, np.array(more_origin, dtype=np.int64), copies],
        [
            timing[kept],
            np.array(more_timing).reshape(-1, 3),
            _single_rows(flows, copies, departure),
        ],
        f"surge({flows.source}, start={lo:g}, length={length:g}, factor={factor:g}, seed={seed})",
    )
    what = describe_surge(lo, length, factor) + f" (seed {seed})"
    return _derived(scenario, new, name or f"{scenario.name}_surge", what, record)


# ------------------------------------------------------------------------------ day profile
def day_profile(
    scenario: Scenario,
    hours: int = DAY_DEFAULTS["hours"],
    profile: str | synthetic.Profile = DAY_DEFAULTS["profile"],
    seed: int = 0,
    *,
    name: str | None = None,
) -> Scenario:
    """A demand of ``hours`` hours from a scenario's one hour, shaped by a daily profile.

    The hour ``[0, 3600)`` is tiled ``hours`` times (tile ``h`` covers ``[3600 h, 3600 (h +
    1))``, t = 0 being midnight), and each tile is thinned or densified by the profile, as the
    synthetic ``<grid>_24h`` variants are: a vehicle departing ``t`` s into tile ``h`` has
    multiplier ``m(3600 h + t + ½)`` (the profile at the middle of its second), so with the
    diurnal profile (maximum 1, at 08:00) the recorded hour is the rate at the 08:00 peak and the
    night keeps about a tenth of it. Replica counts and copies follow the module docstring, one
    window per tile. A periodic entry gets, in each tile, the profile's mean over that hour
    times its rate (its part after the first hour is not tiled).

    Args:
        scenario: A scenario whose single-vehicle entries all depart in its first hour (every
            real dataset and 1 h built-in).
        hours: Hours of demand (a whole number, 1 to 168).
        profile: A preset of ``synthetic.PROFILES`` (``"diurnal"``, ``"constant"``, ``"surge"``)
            or a callable ``t -> multiplier`` on the day's time in s.
        seed: Seed of the replica counts and the copies' departures (0 to 2**32 - 1).
        name: The new scenario's name; ``<name>_<hours>h`` by default.

    Returns:
        The new scenario: same network, new flows (``flow_file`` None), ``meta`` extended.

    Raises:
        ConfigError: For an unknown profile, ``hours`` out of range, a bad seed, vehicles that
            depart after the first hour, or more vehicles than the engine takes.
    """
    max_hours = int(limits.MAX_SECONDS // _HOUR)
    if isinstance(hours, bool) or not isinstance(hours, Integral) or not 1 <= hours <= max_hours:
        raise ConfigError(
            f"day_profile: hours: expected a whole number from 1 to {max_hours}, got {hours!r}"
        )
    hours = int(hours)
    if isinstance(profile, str) and profile not in synthetic.PROFILES:
        raise ConfigError(
            f"day_profile: profile: expected one of {sorted(synthetic.PROFILES)} or a callable "
            f"t -> multiplier, got {profile!r}"
        )
    if not isinstance(profile, str) and not callable(profile):
        raise ConfigError(
            f"day_profile: profile: expected a preset name or a callable, got {profile!r}"
        )
    shape = synthetic.make_profile(profile)
    seed = _seed(seed, "day_profile")
    flows = scenario.flows
    single = _single_vehicle(flows)
    late = np.flatnonzero(single & (flows.start_time >= _HOUR))
    if late.size:
        raise ConfigError(
            f"day_profile: {scenario.name} has {late.size} vehicles departing after its first "
            f"hour (the latest at {flows.start_time[late].max():g} s); expected the demand of "
            "one hour, which is tiled"
        )
    index = np.flatnonzero(single)
    t = flows.start_time[index]
    periodic = np.flatnonzero(~single).tolist()
    multipliers = []
    for h in range(hours):
        try:
            multipliers.append(synthetic._evaluate_profile(shape, h * _HOUR + t + 0.5))
        except ConfigError as exc:
            raise ConfigError(f"day_profile: {exc}") from None
    estimate = float(sum(m.sum() for m in multipliers))
    hour_means = []
    if periodic:
        seconds = np.arange(_HOUR) + 0.5
        hour_means = [
            float(synthetic._evaluate_profile(shape, h * _HOUR + seconds).mean())
            for h in range(hours)
        ]
        for f in periodic:
            per_hour = _emissions_in(
                flows.start_time[f], flows.interval[f], flows.end_time[f], 0.0, _HOUR
            )
            estimate += per_hour * sum(hour_means)
    _check_total(estimate, f"day_profile: hours {hours}", scenario)

    rng = np.random.default_rng(seed)
    origin: list[np.ndarray] = []
    timing: list[np.ndarray] = []
    for h, weights in enumerate(multipliers):
        shift = h * _HOUR
        counts = _replica_counts(weights, rng)
        kept = counts >= 1
        # this tile's own vehicles and periodic pieces, in the input's order ...
        tile_origin = [index[kept]]
        tile_timing = [_single_rows(flows, index[kept], t[kept] + shift)]
        for f in periodic:
            pieces = _grid_pieces(
                flows.start_time[f],
                flows.interval[f],
                flows.end_time[f],
                0.0,
                _HOUR,
                hour_means[h],
            )
            rows = [
                (gap, begin + shift, -1.0 if end == -1.0 else end + shift)
                for gap, begin, end in pieces
            ]
            tile_origin.append(np.full(len(rows), f, dtype=np.int64))
            tile_timing.append(np.array(rows).reshape(-1, 3))
        order = np.argsort(
            np.concatenate([o.astype(np.float64) for o in tile_origin]), kind="stable"
        )
        origin.append(np.concatenate(tile_origin)[order])
        timing.append(np.concatenate(tile_timing)[order])
        # ... then its copies, by departure
        vehicle, offset = _copy_departures(t, counts, _HOUR, rng)
        departure = shift + offset
        copy_order = np.lexsort((np.arange(vehicle.size), departure))
        copies, departure = index[vehicle[copy_order]], departure[copy_order]
        origin.append(copies)
        timing.append(_single_rows(flows, copies, departure))
    label = profile if isinstance(profile, str) else getattr(profile, "__name__", "custom")
    record = {"transform": "day_profile", "hours": hours, "profile": label, "seed": seed}
    new = _assemble(
        flows,
        origin,
        timing,
        f"day_profile({flows.source}, hours={hours}, profile={label}, seed={seed})",
    )
    what = describe_day(hours, label) + f" (seed {seed})"
    return _derived(scenario, new, name or f"{scenario.name}_{hours}h", what, record)
