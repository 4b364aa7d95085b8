"""Recording an episode: what the file holds is the engine's episode, unchanged by recording."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import SECONDS

from c2t_env.controllers import make_controller
from c2t_env.replay.cli import record_controller
from c2t_env.replay.format import ReplayError, ReplayReader
from c2t_env.replay.geometry import DrivableGeometry
from c2t_env.replay.record import record_episode
from c2t_env.scenarios.loader import _direction_by_distance, _point_by_distance
from c2t_env.vector import VectorTrafficEnv


def test_the_replay_holds_every_step_and_decision(grid_replay):
    r = ReplayReader(grid_replay)
    assert r.complete and r.n_steps == SECONDS + 1 and r.first_step == 0
    assert [c[3] for c in r.chunks] == [60, 60, 1]
    assert r.header["run"]["controller"] == "maxpressure"
    records = r.records()
    assert len(records) > 12 and all(0 <= x["signal"] < 12 for x in records)
    assert all(x["caption"].startswith("phase ") for x in records)
    assert [x["step"] for x in records] == sorted(x["step"] for x in records)
    # harsh-brake onsets found step by step are those the engine counted
    s = r.summary
    assert s["events_found"] == s["events_counted"] and s["events_found"]["harsh"] > 0
    stored = sum(int(c.arrays["harsh_count"].sum()) for c in r.iter_chunks())
    assert stored == s["events_found"]["harsh"]
    # a few bytes per vehicle-step
    vehicle_steps = sum(int(c.arrays["n_vehicles"].sum()) for c in r.iter_chunks())
    assert grid_replay.stat().st_size / vehicle_steps < 8.0


def test_recording_changes_nothing_and_ends_at_the_engine_state(tmp_path):
    plain = VectorTrafficEnv("grid_3x4", 1, horizon=SECONDS)
    expected = plain.run_controllers([make_controller("maxpressure")])[0]
    vec = VectorTrafficEnv("grid_3x4", 1, horizon=SECONDS)
    result = record_episode(
        vec, tmp_path / "r.c2treplay", controller=make_controller("maxpressure")
    )
    assert result.metrics["att"] == pytest.approx(expected["att"], abs=0)
    assert result.metrics["harsh_brakes"] == expected["harsh_brakes"]
    r = ReplayReader(result.path)
    last = r.chunk(len(r.chunks) - 1).step(0)
    engine = vec.engines[0]
    veh, drv = engine.running_vehicles()
    order = np.argsort(veh)
    assert np.array_equal(last["vehicle"], veh[order])
    assert np.array_equal(last["drivable"], drv[order])
    dis = engine.state.veh_dis[last["vehicle"]]
    assert np.abs(last["dis_cm"] / 100.0 - dis).max() <= 0.005
    assert np.array_equal(last["phase"], engine.state.signal_phase)


def test_red_light_entries_match_the_engines_count(tmp_path):
    # no yellow: switching to red in front of moving vehicles makes some run it
    result = record_controller(
        "grid_3x4",
        "random",
        tmp_path / "red.c2treplay",
        seconds=300.0,
        env_options={"yellow": 0.0, "all_red": 0.0, "delta_time": 10.0},
    )
    s = ReplayReader(result.path).summary
    assert s["events_found"]["red"] == s["events_counted"]["red"] > 0


def test_positions_match_the_slow_polyline_walk(grid_replay):
    r = ReplayReader(grid_replay)
    net = r.header["network"]
    pts = np.asarray(net["drivable_points"])
    off = net["drivable_point_offsets"]
    polys = [pts[a:b] for a, b in itertools.pairwise(off)]
    geometry = DrivableGeometry.from_polylines(polys, net["n_lanes"])
    # the lanes as drawn are as long as the engine measures them
    lengths = geometry.length()[: net["n_lanes"]]
    assert np.allclose(lengths, net["lane_length"], atol=2e-3)
    step = r.chunk(1).step(30)
    dis = step["dis_cm"] / 100.0
    xy, heading = geometry.locate(step["drivable"], dis)
    assert len(xy) > 50 and (step["drivable"] >= net["n_lanes"]).any()  # some in junctions
    for k in range(len(xy)):
        poly = [tuple(p) for p in polys[step["drivable"][k]]]
        px, py = _point_by_distance(poly, float(dis[k]))
        dx, dy = _direction_by_distance(poly, float(dis[k]))
        assert xy[k] == pytest.approx((px, py), abs=1e-9)
        assert heading[k] == pytest.approx(np.arctan2(dy, dx), abs=1e-9)


def test_bad_requests_are_refused(tmp_path):
    vec = VectorTrafficEnv("grid_3x4", 2, horizon=10.0)
    with pytest.raises(ReplayError, match="one env copy"):
        record_episode(vec, tmp_path / "a.c2treplay", controller=make_controller("fixedtime"))
    one = VectorTrafficEnv("grid_3x4", 1, horizon=10.0)
    with pytest.raises(ReplayError, match=r"must end in \.c2treplay"):
        record_episode(one, tmp_path / "a.json", controller=make_controller("fixedtime"))
    with pytest.raises(ReplayError, match="either act="):
        record_episode(one, tmp_path / "a.c2treplay")
