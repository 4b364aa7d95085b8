"""Lane changing against CityFlow's ``laneChange: true``.

CityFlow breaks ties between a step's lane changes by its vehicles' memory addresses, which C2T
cannot reproduce (it takes lane order), so the two runs drift apart vehicle by vehicle, and
CityFlow's own run varies with the state of the heap (measured: its Jinan 1 MaxPressure ATT moves
in the fifth digit between fresh processes; once in a full test session its lane counts at 300 s
came out 83 vehicles off both ours and its standalone run). The tolerance is looser than without
lane changing: ATT and finished vehicles within 1 % (measured: at most 0.45 % and 0.21 %, on
Jinan 1 MaxPressure). The lane counts at 300 s must be within 1 % of one of CityFlow's runs: the
one in this process, else one of two in fresh processes.
"""

from __future__ import annotations

import pytest

from c2t_env.core.state import C_LANE_CHANGES
from c2t_env.engine import Engine, SignalTiming
from c2t_env.oracle import compare
from c2t_env.scenarios import get_scenario

SNAPSHOT = 300.0


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("controller", ["fixedtime", "maxpressure"])
@pytest.mark.parametrize("flow", ["jinan_1", "hangzhou_1", "newyork_16x3"])
def test_same_traffic_as_cityflow_with_lane_changing(cityflow, data_dir, flow, controller):
    result = compare(flow, controller, lane_change=True, snapshot_times=(SNAPSHOT,))
    assert abs(result.att_diff) <= 0.01, (result.ours.att, result.cityflow.att)
    assert abs(result.finished_diff) <= 0.01, (result.ours.counts, result.cityflow.counts)
    on_lanes = int(result.cityflow.lane_counts[SNAPSHOT].sum())
    diffs = [result.lane_count_diff(SNAPSHOT)]
    while diffs[-1] > 0.01 * on_lanes and len(diffs) < 3:
        again = compare(
            flow, controller, lane_change=True, snapshot_times=(SNAPSHOT,), fresh_process=True
        )
        diffs.append(again.lane_count_diff(SNAPSHOT))
    assert diffs[-1] <= 0.01 * on_lanes, f"lane-count differences {diffs} of {on_lanes} vehicles"


@pytest.mark.data
@pytest.mark.slow
def test_cityflow_in_a_fresh_process_is_cityflow_in_this_one(cityflow, data_dir):
    """Without lane changing CityFlow is deterministic: both ways give the same run."""
    here = compare("jinan_1", "maxpressure", seconds=600.0, snapshot_times=(SNAPSHOT,))
    there = compare(
        "jinan_1", "maxpressure", seconds=600.0, snapshot_times=(SNAPSHOT,), fresh_process=True
    )
    assert there.cityflow.att == here.cityflow.att
    assert there.cityflow.counts == here.cityflow.counts
    assert (there.cityflow.lane_counts[SNAPSHOT] == here.cityflow.lane_counts[SNAPSHOT]).all()
    assert there.cityflow.lane_counts[SNAPSHOT].sum() > 100


@pytest.mark.data
def test_vehicles_do_change_lanes_on_the_datasets(data_dir):
    engine = Engine(get_scenario("jinan_1"), timing=SignalTiming(30, 3, 0), lane_change=True)
    engine.step(600)
    assert engine.state.counters[C_LANE_CHANGES] > 100
