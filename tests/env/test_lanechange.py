"""Lane changing (``Engine(lane_change=True)``, ``c2t_env.core.lanechange``): bookkeeping.

Against CityFlow, see ``tests/oracle/test_lane_change.py``. Here: the shadows and their pool
stay consistent at every step, statistics count vehicles and not shadows, runs are
deterministic, and a schedule that grows while shadows are out carries them along.
"""

from __future__ import annotations

import numpy as np
import pytest
from reference_sim import grid_scenario, ring_vehicles

from c2t_env.controllers import ControllerLoop, make_controller
from c2t_env.core.state import (
    C_LANE_CHANGES,
    C_SHADOWS,
    C_SHADOWS_MADE,
    C_VEHICLE_STEPS,
    RUNNING,
)
from c2t_env.engine import Engine, SignalTiming


def _engine(horizon: float = 600.0, seed: int = 0) -> Engine:
    # 2x2 blocks of 300 m, heavy demand: queues on the exit roads make vehicles change lanes
    scenario = grid_scenario(2, 2, block_ew=300, block_ns=300, rate=1500, seed=5, duration=600)
    return Engine(
        scenario, timing=SignalTiming(30, 3, 0), lane_change=True, horizon=horizon, seed=seed
    )


def _check_shadows(engine: Engine) -> None:
    st, dy = engine.static, engine.state
    n_real = st.n_real
    pool = np.arange(n_real, len(dy.veh_partner))
    active = pool[dy.veh_partner[pool] >= 0]
    counts = engine.counts()
    assert counts["shadows"] == len(active) == dy.counters[C_SHADOWS]
    # the free stack holds exactly the other slots
    n_free = len(pool) - len(active)
    assert sorted(dy.shadow_free[:n_free].tolist() + active.tolist()) == pool.tolist()
    on_rings = [v for d in range(engine.n_drivables) for v in ring_vehicles(engine, d)]
    assert len(on_rings) == len(set(on_rings)) == counts["running"] + len(active)
    for s in active.tolist():
        v = int(dy.veh_partner[s])
        assert v < n_real and dy.veh_partner[v] == s and dy.veh_state[v] == RUNNING
        lane_v, lane_s = int(dy.veh_drivable[v]), int(dy.veh_drivable[s])
        net = engine.network
        # on the neighbouring lane of the same road, as far along as its vehicle
        assert net.lane_road[lane_v] == net.lane_road[lane_s]
        assert abs(int(net.lane_index[lane_v]) - int(net.lane_index[lane_s])) == 1
        assert dy.veh_dis[s] == dy.veh_dis[v] and dy.veh_speed[s] == dy.veh_speed[v]
        assert s in ring_vehicles(engine, lane_s)
    assert counts["emitted"] == counts["waiting"] + counts["running"] + counts["finished"]
    veh, _ = engine.running_vehicles()
    assert len(veh) == counts["running"] and veh.max(initial=-1) < n_real


def test_shadows_stay_consistent_at_every_step():
    engine = _engine()
    loop = ControllerLoop(engine, make_controller("maxpressure"))
    most = 0
    running = 0
    for _ in range(600):
        finished = engine.counts()["finished"]
        loop.advance(1)
        _check_shadows(engine)
        counts = engine.counts()
        most = max(most, counts["shadows"])
        # vehicles that moved in the step: those running after it and those that finished in it
        running += counts["running"] + counts["finished"] - finished
    c = engine.state.counters
    assert c[C_LANE_CHANGES] > 20 and most >= 2
    assert c[C_SHADOWS_MADE] >= c[C_LANE_CHANGES]
    # vehicle statistics count vehicles, never their shadows
    assert c[C_VEHICLE_STEPS] == running


def test_lane_changing_is_deterministic_and_seeded():
    a, b = _engine(), _engine()
    for e in (a, b):
        ControllerLoop(e, make_controller("fixedtime")).advance(600)
    for name in a.state._fields:
        assert np.array_equal(getattr(a.state, name), getattr(b.state, name)), name
    assert a.state.counters[C_LANE_CHANGES] > 0


def test_lane_changing_changes_the_traffic():
    with_changes = _engine()
    without = Engine(
        with_changes.scenario, timing=SignalTiming(30, 3, 0), lane_change=False, horizon=600
    )
    for e in (with_changes, without):
        ControllerLoop(e, make_controller("fixedtime")).advance(600)
    assert with_changes.state.counters[C_LANE_CHANGES] > 0
    assert without.state.counters[C_LANE_CHANGES] == 0
    assert with_changes.average_travel_time() != pytest.approx(without.average_travel_time())


def test_a_growing_schedule_carries_the_shadows_along():
    # the same run laid out for 600 s at once, and grown from 200 s while shadows are out
    whole, grown = _engine(horizon=600), _engine(horizon=200)
    loops = [ControllerLoop(e, make_controller("maxpressure")) for e in (whole, grown)]
    for _ in range(500):
        for loop in loops:
            loop.advance(1)
    assert grown.static.n_real > 0 and whole.static.n_real == grown.static.n_real
    assert whole.state.counters[C_LANE_CHANGES] > 0
    scratch = ("move_vehicle", "move_key", "front_scratch", "lc_buffer")
    for name in whole.state._fields:
        if name in scratch:
            continue
        x, y = getattr(whole.state, name), getattr(grown.state, name)
        assert x.shape == y.shape and np.array_equal(x, y), name
