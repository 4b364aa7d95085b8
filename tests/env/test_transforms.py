"""Stress transforms of any scenario (``c2t_env.scenarios.transforms``): the surge window and the
day-long profile, on synthetic and periodic flows here and on the real datasets with the data."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections import Counter

import numpy as np
import pytest

from c2t_env import limits
from c2t_env.controllers import make_controller, run_controller
from c2t_env.core import kernels
from c2t_env.engine import Engine
from c2t_env.errors import ConfigError
from c2t_env.scenarios import (
    DATASET_VARIANTS,
    DATASETS,
    day_profile,
    demand_period,
    get_scenario,
    list_scenarios,
    surge,
    synthetic,
)
from c2t_env.scenarios import datasets as datasets_module
from c2t_env.scenarios import registry as registry_module
from c2t_env.scenarios.loader import parse_flows
from c2t_env.scenarios.network import Flows, Scenario

LO, HI = 1200.0, 1500.0


def _routes(flows: Flows, mask: np.ndarray) -> Counter:
    return Counter(tuple(flows.route(f).tolist()) for f in np.flatnonzero(mask))


def _window(t: np.ndarray, lo: float = LO, hi: float = HI) -> np.ndarray:
    return (t >= lo) & (t < hi)


def _prefix_equal(a: Flows, b: Flows, n: int) -> None:
    """The first ``n`` entries of ``a`` and ``b`` are the same flows."""
    for name in ("interval", "start_time", "end_time"):
        np.testing.assert_array_equal(getattr(a, name)[:n], getattr(b, name)[:n], err_msg=name)
    np.testing.assert_array_equal(a.vehicle[:n], b.vehicle[:n])
    np.testing.assert_array_equal(a.route_offsets[: n + 1], b.route_offsets[: n + 1])
    k = a.route_offsets[n]
    np.testing.assert_array_equal(a.route_roads[:k], b.route_roads[:k])


def _assert_valid(flows: Flows) -> None:
    """What the loader checks of a flow entry's timing, and the CSR layout."""
    assert np.all(flows.interval >= limits.MIN_FLOW_INTERVAL)
    assert np.all(flows.start_time >= 0)
    assert np.all((flows.end_time == -1.0) | (flows.end_time >= flows.start_time))
    assert flows.route_offsets[0] == 0 and flows.route_offsets[-1] == flows.route_roads.size
    assert np.all(np.diff(flows.route_offsets) >= 1)
    assert flows.vehicle.shape == (flows.n_flows, 9)


@pytest.fixture(scope="module")
def grid() -> Scenario:
    return get_scenario("grid_3x4")


# ------------------------------------------------------------------------ single-vehicle surge
def test_surge_multiplies_the_window_and_leaves_the_rest(grid: Scenario) -> None:
    out = surge(grid)
    t_in, t_out = grid.flows.start_time, out.flows.start_time
    n_in = int(_window(t_in).sum())
    assert n_in > 100
    assert int(_window(t_out).sum()) == 4 * n_in
    # outside the window the very same vehicles: same departures and routes
    assert sorted(t_out[~_window(t_out)]) == sorted(t_in[~_window(t_in)])
    assert _routes(out.flows, ~_window(t_out)) == _routes(grid.flows, ~_window(t_in))
    # every window vehicle's route appears 4 times as often, vehicle parameters kept
    inside = _routes(out.flows, _window(t_out))
    assert inside == Counter({r: 4 * c for r, c in _routes(grid.flows, _window(t_in)).items()})
    np.testing.assert_array_equal(np.unique(out.flows.vehicle, axis=0), grid.flows.vehicle[:1])
    _assert_valid(out.flows)


def test_surge_keeps_the_input_as_a_prefix_and_appends_copies(grid: Scenario) -> None:
    out = surge(grid)
    n = grid.flows.n_flows
    _prefix_equal(out.flows, grid.flows, n)
    copies = out.flows.start_time[n:]
    assert copies.size == 3 * int(_window(grid.flows.start_time).sum())
    assert np.all(_window(copies)) and np.all(copies == np.floor(copies))
    assert np.all(np.diff(copies) >= 0)  # appended by departure
    np.testing.assert_array_equal(out.flows.end_time[n:], copies)  # one vehicle each
    # the copies cover the window, not just the originals' seconds
    assert np.histogram(copies, bins=5, range=(LO, HI))[0].min() > 0.1 * copies.size
    assert out.name == "grid_3x4_surge"
    assert out.flow_file is None and out.network is grid.network
    assert out.meta["transforms"][-1] == {
        "transform": "surge",
        "start": 1200.0,
        "length": 300.0,
        "factor": 4.0,
        "seed": 0,
    }
    assert out.meta["vehicles"] == out.flows.n_flows


def test_fractional_factor_gives_floor_or_ceil_copies(grid: Scenario) -> None:
    out = surge(grid, factor=2.5, seed=3)
    before = _routes(grid.flows, _window(grid.flows.start_time))
    after = _routes(out.flows, _window(out.flows.start_time))
    n_in = sum(before.values())
    assert abs(sum(after.values()) - 2.5 * n_in) <= 1.0
    for route, count in before.items():
        assert 2 * count <= after[route] <= 3 * count, route


@pytest.mark.parametrize("factor", [0.0, 0.5])
def test_factor_below_one_thins_the_window(grid: Scenario, factor: float) -> None:
    out = surge(grid, factor=factor)
    n_in = int(_window(grid.flows.start_time).sum())
    assert abs(int(_window(out.flows.start_time).sum()) - factor * n_in) <= 1.0
    assert abs(out.flows.n_flows - (grid.flows.n_flows - n_in + factor * n_in)) <= 1.0


def test_factor_one_changes_nothing(grid: Scenario) -> None:
    out = surge(grid, factor=1.0)
    assert out.flows.n_flows == grid.flows.n_flows
    _prefix_equal(out.flows, grid.flows, grid.flows.n_flows)


def test_surge_is_deterministic_and_the_seed_moves_the_copies(grid: Scenario) -> None:
    a, b, other = surge(grid, seed=0), surge(grid, seed=0), surge(grid, seed=1)
    n = grid.flows.n_flows
    _prefix_equal(a.flows, b.flows, a.flows.n_flows)
    assert other.flows.n_flows == a.flows.n_flows  # an integer factor: the same count
    assert not np.array_equal(other.flows.start_time[n:], a.flows.start_time[n:])
    assert not np.array_equal(other.flows.route_roads, a.flows.route_roads)


def test_the_window_can_be_moved(grid: Scenario) -> None:
    out = surge(grid, start=600.0, length=900.0, factor=2.0)
    t_in, t_out = grid.flows.start_time, out.flows.start_time
    assert int(_window(t_out, 600, 1500).sum()) == 2 * int(_window(t_in, 600, 1500).sum())
    assert int((~_window(t_out, 600, 1500)).sum()) == int((~_window(t_in, 600, 1500)).sum())


def test_transforms_compose(grid: Scenario) -> None:
    twice = surge(surge(grid), start=2400.0, factor=2.0, name="twice")
    assert twice.name == "twice"
    assert [r["transform"] for r in twice.meta["transforms"]] == ["surge", "surge"]
    t = twice.flows.start_time
    assert int(_window(t).sum()) == 4 * int(_window(grid.flows.start_time).sum())
    assert int(_window(t, 2400, 2700).sum()) == 2 * int(
        _window(grid.flows.start_time, 2400, 2700).sum()
    )


# ------------------------------------------------------------------------------ periodic flows
def _periodic_scenario(grid: Scenario, which: slice = slice(None)) -> Scenario:
    """Three periodic flows on grid_3x4 routes (or the ``which`` of them): every 10 s for the
    hour, every 7 s from 100 s on forever, every 0.3 s (×4 gives 0.075 s, under the 0.1 s
    minimum) until 2000 s."""
    road = grid.network.road_ids
    routes = [[road[int(r)] for r in grid.flows.route(f)] for f in range(3)]
    vehicle = dict(synthetic.DEFAULT_VEHICLE)
    entries = [
        {"vehicle": vehicle, "route": routes[0], "interval": 10.0, "startTime": 0, "endTime": 3590},
        {"vehicle": vehicle, "route": routes[1], "interval": 7.0, "startTime": 100, "endTime": -1},
        {"vehicle": vehicle, "route": routes[2], "interval": 0.3, "startTime": 5, "endTime": 2000},
    ]
    flows = parse_flows(entries[which], grid.network, file="<periodic test>")
    return dataclasses.replace(grid, name="periodic", flows=flows, meta={})


def _emissions(flows: Flows, seconds: int) -> tuple[np.ndarray, np.ndarray]:
    """(flow, time) of every emission in the first ``seconds`` at dt 1, by the engine's rule."""
    flow, step = kernels.emission_steps(
        flows.interval, flows.start_time, flows.end_time, 1.0, seconds
    )
    return flow, step.astype(np.float64)


def test_surge_scales_a_periodic_rate(grid: Scenario) -> None:
    base = _periodic_scenario(grid, slice(0, 2))
    out = surge(base, start=1200.0, length=300.0, factor=4.0)
    _assert_valid(out.flows)
    assert out.flows.n_flows > base.flows.n_flows  # split into pieces
    assert demand_period(base) == math.inf  # a never-ending flow: any window fits
    _, t_in = _emissions(base.flows, 3600)
    _, t_out = _emissions(out.flows, 3600)
    assert np.array_equal(np.sort(t_out[~_window(t_out)]), np.sort(t_in[~_window(t_in)]))
    n_out = int(_window(t_out).sum())
    per_flow_in = np.bincount(_emissions(base.flows, 3600)[0][_window(t_in)], minlength=2)
    assert per_flow_in.tolist() == [30, 42]  # 1200..1490 every 10 s; 1206..1493 every 7 s
    # ×4 the rate: 4 · 300 / 10 = 120 and 4 · 300 / 7 ≈ 171 on the grid refined from the
    # flows' own emission times (4 · 42 = 168 of their emissions fell in the window)
    assert n_out == 120 + 171


def test_surge_splits_a_fast_periodic_flow_into_interleaved_pieces(grid: Scenario) -> None:
    base = _periodic_scenario(grid, slice(2, 3))
    out = surge(base, start=1000.0, length=500.0, factor=4.0)
    _assert_valid(out.flows)
    # 0.3 s / 4 = 0.075 s, dealt over two interleaved flows of 0.15 s
    np.testing.assert_allclose(out.flows.interval, [0.3, 0.15, 0.15, 0.3])
    _, t_in = _emissions(base.flows, 3600)
    _, t_out = _emissions(out.flows, 3600)
    lo, hi = 1000.0, 1500.0
    n_in, n_out = int(_window(t_in, lo, hi).sum()), int(_window(t_out, lo, hi).sum())
    assert n_in == 1666
    # a flow faster than the step emits several vehicles per step, and one that starts between
    # two steps emits once at the first and then by its interval (CityFlow's rule), so pieces
    # that start and end between steps lose a few emissions at their edges (24 of 6664 here)
    assert abs(n_out - 4 * n_in) <= 0.01 * 4 * n_in
    assert abs(int((~_window(t_out, lo, hi)).sum()) - int((~_window(t_in, lo, hi)).sum())) <= 10


# ---------------------------------------------------------------------------------- day profile
def test_day_profile_counts_follow_the_profile(grid: Scenario) -> None:
    day = day_profile(grid)
    assert day.name == "grid_3x4_24h" and demand_period(day) == 86400.0
    _assert_valid(day.flows)
    shape = synthetic.diurnal_profile()
    t = grid.flows.start_time
    counts = np.bincount((day.flows.start_time // 3600).astype(int), minlength=24)
    assert counts.size == 24
    for h in range(24):
        expected = float(shape(h * 3600.0 + t + 0.5).sum())
        assert abs(counts[h] - expected) <= 1.0, h
    # the recorded hour is the 08:00 peak: the hour around it keeps most of it, the night little
    assert counts[8] > 0.8 * grid.flows.n_flows
    assert counts[1] < 0.1 * grid.flows.n_flows
    # the tiles' vehicles are the hour's own, moved by whole hours
    tile = day.flows.start_time[(day.flows.start_time // 3600) == 8] - 8 * 3600.0
    assert set(tile.tolist()) <= set(t.tolist())


def test_day_profile_is_deterministic_and_seeded(grid: Scenario) -> None:
    a, b, other = (
        day_profile(grid, hours=3),
        day_profile(grid, hours=3),
        day_profile(grid, 3, seed=1),
    )
    _prefix_equal(a.flows, b.flows, a.flows.n_flows)
    assert not np.array_equal(a.flows.route_roads, other.flows.route_roads)


def test_constant_profile_tiles_the_hour_exactly(grid: Scenario) -> None:
    day = day_profile(grid, hours=3, profile="constant")
    n = grid.flows.n_flows
    assert day.flows.n_flows == 3 * n
    for h in range(3):
        np.testing.assert_array_equal(
            day.flows.start_time[h * n : (h + 1) * n], grid.flows.start_time + 3600.0 * h
        )
    np.testing.assert_array_equal(
        day.flows.route_roads[: grid.flows.route_roads.size], grid.flows.route_roads
    )


def test_a_profile_above_one_densifies(grid: Scenario) -> None:
    def double(t: np.ndarray) -> np.ndarray:
        return np.full_like(t, 2.0)

    day = day_profile(grid, hours=2, profile=double)
    counts = np.bincount((day.flows.start_time // 3600).astype(int))
    np.testing.assert_array_equal(counts, [2 * grid.flows.n_flows] * 2)
    assert day.meta["transforms"][-1]["profile"] == "double"


def test_day_profile_tiles_periodic_flows_by_the_hours_mean(grid: Scenario) -> None:
    base = _periodic_scenario(grid)
    day = day_profile(base, hours=24)
    _assert_valid(day.flows)
    _, t = _emissions(day.flows, 86400)
    counts = np.bincount((t // 3600).astype(int), minlength=24)
    shape = synthetic.diurnal_profile()
    _, t_hour = _emissions(base.flows, 3600)
    for h in (1, 8, 17):
        mean = float(shape(h * 3600.0 + np.arange(3600.0) + 0.5).mean())
        assert abs(counts[h] - mean * t_hour.size) <= 0.02 * t_hour.size + 3, h


# ------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"factor": -1.0}, r"surge: factor: expected a finite number ≥ 0, got -1"),
        ({"factor": math.nan}, r"surge: factor"),
        ({"factor": "4"}, r"surge: factor"),
        ({"length": 0.0}, r"surge: length: expected a finite number > 0"),
        ({"start": -5.0}, r"surge: start: expected a finite number ≥ 0"),
        ({"start": 3500.0}, r"surge: start, length: expected a window inside .* 0 to 3600 s"),
        ({"start": 0.0, "length": 7200.0}, r"surge: start, length"),
        ({"seed": -1}, r"surge: seed"),
        ({"factor": 1e9}, r"surge: factor 1e\+09: would give .* vehicles"),
    ],
)
def test_bad_surge_parameters_raise(grid: Scenario, kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        surge(grid, **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"profile": "weekly"}, r"day_profile: profile: expected one of \['constant', 'diurnal'"),
        ({"profile": 3}, r"day_profile: profile"),
        ({"hours": 0}, r"day_profile: hours: expected a whole number from 1 to 168, got 0"),
        ({"hours": 1.5}, r"day_profile: hours"),
        ({"hours": 169}, r"day_profile: hours"),
        ({"seed": 2**40}, r"day_profile: seed"),
        ({"profile": lambda t: -np.ones_like(t)}, r"day_profile: profile: expected finite"),
    ],
)
def test_bad_day_parameters_raise(grid: Scenario, kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        day_profile(grid, **kwargs)


def test_day_profile_refuses_more_than_an_hour(grid: Scenario) -> None:
    longer = dataclasses.replace(grid, flows=surge(grid).flows)  # still 1 h
    day_profile(longer, hours=1)
    late = dataclasses.replace(
        grid.flows, start_time=grid.flows.start_time + 100.0, end_time=grid.flows.end_time + 100.0
    )
    with pytest.raises(ConfigError, match="departing after its first hour"):
        day_profile(dataclasses.replace(grid, flows=late))


# ---------------------------------------------------------------------------- engine, registry
def test_a_transformed_scenario_runs_in_the_engine(grid: Scenario) -> None:
    engine = Engine(surge(grid), seed=0, horizon=1300.0)
    run_controller(engine, make_controller("maxpressure"), 1300.0)
    # the surge's first 100 s add about 3 × 100 / 300 of its copies
    assert engine.counts()["emitted"] > int((grid.flows.start_time <= 1300).sum()) + 300


def test_synthetic_variants_are_unchanged() -> None:
    """The grids' variants are still drawn as Poisson demand, with the same surge as before."""
    assert registry_module._SURGE == {"start": 1200.0, "length": 300.0, "factor": 4.0}
    roadnet = registry_module.builtin_roadnet("grid_4x4_surge")
    drawn = synthetic.poisson_demand(
        roadnet,
        duration=3600.0,
        rate=2983.0 / 16,
        profile="surge",
        profile_kwargs={"start": 1200.0, "length": 300.0, "factor": 4.0},
        turn_probs=(0.10, 0.61, 0.29),
        seed=0,
    )
    built = get_scenario("grid_4x4_surge")
    assert built.flows.n_flows == len(drawn)
    np.testing.assert_array_equal(built.flows.start_time, [f["startTime"] for f in drawn])
    assert "transforms" not in built.meta and built.meta["kind"] == "synthetic"


def test_variant_names_are_listed() -> None:
    assert len(DATASET_VARIANTS) == 2 * len(DATASETS)
    listing = list_scenarios()
    for name in DATASETS:
        for suffix in ("_surge", "_24h"):
            assert name + suffix in DATASET_VARIANTS
            assert listing[name + suffix].startswith(f"real dataset variant: {name}, ")


# ----------------------------------------------------------------------------- the real data
@pytest.mark.data
def test_every_dataset_variant_resolves(data_dir, monkeypatch) -> None:
    # each dataset read once for its two variants (the files are the real ones)
    monkeypatch.setattr(
        registry_module.datasets, "load_dataset", functools.cache(datasets_module.load_dataset)
    )
    listing = list_scenarios()
    for name in DATASET_VARIANTS:
        dataset = name.rsplit("_", 1)[0]
        scenario = get_scenario(name)
        assert scenario.name == name and scenario.meta["dataset"] == dataset
        assert scenario.roadnet_file is not None and scenario.flow_file is None
        assert "(available)" in listing[name]
        if name.endswith("_24h"):
            assert demand_period(scenario) == 86400.0
        else:
            assert demand_period(scenario) == 3600.0


@pytest.fixture(scope="module")
def jinan_1(data_dir) -> Scenario:
    return get_scenario("jinan_1")


@pytest.mark.data
def test_jinan_1_surge_counts(jinan_1: Scenario) -> None:
    base, out = jinan_1, get_scenario("jinan_1_surge")
    t_in, t_out = base.flows.start_time, out.flows.start_time
    assert int(_window(t_out).sum()) == 4 * int(_window(t_in).sum()) == 4 * 256
    assert int((~_window(t_out)).sum()) == int((~_window(t_in)).sum())
    _prefix_equal(out.flows, base.flows, base.flows.n_flows)
    _prefix_equal(out.flows, surge(base).flows, out.flows.n_flows)  # the name is the transform
    seeded = get_scenario("jinan_1_surge", seed=1)
    assert seeded.flows.n_flows == out.flows.n_flows
    assert not np.array_equal(seeded.flows.start_time, out.flows.start_time)


@pytest.mark.data
def test_hangzhou_2_24h_follows_the_profile(data_dir) -> None:
    base, day = get_scenario("hangzhou_2"), get_scenario("hangzhou_2_24h")
    counts = np.bincount((day.flows.start_time // 3600).astype(int), minlength=24)
    shape = synthetic.diurnal_profile()
    mean = np.array([shape(h * 3600.0 + np.arange(3600.0) + 0.5).mean() for h in range(24)])
    t = base.flows.start_time
    for h in range(24):
        assert abs(counts[h] - float(shape(h * 3600.0 + t + 0.5).sum())) <= 1.0, h
    # the recorded hour's own departures are not uniform, so tiles deviate from the hour's mean
    # multiplier times its vehicles by up to ~10 % where the profile changes fast
    np.testing.assert_allclose(counts, mean * base.flows.n_flows, rtol=0.12, atol=30)
    assert counts[8] == 6502 and counts.sum() == day.flows.n_flows == 79612  # as measured


@pytest.mark.data
def test_the_surge_raises_maxpressure_travel_time(jinan_1: Scenario) -> None:
    att = {}
    for scenario in (jinan_1, surge(jinan_1)):
        engine = Engine(scenario, seed=0, horizon=3600.0)
        run_controller(engine, make_controller("maxpressure"), 3600.0)
        att[scenario.name] = engine.average_travel_time()
    # measured: 349.4 s and 388.9 s
    assert att["jinan_1_surge"] > 1.05 * att["jinan_1"], att


@pytest.mark.data
def test_a_recipe_config_takes_a_variant(data_dir) -> None:
    """``env.scenario=jinan_1_surge`` composes; the env resolves it with ``get_scenario`` (as
    ``VectorTrafficEnv`` does), so no conf/env file is needed per variant."""
    from recipes.config import compose_config

    cfg = compose_config(["env=jinan_1", "env.scenario=jinan_1_surge"])
    assert cfg.env.scenario == "jinan_1_surge"
    assert get_scenario(cfg.env.scenario).flows.n_flows == 7063  # 6295 + 3 · 256
