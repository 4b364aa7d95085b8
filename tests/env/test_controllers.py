"""Controllers and the decision loop: FixedTime's cycle and timing, MaxPressure's choice on a
hand-built queue, Random's seeding, and the name registry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reference_sim import grid_scenario, ring_vehicles, scenario_from, vehicle

from c2t_env.controllers import (
    CONTROLLERS,
    FixedTimeController,
    MaxPressureController,
    RandomController,
    make_controller,
    run_controller,
)
from c2t_env.core.state import MODE_GREEN, MODE_YELLOW
from c2t_env.engine import Engine, SignalTiming
from c2t_env.errors import ConfigError
from c2t_env.scenarios.loader import load_scenario
from c2t_env.scenarios.synthetic import grid_roadnet

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def tiny():
    return load_scenario(DATA / "tiny_roadnet.json", DATA / "tiny_flow.json")


def _decisions(engine: Engine, controller, seconds: float) -> list[tuple[float, list, list]]:
    """(time, signals that decided, their target phases) at every decision point."""
    seen = []

    def record(engine, due=None):
        due = np.ones(engine.n_signals, bool) if due is None else due
        seen.append((engine.time, np.flatnonzero(due).tolist(), engine.target_phases.tolist()))

    run_controller(engine, controller, seconds, on_decision=record)
    return seen


# ----------------------------------------------------------------------------- FixedTime
@pytest.mark.parametrize(
    ("timing", "times"),
    [
        (SignalTiming(30, 3, 2), [0, 30, 65, 100, 135, 170, 205]),  # green + yellow + all-red
        (SignalTiming(30, 0, 0), [0, 30, 60, 90, 120, 150, 180]),
        (SignalTiming(20, 5, 0), [0, 20, 45, 70, 95, 120, 145]),
    ],
)
def test_fixedtime_cycles_the_phases_in_order(tiny, timing, times):
    engine = Engine(tiny, timing=timing)
    seen = _decisions(engine, FixedTimeController(), times[-1] + 1)
    assert [t for t, _, _ in seen] == times
    assert [phases for _, _, phases in seen] == [[0], [1], [2], [3], [0], [1], [2]]


def test_fixedtime_phases_turn_green_after_the_change_interval(tiny):
    engine = Engine(tiny, timing=SignalTiming(30, 3, 2))
    controller = FixedTimeController()
    run_controller(engine, controller, 31)  # decided at 0 (phase 0) and at 30 (phase 1)
    assert engine.signal_modes[0] == MODE_YELLOW and engine.current_phases[0] == 0
    engine.step(4)  # t = 35: 3 s yellow and 2 s all-red are over
    assert engine.signal_modes[0] == MODE_GREEN and engine.current_phases[0] == 1
    assert engine.phase_elapsed[0] == 0.0


def test_fixedtime_signals_decide_together():
    engine = Engine(grid_scenario(2, 2, rate=300, duration=200), timing=SignalTiming(30, 3, 2))
    seen = _decisions(engine, FixedTimeController(), 140)
    assert [t for t, _, _ in seen] == [0, 30, 65, 100, 135]
    assert all(due == [0, 1, 2, 3] for _, due, _ in seen)
    assert [phases for _, _, phases in seen][-1] == [0, 0, 0, 0]
    assert engine.decisions.tolist() == [5, 5, 5, 5]
    assert engine.switches.tolist() == [4, 4, 4, 4]  # every decision after t=0 is a change
    assert engine.oscillation_index() == pytest.approx(16 / 20)


# ----------------------------------------------------------------------------- MaxPressure
def _one_approach_scenario():
    """One signal; demand only from the south, straight on to the north."""
    flow = {
        "vehicle": vehicle(),
        "route": ["road_1_0_1", "road_1_1_1"],
        "interval": 3.0,
        "startTime": 0,
        "endTime": 120,
    }
    return scenario_from(grid_roadnet(1, 1, block_ew=300, block_ns=300), [flow], "south")


def test_maxpressure_serves_the_only_queue():
    engine = Engine(_one_approach_scenario(), timing=SignalTiming(30, 3, 2))
    controller = MaxPressureController()
    controller.reset(engine)
    engine.set_phases([0])  # WT+ET: red for the south approach
    engine.step(60)
    net = engine.network
    south = net.road_ids.index("road_1_0_1")
    straight_lane = int(net.road_lane_offsets[south]) + 1
    queued = int(engine.lane_vehicle_counts()[straight_lane])
    assert queued >= 10 and engine.lane_vehicle_counts().sum() == queued
    # phases 1-4 are WT+ET, NT+ST, WL+EL, NL+SL: only NT+ST serves the queue, which has no
    # vehicles downstream yet, so its pressure is the queue itself
    assert controller.phase_pressures(engine).tolist() == [0.0, float(queued), 0.0, 0.0]
    assert controller.act(engine, np.ones(1, bool)).tolist() == [1]


def _phase_pressure_by_hand(engine: Engine, phase: int) -> float:
    """Sum over the phase's road links of (mean vehicles on their distinct start lanes - mean
    vehicles on their distinct end lanes), from the lanes' vehicle lists."""
    net = engine.network
    counts = [len(ring_vehicles(engine, lane)) for lane in range(net.n_lanes)]
    p = engine.signal_green_phases[phase]
    total = 0.0
    lo, hi = net.phase_roadlink_offsets[p : p + 2]
    for rl in net.phase_roadlinks[lo:hi]:
        links = np.flatnonzero(net.lanelink_roadlink == rl)
        starts = set(net.lanelink_start_lane[links].tolist())
        ends = set(net.lanelink_end_lane[links].tolist())
        total += np.mean([counts[a] for a in starts]) - np.mean([counts[b] for b in ends])
    return total


def test_maxpressure_pressure_subtracts_the_outgoing_lanes():
    engine = Engine(_one_approach_scenario(), timing=SignalTiming(30, 3, 2))
    controller = MaxPressureController()
    controller.reset(engine)
    engine.set_phases([1])  # NT+ST green: vehicles pass and fill the exit road
    engine.step(60)
    net = engine.network
    north = net.road_ids.index("road_1_1_1")
    assert engine.lane_vehicle_counts()[net.road_lane_offsets[north] :][:3].sum() > 0
    pressures = controller.phase_pressures(engine)
    for phase in range(4):
        assert pressures[phase] == pytest.approx(_phase_pressure_by_hand(engine, phase))
    # the exit road's vehicles count against NT+ST (and against the east's right turn into it)
    assert pressures[1] < engine.lane_vehicle_counts().max()


@pytest.mark.parametrize("current", [0, 1, 2, 3])
def test_maxpressure_keeps_the_current_phase_on_ties(current):
    engine = Engine(_one_approach_scenario(), timing=SignalTiming(30, 3, 2))
    controller = MaxPressureController()
    controller.reset(engine)
    engine.set_phases([current])  # an empty network: every phase has pressure 0
    assert controller.act(engine, np.ones(1, bool)).tolist() == [current]


def test_maxpressure_ties_compare_with_the_phase_being_switched_to():
    empty = scenario_from(grid_roadnet(1, 1), [], "empty")
    engine = Engine(empty, timing=SignalTiming(30, 3, 2))
    controller = MaxPressureController()
    controller.reset(engine)
    engine.set_phases([0])
    engine.step(5)
    engine.set_phases([2])  # still yellow towards phase 2 at the next decision
    assert controller.act(engine, np.ones(1, bool)).tolist() == [2]


# ----------------------------------------------------------------------------- Random
def _draws(controller, engine, n=20):
    controller.reset(engine)
    return [controller.act(engine, np.ones(engine.n_signals, bool)).tolist() for _ in range(n)]


def test_random_is_seeded():
    engine = Engine(grid_scenario(2, 2, rate=100, duration=60), phase_set="8", horizon=60)
    a = _draws(RandomController(seed=3), engine)
    assert a == _draws(RandomController(seed=3), engine)
    assert a != _draws(RandomController(seed=4), engine)
    again = RandomController(seed=3)
    _draws(again, engine, 5)
    assert _draws(again, engine) == a  # reset restarts the sequence
    values = np.array(a)
    assert values.min() >= 0 and values.max() <= 7
    assert len(np.unique(values)) == 8  # all 8 phases come up in 80 draws


def test_random_runs_reproduce(tiny):
    runs = []
    for _ in range(2):
        engine = Engine(tiny, timing=SignalTiming(20, 3, 2))
        runs.append(_decisions(engine, make_controller("random", seed=11), 600))
    assert runs[0] == runs[1]
    assert len({tuple(p) for _, _, p in runs[0]}) > 1


# ----------------------------------------------------------------------------- registry, loop
def test_make_controller_by_name():
    assert isinstance(make_controller("MaxPressure"), MaxPressureController)
    assert isinstance(make_controller("fixedtime"), FixedTimeController)
    assert make_controller("random", seed=5).seed == 5
    with pytest.raises(ConfigError, match="random, fixedtime, maxpressure") as info:
        make_controller("sotl")
    assert "sotl" in str(info.value)
    assert set(CONTROLLERS) == {"random", "fixedtime", "maxpressure"}


def test_run_controller_checks_seconds_and_continues(tiny):
    engine = Engine(tiny)
    with pytest.raises(ConfigError, match="seconds"):
        run_controller(engine, FixedTimeController(), -1)
    run_controller(engine, FixedTimeController(), 45)
    assert engine.time == 45
    run_controller(engine, FixedTimeController(), 15)  # a new loop decides at once
    assert engine.time == 60 and engine.decisions.tolist() == [3]
