"""Synthetic generators: the grid's layout against the real networks, and the demand's statistics.

Statistical tests use fixed seeds and tolerances of 4-5 standard deviations derived from the
Poisson or binomial variance, so they fail for a wrong rate or share, not by chance.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from c2t_env.errors import ConfigError
from c2t_env.scenarios import synthetic
from c2t_env.scenarios.jsonnum import as_cityflow_reads
from c2t_env.scenarios.loader import load_scenario, parse_flows, parse_roadnet
from c2t_env.scenarios.network import GO_STRAIGHT, TURN_LEFT, TURN_RIGHT, Network

# The real roadnets and the grid_roadnet arguments that should reproduce them.
REAL_GRIDS = {
    "jinan_3x4/roadnet_3_4.json": {"rows": 3, "cols": 4},
    "hangzhou_4x4/roadnet_4_4.json": {"rows": 4, "cols": 4, "block_ew": 800.0, "block_ns": 600.0},
    "newyork_16x3/roadnet_16_3.json": {
        "rows": 16,
        "cols": 3,
        "block_ew": 350.0,
        "block_ns": 100.0,
        "intersection_width": 11.0,
    },
}


def _approach_dir(network: Network, road: int) -> int:
    """Direction of travel D of a road, from its id ``road_X_Y_D``."""
    return int(network.road_ids[road].rsplit("_", 1)[1])


def _json_differences(ours: object, real: object, path: str = "") -> list[str]:
    """Where two decoded JSON values differ, up to int vs float and 1e-6 in numbers, and the order
    within ``availableRoadLinks`` (a set, which the real files list in CPython set order)."""
    differs = [f"{path}: {ours!r:.80} != {real!r:.80}"]
    if isinstance(real, dict):
        if not isinstance(ours, dict) or list(ours) != list(real):
            return differs
        return [d for key in real for d in _json_differences(ours[key], real[key], f"{path}.{key}")]
    if isinstance(real, list):
        if not isinstance(ours, list) or len(ours) != len(real):
            return differs
        if path.endswith("availableRoadLinks"):
            return [] if sorted(ours) == sorted(real) else differs
        pairs = enumerate(zip(ours, real, strict=True))
        return [d for k, (a, b) in pairs for d in _json_differences(a, b, f"{path}[{k}]")]
    if isinstance(real, (bool, str)):
        return [] if ours == real and type(ours) is type(real) else differs
    if isinstance(ours, bool) or not math.isclose(ours, real, abs_tol=1e-6):
        return differs
    return []


def _phase_sets(network: Network, intersection: int) -> list[set[int]]:
    """Each light phase of an intersection as a set of the intersection's roadLink indices."""
    first_link = network.intersection_roadlink_offsets[intersection]
    phases = range(
        network.intersection_phase_offsets[intersection],
        network.intersection_phase_offsets[intersection + 1],
    )
    return [
        {
            int(k) - int(first_link)
            for k in network.phase_roadlinks[
                network.phase_roadlink_offsets[p] : network.phase_roadlink_offsets[p + 1]
            ]
        }
        for p in phases
    ]


# ----------------------------------------------------------------------------------------------
# Road network


def test_grid_3x4_has_the_jinan_counts() -> None:
    network = parse_roadnet(synthetic.grid_roadnet(3, 4))
    assert network.n_intersections == 26
    assert int(network.intersection_virtual.sum()) == 14
    assert network.signalized.size == 12
    assert network.n_roads == 62
    assert network.n_lanes == 186
    assert network.n_roadlinks == 12 * 12
    assert network.n_lanelinks == 12 * 36
    links_per_intersection = np.diff(network.intersection_roadlink_offsets)
    assert np.all(links_per_intersection[network.signalized] == 12)
    assert np.all(links_per_intersection[network.intersection_virtual] == 0)
    lanelinks_per_intersection = np.bincount(
        network.roadlink_intersection[network.lanelink_roadlink], minlength=network.n_intersections
    )
    assert np.all(lanelinks_per_intersection[network.signalized] == 36)
    phases_per_intersection = np.diff(network.intersection_phase_offsets)
    assert np.all(phases_per_intersection[network.signalized] == 9)


@pytest.mark.parametrize(("rows", "cols"), [(1, 1), (2, 5), (28, 7)])
def test_grid_counts_for_any_size(rows: int, cols: int) -> None:
    roadnet = synthetic.grid_roadnet(rows, cols)
    n_virtual = 2 * (rows + cols)
    assert len(roadnet["intersections"]) == rows * cols + n_virtual
    # Each real intersection has 4 outgoing roads; the virtual ones 1 each.
    assert len(roadnet["roads"]) == 4 * rows * cols + n_virtual
    assert len(synthetic.entry_roads(roadnet)) == n_virtual


def test_grid_ids_positions_and_order() -> None:
    rows, cols, ew, ns = 2, 3, 300.0, 500.0
    roadnet = synthetic.grid_roadnet(rows, cols, block_ew=ew, block_ns=ns)
    keys = []
    for it in roadnet["intersections"]:
        _, x, y = it["id"].split("_")
        x, y = int(x), int(y)
        keys.append((x, y))
        real = 1 <= x <= cols and 1 <= y <= rows
        assert it["virtual"] is (not real)
        assert (it["point"]["x"], it["point"]["y"]) == ((x - 1) * ew, (y - 1) * ns)
        if not real:  # exactly one coordinate outside, by one step: no corners
            assert (x in (0, cols + 1)) != (y in (0, rows + 1))
            assert 1 <= x <= cols or 1 <= y <= rows
    assert keys == sorted(keys)
    road_keys = []
    for road in roadnet["roads"]:
        _, x, y, d = road["id"].split("_")
        x, y, d = int(x), int(y), int(d)
        road_keys.append((x, y, d))
        dx, dy = ((1, 0), (0, 1), (-1, 0), (0, -1))[d]
        assert road["startIntersection"] == f"intersection_{x}_{y}"
        assert road["endIntersection"] == f"intersection_{x + dx}_{y + dy}"
    assert road_keys == sorted(road_keys)


def test_grid_block_lengths_and_lane_lengths() -> None:
    ew, ns, width = 300.0, 500.0, 12.0
    roadnet = synthetic.grid_roadnet(2, 3, block_ew=ew, block_ns=ns, intersection_width=width)
    network = parse_roadnet(roadnet)
    for r in range(network.n_roads):
        block = ew if _approach_dir(network, r) in (0, 2) else ns
        assert network.road_length[r] == pytest.approx(block)
        # Lanes are trimmed by the width of each real end intersection.
        trimmed = block - width * (
            int(not network.intersection_virtual[network.road_start[r]])
            + int(not network.intersection_virtual[network.road_end[r]])
        )
        lanes = slice(network.road_lane_offsets[r], network.road_lane_offsets[r + 1])
        np.testing.assert_allclose(network.lane_length[lanes], trimmed)
    np.testing.assert_array_equal(network.lane_width, 4.0)
    np.testing.assert_array_equal(network.lane_max_speed, 11.111)


def test_grid_lanes_are_dedicated_and_feed_every_exit_lane() -> None:
    network = parse_roadnet(synthetic.grid_roadnet(3, 4))
    lane_for_turn = {TURN_LEFT: 0, GO_STRAIGHT: 1, TURN_RIGHT: 2}
    for k in range(network.n_roadlinks):
        links = np.flatnonzero(network.lanelink_roadlink == k)
        start_lanes = network.lane_index[network.lanelink_start_lane[links]]
        end_lanes = network.lane_index[network.lanelink_end_lane[links]]
        assert set(start_lanes.tolist()) == {lane_for_turn[int(network.roadlink_type[k])]}
        assert sorted(end_lanes.tolist()) == [0, 1, 2]


def test_grid_turn_types_follow_the_directions() -> None:
    network = parse_roadnet(synthetic.grid_roadnet(3, 4))
    for k in range(network.n_roadlinks):
        a = _approach_dir(network, int(network.roadlink_start_road[k]))
        b = _approach_dir(network, int(network.roadlink_end_road[k]))
        expected = {0: GO_STRAIGHT, 1: TURN_LEFT, 3: TURN_RIGHT}[(b - a) % 4]
        assert network.roadlink_type[k] == expected


def test_grid_phases_are_the_real_files_nine() -> None:
    network = parse_roadnet(synthetic.grid_roadnet(3, 4))
    for i in network.signalized:
        links = range(
            network.intersection_roadlink_offsets[i], network.intersection_roadlink_offsets[i + 1]
        )
        movement = {
            k - links[0]: (
                int(network.roadlink_type[k]),
                _approach_dir(network, int(network.roadlink_start_road[k])),
            )
            for k in links
        }

        def select(types: set[int], dirs: set[int], movement: dict = movement) -> set[int]:
            return {k for k, (t, d) in movement.items() if t in types and d in dirs}

        right = select({TURN_RIGHT}, {0, 1, 2, 3})
        through_left = {GO_STRAIGHT, TURN_LEFT}
        expected = [
            right,
            right | select({GO_STRAIGHT}, {0, 2}),  # WT + ET
            right | select({GO_STRAIGHT}, {1, 3}),  # NT + ST
            right | select({TURN_LEFT}, {0, 2}),  # WL + EL
            right | select({TURN_LEFT}, {1, 3}),  # NL + SL
            right | select(through_left, {0}),  # from W
            right | select(through_left, {2}),  # from E
            right | select(through_left, {1}),  # from S
            right | select(through_left, {3}),  # from N
        ]
        assert _phase_sets(network, int(i)) == expected
        phase_times = network.phase_time[
            network.intersection_phase_offsets[i] : network.intersection_phase_offsets[i + 1]
        ]
        assert phase_times.tolist() == [5.0] + [30.0] * 8


def test_lane_links_join_the_lane_ends_on_the_right_hand_side() -> None:
    width, lane_width = 15.0, 4.0
    roadnet = synthetic.grid_roadnet(2, 2, intersection_width=width, lane_width=lane_width)
    roads = {road["id"]: road for road in roadnet["roads"]}
    unit = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))

    def lane_point(road_id: str, lane: int, at_end: bool) -> tuple[float, float]:
        road = roads[road_id]
        dx, dy = unit[int(road_id.rsplit("_", 1)[1])]
        p = road["points"][-1 if at_end else 0]
        along = -width if at_end else width
        shift = (lane + 0.5) * lane_width  # to the right of travel: (dy, -dx)
        return (p["x"] + dx * along + dy * shift, p["y"] + dy * along - dx * shift)

    for it in roadnet["intersections"]:
        for link in it["roadLinks"]:
            for lane_link in link["laneLinks"]:
                points = lane_link["points"]
                assert len(points) == 11
                start = lane_point(link["startRoad"], lane_link["startLaneIndex"], at_end=True)
                end = lane_point(link["endRoad"], lane_link["endLaneIndex"], at_end=False)
                assert (points[0]["x"], points[0]["y"]) == pytest.approx(start)
                assert (points[-1]["x"], points[-1]["y"]) == pytest.approx(end)
                # The curve stays inside the intersection's box.
                for p in points:
                    assert abs(p["x"] - it["point"]["x"]) <= width + 1e-9
                    assert abs(p["y"] - it["point"]["y"]) <= width + 1e-9


@pytest.mark.data
@pytest.mark.parametrize("relative", sorted(REAL_GRIDS))
def test_grid_reproduces_the_real_roadnet_json(data_dir, relative: str) -> None:
    real = json.loads((data_dir / relative).read_text())
    ours = synthetic.grid_roadnet(**REAL_GRIDS[relative])
    assert _json_differences(ours, real) == []


@pytest.mark.data
def test_grid_network_equals_the_real_jinan_network(data_dir) -> None:
    real = parse_roadnet(json.loads((data_dir / "jinan_3x4/roadnet_3_4.json").read_text()))
    ours = parse_roadnet(synthetic.grid_roadnet(3, 4))
    for field in dataclasses.fields(Network):
        if field.name in ("source", "phase_roadlinks"):
            continue
        a, b = getattr(ours, field.name), getattr(real, field.name)
        if isinstance(b, np.ndarray) and b.dtype.kind == "f":
            np.testing.assert_allclose(a, b, atol=1e-9, err_msg=field.name)
        elif isinstance(b, np.ndarray):
            assert a.dtype == b.dtype, field.name
            np.testing.assert_array_equal(a, b, err_msg=field.name)
        else:
            assert a == b, field.name
    for i in real.signalized:
        assert _phase_sets(ours, int(i)) == _phase_sets(real, int(i))


def test_grid_with_other_lane_counts() -> None:
    for lanes in (1, 2, 4):
        network = parse_roadnet(synthetic.grid_roadnet(2, 2, lanes=lanes))
        assert network.n_lanes == network.n_roads * lanes
        straight = np.flatnonzero(network.roadlink_type == GO_STRAIGHT)
        n_straight_lanes = lanes - 2 if lanes >= 3 else lanes
        assert np.isin(network.lanelink_roadlink, straight).sum() == (
            straight.size * n_straight_lanes * lanes
        )


@pytest.mark.parametrize(
    "kwargs",
    [
        {"rows": 0, "cols": 3},
        {"rows": 2, "cols": 2.5},
        {"rows": 2, "cols": 2, "block_ew": -1.0},
        {"rows": 2, "cols": 2, "lanes": 0},
        {"rows": 2, "cols": 2, "block_ns": 20.0},  # shorter than two intersection widths
        {"rows": 2, "cols": 2, "intersection_width": float("nan")},
    ],
)
def test_grid_rejects_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        synthetic.grid_roadnet(**kwargs)


# ----------------------------------------------------------------------------------------------
# Demand


def _departures(flows: list[dict]) -> np.ndarray:
    return np.array([f["startTime"] for f in flows], dtype=np.int64)


def test_departures_per_entry_road_match_rate_times_duration() -> None:
    roadnet = synthetic.grid_roadnet(2, 2)
    rate, duration = 720.0, 36000.0
    flows = synthetic.poisson_demand(roadnet, rate=rate, duration=duration, seed=3)
    entries = synthetic.entry_roads(roadnet)
    counts = {road: 0 for road in entries}
    for f in flows:
        counts[f["route"][0]] += 1
    expected = rate * duration / 3600.0
    for road, count in counts.items():
        assert abs(count - expected) < 4.5 * math.sqrt(expected), road
    total = expected * len(entries)
    assert abs(len(flows) - total) < 4.0 * math.sqrt(total)
    departures = _departures(flows)
    assert departures.min() >= 0
    assert departures.max() < duration


def test_arrival_counts_are_poisson_distributed() -> None:
    # Counts per road and minute: for a Poisson process the variance equals the mean.
    roadnet = synthetic.grid_roadnet(2, 2)
    rate, duration = 720.0, 36000.0
    flows = synthetic.poisson_demand(roadnet, rate=rate, duration=duration, seed=4)
    entries = {road: k for k, road in enumerate(synthetic.entry_roads(roadnet))}
    minute = _departures(flows) // 60
    road = np.array([entries[f["route"][0]] for f in flows])
    counts = np.zeros((int(duration // 60), len(entries)))
    np.add.at(counts, (minute, road), 1)
    mu = rate / 60.0
    assert counts.mean() == pytest.approx(mu, rel=4.0 / math.sqrt(counts.sum()))
    dispersion = counts.var(ddof=1) / counts.mean()
    # sd of the sample variance of Poisson counts: sqrt((mu + 2 mu²) / n), relative to mu.
    tolerance = 4.0 * math.sqrt((1.0 / mu + 2.0) / counts.size)
    assert abs(dispersion - 1.0) < tolerance


def test_turn_shares_match_turn_probs() -> None:
    roadnet = synthetic.grid_roadnet(3, 4)
    probs = (0.2, 0.5, 0.3)
    flows = synthetic.poisson_demand(roadnet, rate=1000.0, turn_probs=probs, seed=5)
    turn_of = {}
    for it in roadnet["intersections"]:
        for link in it["roadLinks"]:
            turn_of[(link["startRoad"], link["endRoad"])] = link["type"]
    counts = dict.fromkeys(("turn_left", "go_straight", "turn_right"), 0)
    for f in flows:
        for a, b in zip(f["route"], f["route"][1:], strict=False):
            counts[turn_of[(a, b)]] += 1
    n = sum(counts.values())
    assert n > 20000
    for turn, p in zip(("turn_left", "go_straight", "turn_right"), probs, strict=True):
        assert abs(counts[turn] - n * p) < 4.0 * math.sqrt(n * p * (1 - p)), turn


def test_routes_are_valid_and_end_at_a_virtual_intersection() -> None:
    roadnet = synthetic.grid_roadnet(3, 4)
    flows = synthetic.poisson_demand(roadnet, rate=300.0, seed=6)
    network = parse_roadnet(roadnet)
    parsed = parse_flows(flows, network)  # raises for an undrivable route
    assert parsed.n_flows == len(flows)
    virtual = network.intersection_virtual
    for f in range(parsed.n_flows):
        route = parsed.route(f)
        assert virtual[network.road_start[route[0]]]
        assert virtual[network.road_end[route[-1]]]
        assert not np.any(virtual[network.road_end[route[:-1]]])
    np.testing.assert_array_equal(parsed.start_time, parsed.end_time)
    np.testing.assert_array_equal(parsed.interval, 1.0)
    assert np.all(np.diff(parsed.start_time) >= 0)


def test_flow_entries_have_the_real_files_layout() -> None:
    flows = synthetic.poisson_demand(synthetic.grid_roadnet(1, 2), rate=100.0, seed=7)
    assert flows
    for f in flows:
        assert list(f) == ["vehicle", "route", "interval", "startTime", "endTime"]
        assert isinstance(f["startTime"], int)
        assert f["startTime"] == f["endTime"]
        assert f["interval"] == 1.0
        assert f["vehicle"] == dict(synthetic.DEFAULT_VEHICLE)
    json.dumps(flows)  # plain JSON types only


@pytest.mark.data
def test_default_vehicle_is_the_real_files_vehicle(data_dir) -> None:
    real = json.loads((data_dir / "jinan_3x4/anon_3_4_jinan_real.json").read_text())
    assert dict(synthetic.DEFAULT_VEHICLE) == real[0]["vehicle"]


def test_straight_only_routes_cross_the_grid() -> None:
    rows, cols = 2, 3
    roadnet = synthetic.grid_roadnet(rows, cols)
    flows = synthetic.poisson_demand(roadnet, rate=200.0, turn_probs=(0.0, 1.0, 0.0), seed=8)
    for f in flows:
        direction = int(f["route"][0].rsplit("_", 1)[1])
        assert len(f["route"]) == (cols + 1 if direction in (0, 2) else rows + 1)
        assert {int(r.rsplit("_", 1)[1]) for r in f["route"]} == {direction}


def test_route_length_limit_raises() -> None:
    roadnet = synthetic.grid_roadnet(3, 4)
    with pytest.raises(ConfigError, match="max_route_roads"):
        synthetic.poisson_demand(roadnet, turn_probs=(0.0, 1.0, 0.0), max_route_roads=2)


def test_surge_window_has_four_times_the_rate() -> None:
    roadnet = synthetic.grid_roadnet(2, 2)  # 8 entry roads
    rate = 1800.0
    flows = synthetic.poisson_demand(roadnet, rate=rate, profile="surge", seed=9)
    t = _departures(flows)
    inside = int(np.sum((t >= 1200) & (t < 1500)))
    outside = int(np.sum((t < 1200) | (t >= 1500)))
    ratio = (inside / 300.0) / (outside / 3300.0)
    # Delta method: var(ratio) / ratio² ≈ 1 / inside + 1 / outside for Poisson counts.
    assert abs(ratio - 4.0) < 4.0 * 4.0 * math.sqrt(1.0 / inside + 1.0 / outside)
    # Just outside the window, the base rate.
    base = rate * 8 / 3600.0 * 300.0
    for lo in (900, 1500):
        count = int(np.sum((t >= lo) & (t < lo + 300)))
        assert abs(count - base) < 4.0 * math.sqrt(base), lo


def test_surge_window_can_be_moved() -> None:
    roadnet = synthetic.grid_roadnet(1, 1)
    flows = synthetic.poisson_demand(
        roadnet,
        rate=3600.0,
        profile="surge",
        profile_kwargs={"start": 600.0, "length": 60.0, "factor": 10.0},
        seed=10,
    )
    t = _departures(flows)
    inside = int(np.sum((t >= 600) & (t < 660)))
    expected = 10 * 4 * 60.0  # 10 × (4 roads at 1 veh/s) × 60 s
    assert abs(inside - expected) < 4.0 * math.sqrt(expected)


def test_diurnal_profile_peaks_and_night_trough() -> None:
    profile = synthetic.diurnal_profile()
    t = np.arange(0.0, 86400.0, 10.0)
    m = profile(t)
    hours = t / 3600.0
    assert m.max() == pytest.approx(1.0)
    assert hours[np.argmax(m)] == pytest.approx(8.0, abs=1 / 60)
    afternoon = hours >= 12.0
    assert hours[afternoon][np.argmax(m[afternoon])] == pytest.approx(17.5, abs=1 / 60)
    night = (hours >= 0.0) & (hours < 5.0)
    assert m[night].max() < 0.3
    assert m[night].min() < 0.1
    assert 0.3 < profile(np.array([13 * 3600.0]))[0] < 0.8  # midday between night and peaks
    np.testing.assert_allclose(profile(t + 86400.0), m)  # periodic
    assert np.abs(np.diff(m)).max() < 0.005  # smooth at 10 s resolution


def test_diurnal_demand_follows_the_profile() -> None:
    roadnet = synthetic.grid_roadnet(1, 1)  # 4 entry roads
    rate = 1500.0
    flows = synthetic.poisson_demand(
        roadnet, rate=rate, duration=86400.0, profile="diurnal", seed=11
    )
    t = _departures(flows)
    hourly = np.bincount(t // 3600, minlength=24)
    profile = synthetic.diurnal_profile()
    seconds = np.arange(86400.0) + 0.5
    expected = rate * 4 / 3600.0 * profile(seconds).reshape(24, 3600).sum(axis=1)
    assert np.all(np.abs(hourly - expected) < 5.0 * np.sqrt(expected))
    # Peaks and trough, on one-hour windows centred every 15 minutes.
    centres = np.arange(0.5, 23.5, 0.25)
    windows = np.array([np.sum(np.abs(t / 3600.0 - c) < 0.5) for c in centres])
    morning, evening = centres < 12.5, centres >= 12.5
    assert abs(centres[morning][np.argmax(windows[morning])] - 8.0) <= 0.75
    assert abs(centres[evening][np.argmax(windows[evening])] - 17.5) <= 0.75
    assert windows[(centres >= 1.0) & (centres <= 3.0)].max() < 0.2 * windows.max()


def test_callable_profile_scalar_only() -> None:
    roadnet = synthetic.grid_roadnet(1, 1)

    def first_half(t: float) -> float:
        return 2.0 if t < 1800.0 else 0.0

    flows = synthetic.poisson_demand(roadnet, rate=900.0, profile=first_half, seed=12)
    t = _departures(flows)
    assert t.max() < 1800
    expected = 2.0 * 900.0 * 4 * 0.5
    assert abs(t.size - expected) < 4.0 * math.sqrt(expected)


def test_same_seed_same_flows_other_seed_other_flows() -> None:
    roadnet = synthetic.grid_roadnet(3, 4)
    a = synthetic.poisson_demand(roadnet, rate=200.0, seed=13)
    b = synthetic.poisson_demand(roadnet, rate=200.0, seed=13)
    c = synthetic.poisson_demand(roadnet, rate=200.0, seed=14)
    assert a == b
    assert a != c


@pytest.mark.parametrize(
    "kwargs",
    [
        {"rate": -1.0},
        {"rate": float("inf")},
        {"duration": 0.0},
        {"turn_probs": (0.5, 0.5, 0.5)},
        {"turn_probs": (-0.1, 0.6, 0.5)},
        {"turn_probs": (0.5, 0.5)},
        {"profile": "rush"},
        {"profile": lambda t: -np.ones_like(t)},
        {"profile": "surge", "profile_kwargs": {"start": 0.0, "width": 1.0}},
        {"vehicle": {"length": 5.0}},
    ],
)
def test_demand_rejects_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        synthetic.poisson_demand(synthetic.grid_roadnet(1, 1), **kwargs)


def test_write_cityflow_round_trip(tmp_path) -> None:
    roadnet = synthetic.grid_roadnet(2, 3)
    flows = synthetic.poisson_demand(roadnet, rate=300.0, seed=15)
    roadnet_path, flow_path = synthetic.write_cityflow(roadnet, flows, tmp_path / "out")
    assert json.loads(roadnet_path.read_text()) == roadnet
    assert json.loads(flow_path.read_text()) == flows
    scenario = load_scenario(roadnet_path, flow_path)
    # the files hold Python's shortest digits, read back as CityFlow's rapidjson reads them
    network = parse_roadnet(as_cityflow_reads(roadnet))
    parsed = parse_flows(as_cityflow_reads(flows), network)
    for field in dataclasses.fields(Network):
        if field.name != "source":
            a, b = getattr(scenario.network, field.name), getattr(network, field.name)
            assert np.array_equal(a, b) if isinstance(b, np.ndarray) else a == b, field.name
    for name in ("vehicle", "route_offsets", "route_roads", "interval", "start_time", "end_time"):
        np.testing.assert_array_equal(getattr(scenario.flows, name), getattr(parsed, name))
