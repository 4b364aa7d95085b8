"""The numba core against its pure-Python twins (``reference_sim.py``), and its invariants.

* Scalar rules (CityFlow's no-collision, car-following and stop-before speeds, the flow emission
  rule) against plain re-implementations on hypothesis-generated inputs.
* The whole step against :class:`reference_sim.ReferenceSim`, step by step, to 1e-9, on a
  corridor, the tiny fixture under FixedTime and small synthetic grids.
* Invariants on random small grids, checked after every step: vehicles are conserved, gaps on a
  drivable are never negative, speeds and positions stay in range, nothing hangs in gridlock.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import reference_sim as ref
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference_sim import (
    corridor_scenario,
    differences,
    grid_scenario,
    ring_vehicles,
    twin_for,
)

from c2t_env.controllers import make_controller, run_controller
from c2t_env.core import kernels, rules
from c2t_env.core.state import (
    C_FOLLOW_OVERLAPS,
    C_MERGE_OVERLAPS,
    FINISHED,
    PENDING,
    RUNNING,
    WAITING,
)
from c2t_env.engine import Engine, SignalTiming
from c2t_env.scenarios.loader import load_scenario
from c2t_env.scenarios.network import V_LENGTH, V_MAX_SPEED

DATA = Path(__file__).parent / "data"

# ----------------------------------------------------------------------------- scalar rules
speeds = st.floats(0.0, 25.0)
decels = st.floats(0.5, 9.0)
gaps = st.floats(-5.0, 300.0)
dts = st.sampled_from([1.0, 0.5, 0.1])
# no deadline: the first call of a kernel loads (or compiles) it
scalar = settings(deadline=None, max_examples=300)


def _same(a: float, b: float) -> bool:
    return a == b or math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)


@scalar
@given(speeds, decels, speeds, decels, gaps, dts, st.floats(0.0, 5.0))
def test_no_collision_speed_is_cityflows(v_lead, dec_lead, v_follow, dec_follow, gap, dt, target):
    got = rules.no_collision_speed(v_lead, dec_lead, v_follow, dec_follow, gap, dt, target)
    want = ref.no_collision_speed(v_lead, dec_lead, v_follow, dec_follow, gap, dt, target)
    assert _same(got, want)


@scalar
@given(
    speed=speeds,
    max_neg=decels,
    usual_neg=decels,
    min_gap=st.floats(0.0, 5.0),
    headway=st.floats(0.5, 3.0),
    lead_speed=speeds,
    lead_max_neg=decels,
    lead_usual_neg=decels,
    gap=gaps,
    dt=dts,
)
def test_car_follow_speed_is_cityflows(
    speed, max_neg, usual_neg, min_gap, headway, lead_speed, lead_max_neg, lead_usual_neg, gap, dt
):
    args = (speed, max_neg, usual_neg, min_gap, headway, lead_speed, lead_max_neg, lead_usual_neg)
    got = rules.car_follow_speed(*args, gap, dt)
    assert _same(got, ref.car_follow_speed(*args, gap, dt))


def test_car_follow_speed_cases_by_hand():
    # 20 m behind a leader at the same 10 m/s: the headway term binds, (g + v dt/2) / (h + dt/2)
    # (the no-collision terms allow 12.5 and 50.5 m/s)
    assert rules.car_follow_speed(10.0, 4.5, 4.5, 2.5, 2.0, 10.0, 4.5, 4.5, 20.0, 1.0) == (
        pytest.approx((20.0 + 10.0 - 5.0) / 2.5)
    )
    # touching a standing leader at speed: no speed avoids the collision
    assert rules.no_collision_speed(0.0, 4.5, 15.0, 4.5, 0.0, 1.0, 0.0) == -100.0


@scalar
@given(
    speed=st.floats(1e-6, 25.0),
    usual_pos=st.floats(0.5, 4.0),
    usual_neg=decels,
    max_neg=decels,
    distance=st.one_of(st.just(0.0), st.floats(0.0, 150.0)),
    dt=dts,
)
def test_stop_before_speed_is_cityflows(speed, usual_pos, usual_neg, max_neg, distance, dt):
    got = rules.stop_before_speed(speed, usual_pos, usual_neg, max_neg, distance, dt)
    want = ref.stop_before_speed(speed, usual_pos, usual_neg, distance, dt)
    if want == -math.inf:
        # CityFlow divides by zero at the line; the kernel returns a finite value that the
        # decision's floor (speed - maxNegAcc * dt) lifts to the same result
        floor = speed - max_neg * dt
        assert got < floor
        assert max(got, floor) == max(want, floor)
    else:
        assert _same(got, want)


def test_stop_before_speed_by_hand():
    # far away: accelerate at usualPosAcc
    assert rules.stop_before_speed(5.0, 2.0, 4.5, 4.5, 100.0, 1.0) == 7.0
    # 2 * 10.5 / 10 = 2.1 steps to go: lose 1 / int(2.1) of the speed
    assert rules.stop_before_speed(10.0, 2.0, 4.5, 4.5, 10.5, 1.0) == pytest.approx(5.0)
    # exactly 2 steps, but CityFlow's eps in (v + eps) makes it 1.999...: stop now
    assert rules.stop_before_speed(10.0, 2.0, 4.5, 4.5, 10.0, 1.0) == 0.0
    # half a step to go: v - v / 0.5 = -v (then floored by the caller)
    assert rules.stop_before_speed(10.0, 2.0, 4.5, 4.5, 2.5, 1.0) == pytest.approx(-10.0)


@pytest.mark.parametrize("dt", [1.0, 0.5])
def test_standing_vehicle_creeps_up_to_a_red_line(dt):
    # standing 10 m before the line: (0 + 2 dt) dt / 2 + (2 dt)^2 / 9 < 10, so CityFlow accelerates
    assert rules.stop_before_speed(0.0, 2.0, 4.5, 4.5, 10.0, dt) == pytest.approx(2.0 * dt)


# ----------------------------------------------------------------------------- emission rule
flow_lists = st.lists(
    st.tuples(
        st.sampled_from([0.3, 0.5, 1.0, 1.5, 2.5, 5.0, 7.3, 30.0]),  # interval
        st.one_of(st.integers(0, 40).map(float), st.floats(0.0, 40.0)),  # start
        st.one_of(st.just(-1.0), st.floats(0.0, 80.0)),  # end offset from start, or -1
    ),
    min_size=1,
    max_size=6,
)


@scalar
@given(flow_lists, dts, st.integers(1, 400))
def test_emission_steps_replays_cityflows_flow(flows, dt, n_steps):
    interval = np.array([f[0] for f in flows])
    start = np.array([f[1] for f in flows])
    end = np.array([-1.0 if f[2] == -1.0 else f[1] + f[2] for f in flows])
    got_flow, got_step = kernels.emission_steps(interval, start, end, dt, n_steps)
    want = sorted(
        (step, f)
        for f in range(len(flows))
        for step in ref.flow_emissions(interval[f], start[f], end[f], dt, n_steps)
    )
    assert list(zip(got_step.tolist(), got_flow.tolist(), strict=True)) == want


def test_emission_steps_by_hand():
    # interval 2.5 from 5 s at dt 1: CityFlow emits at once, then when the time accumulated
    # after an emission reaches 2.5 s, counted from the step after it: 5, 8, 10, 13, 15
    flows, steps = kernels.emission_steps(
        np.array([2.5]), np.array([5.0]), np.array([-1.0]), 1.0, 16
    )
    assert steps.tolist() == [5, 8, 10, 13, 15]
    # startTime == endTime: one vehicle; two vehicles per step when the interval is below dt
    flows, steps = kernels.emission_steps(
        np.array([1.0, 0.5]), np.array([3.0, 0.0]), np.array([3.0, 1.0]), 1.0, 10
    )
    assert list(zip(steps.tolist(), flows.tolist(), strict=True)) == [
        (0, 1),
        (1, 1),
        (1, 1),
        (3, 0),
    ]


# ----------------------------------------------------------------------------- whole-step twin
def _run_against_twin(engine: Engine, n_steps: int, requests: dict[int, np.ndarray]):
    """Step the engine and its twin together, applying the phase requests at their steps."""
    sim = twin_for(engine)
    assert differences(sim, engine) == []
    for step in range(n_steps):
        if step in requests:
            switched = engine.set_phases(requests[step])
            assert switched.tolist() == sim.set_phases(requests[step]), f"step {step}"
        engine.run_steps(1)
        sim.step()
        diff = differences(sim, engine)
        assert diff == [], f"after step {step}: {diff}"
    return sim


@pytest.mark.parametrize(("dt", "seconds"), [(1.0, 300), (0.1, 150)])
def test_twin_corridor_with_phase_switches(dt, seconds):
    # 10 vehicles on one route; the light turns red at 20 s (3 s yellow, 2 s all-red) and green
    # again at 70 s, so the platoon brakes, queues at the line and discharges
    engine = Engine(
        corridor_scenario(10, 4.0), dt=dt, timing=SignalTiming(30, 3, 2), horizon=seconds
    )
    switches = {round(20 / dt): np.array([1]), round(70 / dt): np.array([0])}
    sim = _run_against_twin(engine, round(seconds / dt), switches)
    # at dt 0.1 CityFlow's accumulated clock passes endTime (36 s) just before the 10th emission
    assert len(sim.vehicles) == (10 if dt == 1.0 else 9)
    assert sim.counters["finished"] == len(sim.vehicles)
    assert all(v.stops >= 1 for v in sim.vehicles[1:]), "the platoon should have queued"
    assert sim.counters["harsh"] > 0 and sim.counters["ttc_samples"] > 0


def test_twin_tiny_fixture_under_fixedtime():
    scenario = load_scenario(DATA / "tiny_roadnet.json", DATA / "tiny_flow.json")
    engine = Engine(scenario, timing=SignalTiming(30, 3, 2), horizon=300)
    requests: dict[int, np.ndarray] = {}
    set_phases = engine.set_phases

    def spy(phases):
        requests[engine.steps] = np.array(phases)
        return set_phases(phases)

    engine.set_phases = spy
    run_controller(engine, make_controller("fixedtime"), 300)
    assert len(requests) >= 8
    # the same requests, one step at a time, in a fresh engine and the twin
    stepped = Engine(scenario, timing=SignalTiming(30, 3, 2), horizon=300)
    sim = _run_against_twin(stepped, 300, requests)
    assert sim.counters["finished"] > 20 and sim.counters["waiting"] > 0
    # run_controller's multi-step kernel calls end in the same state
    for name in engine.state._fields:
        assert np.array_equal(getattr(engine.state, name), getattr(stepped.state, name)), name


@pytest.mark.parametrize(
    ("dt", "rate", "timing"),
    [(1.0, 400.0, SignalTiming(30, 3, 2)), (0.5, 900.0, SignalTiming(20, 3, 0))],
)
def test_twin_grid_2x2(dt, rate, timing):
    scenario = grid_scenario(2, 2, block_ew=200, block_ns=200, rate=rate, seed=3, duration=300)
    engine = Engine(scenario, dt=dt, timing=timing, horizon=300)
    rng = np.random.default_rng(7)
    every = round(20 / dt)
    n_steps = round(300 / dt)
    requests = {step: rng.integers(-1, engine.n_green_phases) for step in range(0, n_steps, every)}
    sim = _run_against_twin(engine, n_steps, requests)
    assert sim.counters["finished"] > 50
    # the interesting paths were taken: vehicles queued at red lights and gave way at crossings
    assert sim.counters["ttc_samples"] > 100
    assert sum(v.stops for v in sim.vehicles) > 20
    assert sim.counters["yields"] > 20


def test_twin_oversaturated_short_blocks():
    # 3000 veh/h per entry road on 120 m x 100 m blocks: full lanes, blocked junctions, yields
    scenario = grid_scenario(2, 1, block_ew=120, block_ns=100, rate=3000, seed=4, duration=200)
    engine = Engine(scenario, timing=SignalTiming(20, 2, 1), horizon=200)
    rng = np.random.default_rng(4)
    requests = {step: rng.integers(-1, engine.n_green_phases) for step in range(0, 200, 15)}
    sim = _run_against_twin(engine, 200, requests)
    assert sim.counters["waiting"] > 100
    assert sim.counters["yields"] > 20


def test_twin_with_cityflows_stop_rule(monkeypatch):
    # A vehicle standing short of a blocked stop line creeps up to it as in CityFlow (the
    # earlier kernel kept it standing: vehicle 67 stood 7.5 m back after step 94 here)
    monkeypatch.setattr(ref, "KERNEL_STANDING_STAYS", False)
    scenario = grid_scenario(2, 1, block_ew=120, block_ns=100, rate=3000, seed=4, duration=200)
    engine = Engine(scenario, timing=SignalTiming(20, 2, 1), horizon=200)
    rng = np.random.default_rng(4)
    requests = {step: rng.integers(-1, engine.n_green_phases) for step in range(0, 200, 15)}
    _run_against_twin(engine, 200, requests)


# ----------------------------------------------------------------------------- invariants
@st.composite
def small_runs(draw):
    rows, cols = draw(st.integers(1, 2)), draw(st.integers(1, 3))
    scenario = grid_scenario(
        rows,
        cols,
        block_ew=draw(st.floats(100.0, 400.0)),
        block_ns=draw(st.floats(100.0, 400.0)),
        rate=draw(st.sampled_from([0.0, 150.0, 600.0, 1500.0, 4000.0])),
        seed=draw(st.integers(0, 2**16)),
        duration=300.0,
        max_speed=draw(st.sampled_from([8.0, 11.111, 16.67])),
    )
    return {
        "scenario": scenario,
        "dt": draw(st.sampled_from([1.0, 0.5])),
        "seconds": draw(st.sampled_from([150.0, 300.0])),
        "control": draw(st.sampled_from(["requests", "stuck", "random", "maxpressure"])),
        "every": draw(st.integers(10, 30)),
        "seed": draw(st.integers(0, 1000)),
    }


def _overlaps(engine: Engine) -> int:
    c = engine.state.counters
    return int(c[C_FOLLOW_OVERLAPS] + c[C_MERGE_OVERLAPS])


def _check_invariants(
    engine: Engine,
    prev_state: np.ndarray,
    finish_time: np.ndarray,
    overlaps_before: int | None = None,
) -> None:
    dy, stc = engine.state, engine.static
    counts = engine.counts()
    n_emitted = counts["emitted"]
    state = dy.veh_state
    assert n_emitted == counts["waiting"] + counts["running"] + counts["finished"]
    assert n_emitted == int(np.count_nonzero(state != PENDING))
    assert counts["waiting"] == int(np.count_nonzero(state == WAITING)) == dy.wait_count.sum()
    assert counts["running"] == int(np.count_nonzero(state == RUNNING)) == dy.ring_count.sum()
    assert counts["finished"] == int(np.count_nonzero(state == FINISHED))
    # states only move forward; finished vehicles never come back and keep their finish time
    assert np.all(state >= prev_state)
    was_done = prev_state == FINISHED
    assert np.array_equal(dy.veh_finish_time[was_done], finish_time[was_done])
    assert dy.ring_count.min() >= 0 and dy.wait_count.min() >= 0
    assert engine.lane_waiting_counts().min() >= 0
    veh, drv = engine.running_vehicles()
    assert len(veh) == counts["running"] and np.all(dy.veh_drivable[veh] == drv)
    dis, speed = dy.veh_dis[veh], dy.veh_speed[veh]
    assert np.all(dis >= 0.0) and np.all(dis <= stc.drv_length[drv] + 1e-9)
    assert np.all(speed >= 0.0)
    assert np.all(speed <= stc.veh_params[veh, V_MAX_SPEED] + 1e-9)
    # consecutive vehicles on one drivable (front first) may overlap, as in CityFlow (a merge
    # whose yield came too late), but every overlap is one the kernel counted in this step
    same = drv[1:] == drv[:-1]
    lead, follow = veh[:-1][same], veh[1:][same]
    gap = dy.veh_dis[lead] - stc.veh_params[lead, V_LENGTH] - dy.veh_dis[follow]
    counted = overlaps_before is None or (
        np.count_nonzero(gap < -1e-9) <= _overlaps(engine) - overlaps_before
    )
    assert counted, f"uncounted overlap of {-gap.min():.3g} m"


@settings(max_examples=18, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_runs())
def test_invariants_hold_at_every_step(run):
    engine = Engine(run["scenario"], dt=run["dt"], seed=run["seed"], timing=SignalTiming(20, 3, 2))
    rng = np.random.default_rng(run["seed"])
    controller = None
    if run["control"] in ("random", "maxpressure"):
        controller = make_controller(run["control"])
        controller.reset(engine)
    every = round(run["every"] / run["dt"])
    prev_state = engine.state.veh_state.copy()
    finish_time = engine.state.veh_finish_time.copy()
    for step in range(round(run["seconds"] / run["dt"])):
        if step % every == 0:
            if run["control"] == "stuck":  # a movement that never gets green: gridlock
                phases = np.zeros(engine.n_signals, dtype=np.int64)
            elif controller is None:
                phases = rng.integers(-1, engine.n_green_phases)
            else:
                phases = controller.act(engine, np.ones(engine.n_signals, dtype=bool))
            engine.set_phases(phases)
        overlaps_before = _overlaps(engine)
        engine.run_steps(1)
        _check_invariants(engine, prev_state, finish_time, overlaps_before)
        prev_state = engine.state.veh_state.copy()
        finish_time = engine.state.veh_finish_time.copy()


def test_gridlock_under_huge_demand_neither_hangs_nor_raises():
    # every entry road at 20 000 veh/h, one phase forever: the blocked approaches fill up to their
    # stop lines and the rest wait in the entry buffers
    scenario = grid_scenario(1, 2, block_ew=100, block_ns=100, rate=20000, seed=1, duration=600)
    engine = Engine(scenario, timing=SignalTiming(30, 3, 2))
    engine.step(600)
    counts = engine.counts()
    assert counts["emitted"] == counts["waiting"] + counts["running"] + counts["finished"]
    assert counts["waiting"] > counts["running"] > 0
    # lanes of the blocked approaches are packed to capacity, never beyond
    for d in range(engine.network.n_lanes):
        q = ring_vehicles(engine, d)
        assert len(q) <= engine.static.drv_length[d] / 5.0 + 1
