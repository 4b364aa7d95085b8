"""Lane changing against CityFlow's ``laneChange: true``.

CityFlow schedules the lane changes of a step in the order of its vehicles' memory addresses,
which C2T cannot reproduce (it takes lane order), so the two runs drift apart vehicle by vehicle.
The tolerance is looser than without lane changing: ATT and finished vehicles within 1 %
(measured: at most 0.45 % and 0.21 %, on Jinan 1 MaxPressure).
"""

from __future__ import annotations

import pytest

from c2t_env.core.state import C_LANE_CHANGES
from c2t_env.engine import Engine, SignalTiming
from c2t_env.oracle import compare
from c2t_env.scenarios import get_scenario


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize("controller", ["fixedtime", "maxpressure"])
@pytest.mark.parametrize("flow", ["jinan_1", "hangzhou_1", "newyork_16x3"])
def test_same_traffic_as_cityflow_with_lane_changing(cityflow, data_dir, flow, controller):
    result = compare(flow, controller, lane_change=True, snapshot_times=(300.0,))
    assert abs(result.att_diff) <= 0.01, (result.ours.att, result.cityflow.att)
    assert abs(result.finished_diff) <= 0.01, (result.ours.counts, result.cityflow.counts)
    on_lanes = int(result.cityflow.lane_counts[300.0].sum())
    assert result.lane_count_diff(300.0) <= 0.01 * on_lanes


@pytest.mark.data
def test_vehicles_do_change_lanes_on_the_datasets(data_dir):
    engine = Engine(get_scenario("jinan_1"), timing=SignalTiming(30, 3, 0), lane_change=True)
    engine.step(600)
    assert engine.state.counters[C_LANE_CHANGES] > 100
