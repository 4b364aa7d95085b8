"""CityFlow's replay format: our logs against the ones CityFlow writes with saveReplay."""

from __future__ import annotations

import ctypes
import json
import re

import pytest

from c2t_env.controllers import make_controller
from c2t_env.oracle import scenario_files
from c2t_env.replay.cityflow import double2string, export_cityflow, std_sort
from c2t_env.replay.record import record_episode
from c2t_env.vector import VectorTrafficEnv

STEPS = 15  # vehicles have not reached a junction yet: positions do not depend on the signals
_VEHICLE = re.compile(r"^(\S+) (\S+) (\S+) (flow_\d+_\d+) (-?\d) (\S+) (\S+)$")


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (300.0, "300.0"),
        (-364.4445, "-364.4445"),
        (0.0, "0.0"),
        (1.5707963267948966, "1.5707963267948966"),
        (1e-5, "0.00001"),
        (1.25e-7, "1.25e-7"),
        (3e22, "3e22"),
    ],
)
def test_double2string_writes_what_cityflow_writes(value, text):
    assert double2string(value) == text


def test_std_sort_keeps_libstdcxx_order_of_equal_keys():
    # 20 items > 16: introsort's partition moves equal keys; the result is still sorted
    items = [(k % 3, k) for k in range(20)]
    std_sort(items, lambda a, b: a[0] < b[0])
    assert [a for a, _ in items] == sorted(a for a, _ in items)
    assert sorted(items) == sorted((k % 3, k) for k in range(20))
    small = [(1, "a"), (0, "b"), (1, "c"), (0, "d")]  # below 16: insertion sort, stable
    std_sort(small, lambda a, b: a[0] < b[0])
    assert small == [(0, "b"), (0, "d"), (1, "a"), (1, "c")]


def _cityflow_logs(cityflow, engine, work):
    roadnet, flow = scenario_files(engine, work)
    config = {
        "interval": 1.0,
        "seed": 0,
        "dir": f"{work}/",
        "roadnetFile": roadnet.name if roadnet.parent == work else str(roadnet),
        "flowFile": flow.name if flow.parent == work else str(flow),
        "rlTrafficLight": False,
        "laneChange": False,
        "saveReplay": True,
        "roadnetLogFile": "cf_roadnet.json",
        "replayLogFile": "cf_replay.txt",
    }
    (work / "config.json").write_text(json.dumps(config))
    eng = cityflow.Engine(str(work / "config.json"), thread_num=1)
    # never destroyed: CityFlow's destructor may deadlock (see c2t_env.oracle)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(eng))
    for _ in range(STEPS):
        eng.next_step()
    return (work / "cf_roadnet.json").read_text(), (work / "cf_replay.txt").read_text()


def _parse(line: str):
    cars, roads = line.split(";")
    assert cars == "" or cars.endswith(",")
    vehicles = {}
    for item in filter(None, cars.split(",")):
        m = _VEHICLE.match(item)
        assert m, item
        vehicles[m.group(4)] = tuple(float(m.group(k)) for k in (1, 2, 3, 6, 7))
    assert roads.endswith(",")
    lanes = [part.split(" ") for part in roads[:-1].split(",")]
    for road in lanes:
        assert all(letter in ("g", "r", "i") for letter in road[1:]), road
    return vehicles, lanes


def test_logs_read_like_cityflows(cityflow, tmp_path):
    vec = VectorTrafficEnv("grid_3x4", 1, horizon=float(STEPS))
    replay = tmp_path / "run.c2treplay"
    record_episode(vec, replay, controller=make_controller("fixedtime"))
    roadnet_log, replay_log = export_cityflow(replay, tmp_path / "ours")
    cf_roadnet, cf_replay = _cityflow_logs(cityflow, vec.engines[0], tmp_path)
    # the roadnet log: the same bytes (keys, their order, numbers, the junction outlines)
    assert roadnet_log.read_text() == cf_roadnet
    ours = replay_log.read_text().split("\n")
    theirs = cf_replay.split("\n")
    assert ours[-1] == theirs[-1] == "" and len(ours) == len(theirs) == STEPS + 1
    seen = 0
    for mine, cf in zip(ours[:-1], theirs[:-1], strict=True):
        ours_v, ours_roads = _parse(mine)
        cf_v, cf_roads = _parse(cf)
        # the same roads with as many lanes, in the same order
        assert [(r[0], len(r)) for r in ours_roads] == [(r[0], len(r)) for r in cf_roads]
        # the same vehicles at the same places (1 cm steps in the replay), headings, sizes
        assert ours_v.keys() == cf_v.keys()
        seen += len(cf_v)
        for vid, (x, y, h, length, width) in cf_v.items():
            ox, oy, oh, ol, ow = ours_v[vid]
            assert (ox, oy) == pytest.approx((x, y), abs=0.006)
            assert (oh, ol, ow) == (h, length, width)
    assert seen > 100
