"""Differential tests: C2T's engine against CityFlow on the real datasets.

Both engines run the same flow under the same controller code (FixedTime, or MaxPressure reading
each engine's own lane counts) with CityFlow's benchmark timing: 30 s per decision, a 3 s change
through the datasets' phase 0, no all-red, dt 1 s, lane changing off. The tolerances are the
project's contract (ATT within 3 %, finished vehicles within 2 %); measured, the two engines agree
to the vehicle on every lane over the whole hour (``benchmarks/cityflow_agreement.py``).
"""

from __future__ import annotations

import pytest

from c2t_env.oracle import compare

FLOWS = ("jinan_1", "jinan_2", "jinan_3", "hangzhou_1", "hangzhou_2", "newyork_16x3")


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("controller", ["fixedtime", "maxpressure"])
@pytest.mark.parametrize("flow", FLOWS)
def test_same_traffic_as_cityflow(cityflow, data_dir, flow, controller):
    result = compare(flow, controller, snapshot_times=(300.0, 1800.0))
    ours, theirs = result.ours, result.cityflow
    assert ours.counts["emitted"] == theirs.counts["emitted"]
    assert abs(result.att_diff) <= 0.03, (ours.att, theirs.att)
    assert abs(result.finished_diff) <= 0.02, (ours.counts, theirs.counts)
    # per-lane vehicle counts: the same vehicles on the same lanes five minutes in, and within
    # 2 % of the vehicles on lanes at half time and at the end
    assert result.lane_count_diff(300.0) == 0
    for t in (1800.0, 3600.0):
        on_lanes = int(theirs.lane_counts[t].sum())
        assert result.lane_count_diff(t) <= 0.02 * on_lanes, t


@pytest.mark.slow
def test_same_traffic_as_cityflow_on_a_builtin_grid(cityflow):
    # a built-in scenario: CityFlow reads the written files, C2T the generated arrays
    result = compare("grid_3x4", "maxpressure", seconds=1200.0, snapshot_times=(300.0,))
    assert result.lane_count_diff(300.0) == 0
    assert result.lane_count_diff(1200.0) == 0
    assert result.ours.att == pytest.approx(result.cityflow.att, rel=1e-9)


def test_sub_second_steps_step_over_the_same_one_vehicle_flows_as_cityflow(cityflow):
    """At dt 0.1 s the clock (a running sum of dt, in both engines) misses most whole-second
    ``startTime == endTime`` windows: C2T warns, and emits the same few vehicles as CityFlow."""
    import warnings

    from c2t_env.engine import Engine, SignalTiming
    from c2t_env.oracle import CityFlowEngine
    from c2t_env.scenarios import get_scenario

    scenario = get_scenario("grid_3x4")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # dt 1 s: every window is hit, nothing to warn about
        whole = Engine(scenario, timing=SignalTiming(30.0, 3.0, 0.0), horizon=600.0)
    with pytest.warns(UserWarning, match=r"emit no vehicle at dt 0\.1 s"):
        ours = Engine(scenario, timing=SignalTiming(30.0, 3.0, 0.0), dt=0.1, horizon=600.0)
    theirs = CityFlowEngine(ours)
    for engine in (whole, ours, theirs):
        engine.step(600.0)
    in_network = len(theirs.cityflow.get_vehicles(include_waiting=True))
    counts = ours.counts()
    assert counts["running"] + counts["waiting"] == in_network
    assert ours.average_travel_time() == pytest.approx(theirs.average_travel_time(), rel=1e-9)
    assert counts["emitted"] < 0.05 * whole.counts()["emitted"]
