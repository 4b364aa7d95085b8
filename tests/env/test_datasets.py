"""Tests of the named datasets: where they are looked for, the errors when they are absent, and
(with the real data) that each loads with the counts of the data README."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from c2t_env.errors import C2TError, DatasetNotFoundError
from c2t_env.scenarios.datasets import (
    DATA_DIR_ENV,
    DATASETS,
    UNAVAILABLE_DATASETS,
    data_dir,
    dataset_files,
    load_dataset,
)

NAMES = ("jinan_1", "jinan_2", "jinan_3", "hangzhou_1", "hangzhou_2", "newyork_16x3")

# (intersections, signalised, roads, lanes, vehicles), from the data README.
COUNTS = {
    "jinan_1": (26, 12, 62, 186, 6295),
    "jinan_2": (26, 12, 62, 186, 4365),
    "jinan_3": (26, 12, 62, 186, 5494),
    "hangzhou_1": (32, 16, 80, 240, 2983),
    "hangzhou_2": (32, 16, 80, 240, 6984),
    "newyork_16x3": (86, 48, 230, 690, 2824),
}


def test_dataset_table() -> None:
    assert tuple(DATASETS) == NAMES
    for dataset in DATASETS.values():
        assert "\n" not in dataset.description and dataset.description
        assert not Path(dataset.roadnet).is_absolute() and dataset.roadnet.endswith(".json")
        assert dataset.files == (dataset.roadnet, dataset.flow)
    assert "newyork_28x7" in UNAVAILABLE_DATASETS


def test_data_dir_reads_the_env_var(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(DATA_DIR_ENV, raising=False)
    assert data_dir() is None
    monkeypatch.setenv(DATA_DIR_ENV, "")
    assert data_dir() is None
    monkeypatch.setenv(DATA_DIR_ENV, str(tmp_path))
    assert data_dir() == tmp_path


def test_unset_env_var_names_it_and_the_files(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(DATA_DIR_ENV, raising=False)
    with pytest.raises(DatasetNotFoundError) as info:
        dataset_files("jinan_1")
    message = str(info.value)
    assert DATA_DIR_ENV in message
    assert "jinan_3x4/roadnet_3_4.json" in message and "anon_3_4_jinan_real.json" in message
    assert "usail-hkust/LLMTSCS" in message and "data/Jinan/3_4" in message
    with pytest.raises(DatasetNotFoundError):
        load_dataset("hangzhou_2")


def test_env_var_not_a_folder(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(DATA_DIR_ENV, str(tmp_path / "absent"))
    with pytest.raises(DatasetNotFoundError) as info:
        dataset_files("hangzhou_1")
    message = str(info.value)
    assert "is not a folder" in message and DATA_DIR_ENV in message
    assert "roadnet_4_4.json" in message and "data/Hangzhou/4_4" in message


def test_missing_flow_file_is_named(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    (tmp_path / "newyork_16x3").mkdir()
    (tmp_path / "newyork_16x3" / "roadnet_16_3.json").write_text("{}")
    monkeypatch.setenv(DATA_DIR_ENV, str(tmp_path))
    with pytest.raises(DatasetNotFoundError) as info:
        dataset_files("newyork_16x3")
    message = str(info.value)
    assert str(tmp_path / "newyork_16x3" / "anon_16_3_newyork_real.json") in message
    assert "wingsweihua/colight" in message and "data/NewYork/16_3" in message


def test_missing_roadnet_file_is_named(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(DATA_DIR_ENV, str(tmp_path))
    with pytest.raises(DatasetNotFoundError) as info:
        dataset_files("jinan_2")
    assert str(tmp_path / "jinan_3x4" / "roadnet_3_4.json") in str(info.value)


def test_unknown_name_lists_valid_names() -> None:
    with pytest.raises(C2TError) as info:
        dataset_files("jinan_9")
    assert not isinstance(info.value, DatasetNotFoundError)
    message = str(info.value)
    assert "jinan_9" in message
    for name in NAMES:
        assert name in message


@pytest.mark.parametrize("env", ["unset", "data"])
def test_newyork_28x7_points_to_grid_28x7(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, env: str
) -> None:
    if env == "unset":
        monkeypatch.delenv(DATA_DIR_ENV, raising=False)
    else:
        monkeypatch.setenv(DATA_DIR_ENV, str(tmp_path))
    with pytest.raises(DatasetNotFoundError) as info:
        load_dataset("newyork_28x7")
    message = str(info.value)
    assert "grid_28x7" in message and "196" in message and "4 MiB" in message
    for file in UNAVAILABLE_DATASETS["newyork_28x7"]:
        assert file in message


def test_load_dataset_from_a_copied_folder(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # The fixture files put where jinan_1 is looked for: load_dataset names and describes it.
    data = Path(__file__).parent / "data"
    (tmp_path / "jinan_3x4").mkdir()
    shutil.copy(data / "tiny_roadnet.json", tmp_path / "jinan_3x4" / "roadnet_3_4.json")
    shutil.copy(data / "tiny_flow.json", tmp_path / "jinan_3x4" / "anon_3_4_jinan_real.json")
    monkeypatch.setenv(DATA_DIR_ENV, str(tmp_path))
    scenario = load_dataset("jinan_1")
    assert scenario.name == "jinan_1"
    assert scenario.meta["description"] == DATASETS["jinan_1"].description
    assert scenario.meta["dataset"] == "jinan_1"
    assert scenario.roadnet_file == str(tmp_path / "jinan_3x4" / "roadnet_3_4.json")
    assert scenario.flows.n_flows == 6


@pytest.mark.data
@pytest.mark.parametrize("name", NAMES)
def test_real_dataset_counts(data_dir: Path, monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    monkeypatch.setenv(DATA_DIR_ENV, str(data_dir))
    roadnet, flow = dataset_files(name)
    assert roadnet.is_file() and flow.is_file()
    scenario = load_dataset(name)
    net = scenario.network
    n_inter, n_signals, n_roads, n_lanes, n_vehicles = COUNTS[name]
    assert net.n_intersections == n_inter
    assert len(net.signalized) == n_signals
    assert int((~net.intersection_virtual).sum()) == n_signals
    assert (net.n_roads, net.n_lanes) == (n_roads, n_lanes)
    assert net.n_roadlinks == 12 * n_signals and net.n_lanelinks == 36 * n_signals
    assert np.all(np.diff(net.intersection_phase_offsets)[net.signalized] == 9)
    # Every entry emits exactly one vehicle (startTime == endTime, interval 1).
    assert scenario.flows.n_flows == n_vehicles
    assert np.array_equal(scenario.flows.start_time, scenario.flows.end_time)
    assert scenario.name == name and scenario.meta["description"]
