"""The scenario registry: built-in names and their calibration, the resolver, and file output."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from c2t_env.errors import C2TError, ConfigError, DatasetNotFoundError
from c2t_env.scenarios import datasets, registry, synthetic
from c2t_env.scenarios.loader import load_scenario
from c2t_env.scenarios.network import Flows, Network, Scenario

BASES = {
    # name: (rows, cols, vehicles per hour)
    "grid_3x4": (3, 4, 6295.0),
    "grid_4x4": (4, 4, 2983.0),
    "grid_28x7": (28, 7, 2824.0 / 48.0 * 196.0),
}


def _assert_same_arrays(a: Network | Flows, b: Network | Flows) -> None:
    for field in dataclasses.fields(a):
        if field.name == "source":
            continue
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, field.name
            np.testing.assert_array_equal(x, y, err_msg=field.name)
        else:
            assert x == y, field.name


def test_builtin_names() -> None:
    assert set(registry.BUILTIN_SCENARIOS) == {
        base + suffix for base in BASES for suffix in ("", "_surge", "_24h")
    }


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(name, marks=pytest.mark.slow) if name == "grid_28x7_24h" else name
        for name in registry.BUILTIN_SCENARIOS
    ],
)
def test_every_builtin_resolves(name: str) -> None:
    scenario = registry.get_scenario(name)
    base = name.removesuffix("_surge").removesuffix("_24h")
    rows, cols, _ = BASES[base]
    assert isinstance(scenario, Scenario)
    assert scenario.name == name
    assert scenario.network.signalized.size == rows * cols
    assert scenario.network.n_intersections == rows * cols + 2 * (rows + cols)
    assert scenario.flows.n_flows > 0
    assert scenario.meta["grid"]["rows"] == rows
    assert scenario.meta["grid"]["cols"] == cols
    assert scenario.meta["demand"]["seed"] == 0
    assert scenario.meta["vehicles"] == scenario.flows.n_flows
    duration = 86400.0 if name.endswith("_24h") else 3600.0
    assert scenario.meta["demand"]["duration"] == duration
    assert scenario.flows.start_time.max() < duration
    # Every route leaves the network at a virtual intersection.
    network, flows = scenario.network, scenario.flows
    last = flows.route_roads[flows.route_offsets[1:] - 1]
    assert np.all(network.intersection_virtual[network.road_end[last]])


@pytest.mark.parametrize("base", sorted(BASES))
def test_builtin_demand_is_calibrated(base: str) -> None:
    _, _, per_hour = BASES[base]
    scenario = registry.get_scenario(base)
    assert abs(scenario.flows.n_flows - per_hour) < 4.0 * math.sqrt(per_hour)
    assert scenario.meta["demand"]["vehicles_per_hour"] == pytest.approx(per_hour)


def test_grid_3x4_routes_are_as_long_as_jinan_routes() -> None:
    lengths = np.diff(registry.get_scenario("grid_3x4").flows.route_offsets)
    assert 4.0 < lengths.mean() < 4.9  # Jinan 1: 4.37
    assert lengths.min() >= 2


def test_surge_variant_has_four_times_the_rate_in_its_window() -> None:
    t = registry.get_scenario("grid_3x4_surge").flows.start_time
    inside = int(np.sum((t >= 1200) & (t < 1500)))
    outside = int(np.sum((t < 1200) | (t >= 1500)))
    ratio = (inside / 300.0) / (outside / 3300.0)
    assert abs(ratio - 4.0) < 4.0 * 4.0 * math.sqrt(1.0 / inside + 1.0 / outside)
    expected_outside = 6295.0 * 3300.0 / 3600.0
    assert abs(outside - expected_outside) < 4.0 * math.sqrt(expected_outside)


def test_24h_variant_peaks_at_the_base_rate() -> None:
    t = registry.get_scenario("grid_4x4_24h").flows.start_time
    profile = synthetic.diurnal_profile()
    # The hour around the morning peak carries the base rate times the profile's mean there.
    window = (t >= 7.5 * 3600) & (t < 8.5 * 3600)
    expected = 2983.0 * float(profile(np.arange(7.5 * 3600, 8.5 * 3600) + 0.5).mean())
    assert abs(int(window.sum()) - expected) < 4.0 * math.sqrt(expected)
    night = (t >= 1 * 3600) & (t < 2 * 3600)
    assert night.sum() < 0.2 * window.sum()


def test_builtins_are_deterministic_and_cached() -> None:
    a = registry.get_scenario("grid_3x4")
    assert registry.get_scenario("grid_3x4") is a
    assert registry.get_scenario("grid_3x4", seed=0) is a
    assert registry.builtin_demand("grid_3x4") == registry.builtin_demand("grid_3x4")
    other = registry.get_scenario("grid_3x4", seed=1)
    assert other.meta["demand"]["seed"] == 1
    assert other.network is a.network
    assert not (
        np.array_equal(other.flows.start_time, a.flows.start_time)
        and np.array_equal(other.flows.route_roads, a.flows.route_roads)
    )


def test_builtin_roadnet_is_a_copy() -> None:
    roadnet = registry.builtin_roadnet("grid_3x4_surge")
    roadnet["roads"].clear()
    assert len(registry.builtin_roadnet("grid_3x4")["roads"]) == 62


def test_unknown_name_lists_every_valid_name() -> None:
    with pytest.raises(C2TError) as info:
        registry.get_scenario("grid_9x9")
    message = str(info.value)
    for name in (*registry.BUILTIN_SCENARIOS, *datasets.DATASETS):
        assert name in message


@pytest.mark.parametrize(
    ("spec", "seed"),
    [
        (42, None),
        (("only_one.json",), None),
        ("grid_3x4", -1),
        ("grid_3x4", 1.5),
        ("jinan_1", 3),
    ],
)
def test_bad_specs_and_seeds_raise(spec: object, seed: object) -> None:
    with pytest.raises(ConfigError):
        registry.get_scenario(spec, seed=seed)


def test_a_scenario_is_returned_as_is() -> None:
    scenario = registry.get_scenario("grid_4x4")
    assert registry.get_scenario(scenario) is scenario


def test_write_scenario_round_trip(tmp_path) -> None:
    roadnet_path, flow_path = registry.write_scenario("grid_3x4_surge", tmp_path)
    assert roadnet_path.parent == tmp_path
    loaded = load_scenario(roadnet_path, flow_path)
    built = registry.get_scenario("grid_3x4_surge")
    assert loaded.name == "grid_3x4_surge"
    _assert_same_arrays(loaded.network, built.network)
    _assert_same_arrays(loaded.flows, built.flows)
    # The same files through the resolver.
    pair = registry.get_scenario((str(roadnet_path), flow_path))
    _assert_same_arrays(pair.flows, built.flows)


def test_write_scenario_rejects_other_names(tmp_path) -> None:
    with pytest.raises(ConfigError):
        registry.write_scenario("jinan_1", tmp_path)


def test_list_scenarios_names_everything() -> None:
    listing = registry.list_scenarios()
    assert set(listing) == {
        *registry.BUILTIN_SCENARIOS,
        *datasets.DATASETS,
        *registry.DATASET_VARIANTS,
        *datasets.UNAVAILABLE_DATASETS,
    }
    assert all(isinstance(line, str) and line and "\n" not in line for line in listing.values())


def test_list_scenarios_says_when_datasets_are_missing(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("C2T_DATA_DIR", str(tmp_path))
    listing = registry.list_scenarios()
    for name in (*datasets.DATASETS, *registry.DATASET_VARIANTS):
        assert "not found" in listing[name]


def test_missing_dataset_raises_dataset_not_found(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("C2T_DATA_DIR", str(tmp_path))
    with pytest.raises(DatasetNotFoundError):
        registry.get_scenario("jinan_1")
    with pytest.raises(DatasetNotFoundError, match="grid_28x7"):
        registry.get_scenario("newyork_28x7")


@pytest.mark.data
def test_dataset_names_resolve(data_dir) -> None:
    listing = registry.list_scenarios()
    for name in datasets.DATASETS:
        scenario = registry.get_scenario(name)
        assert scenario.name == name
        assert scenario.flows.n_flows > 0
        assert "(available)" in listing[name]
    assert registry.get_scenario("jinan_1").flows.n_flows == 6295


@pytest.mark.data
def test_grid_3x4_network_is_the_jinan_network(data_dir) -> None:
    ours = registry.get_scenario("grid_3x4").network
    real = registry.get_scenario("jinan_1").network
    assert ours.road_ids == real.road_ids
    assert ours.intersection_ids == real.intersection_ids
    np.testing.assert_array_equal(ours.roadlink_type, real.roadlink_type)
    np.testing.assert_array_equal(ours.roadlink_start_road, real.roadlink_start_road)
    np.testing.assert_array_equal(ours.roadlink_end_road, real.roadlink_end_road)
    np.testing.assert_allclose(ours.lane_length, real.lane_length)
    np.testing.assert_allclose(ours.lanelink_length, real.lanelink_length)
