"""Metrics recomputed by hand: TTC percentiles against NumPy, ATT, harsh brakes per km, the
oscillation index, the LLMLight protocol's AQL/AWT, and the per-intersection records.

The by-hand values come from the raw state arrays, or from following every vehicle through 1 s
steps (its position, drivable and acceleration), never from the statistics being tested.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_sim import grid_scenario, ring_vehicles

from c2t_env.controllers import RandomController, run_controller
from c2t_env.core.state import FINISHED, RUNNING
from c2t_env.engine import TTC_BIN_WIDTH, TTC_BINS, Engine, SignalTiming
from c2t_env.metrics import (
    RECORD_DTYPE,
    TTC_CAP,
    EpisodeRecorder,
    intersection_records,
    network_metrics,
    ttc_percentiles,
)

QUANTILES = (0.1, 0.25, 0.5, 0.9)


def _histogram(samples) -> np.ndarray:
    hist = np.zeros(TTC_BINS + 1, dtype=np.int64)
    for x in samples:
        hist[min(int(x / TTC_BIN_WIDTH), TTC_BINS)] += 1
    return hist


# ----------------------------------------------------------------------------- TTC percentiles
@settings(deadline=None, max_examples=150)
@given(st.lists(st.floats(0.0, 60.0), min_size=1, max_size=300))
def test_ttc_percentiles_within_a_bin_of_numpy(samples):
    got = ttc_percentiles(_histogram(samples), QUANTILES)
    # the histogram's estimate lies in the bin of the ceil(q n)-th smallest sample, which is
    # NumPy's inverted-CDF percentile; values of 50 s and more are reported as the cap
    want = np.minimum(
        np.percentile(samples, np.multiply(QUANTILES, 100), method="inverted_cdf"), TTC_CAP
    )
    assert np.all(np.abs(got - want) <= TTC_BIN_WIDTH + 1e-9), (got, want)
    assert np.all(np.diff(got) >= 0)


def test_ttc_percentiles_of_many_samples_match_numpys_default():
    samples = np.random.default_rng(0).gamma(2.0, 2.0, size=5000)
    got = ttc_percentiles(_histogram(samples), QUANTILES)
    want = np.percentile(samples, np.multiply(QUANTILES, 100))
    assert np.all(np.abs(got - want) <= TTC_BIN_WIDTH)


def test_ttc_percentiles_edge_cases():
    assert np.all(np.isnan(ttc_percentiles(np.zeros(TTC_BINS + 1, dtype=np.int64), QUANTILES)))
    assert ttc_percentiles(_histogram([70.0, 80.0]), (0.5,)).tolist() == [TTC_CAP]
    # one histogram per row: each row as on its own, an empty row gives NaN
    rows = np.stack([_histogram([1.0, 2.0, 3.0]), np.zeros(TTC_BINS + 1, np.int64)])
    both = ttc_percentiles(rows, (0.1, 0.5))
    assert both.shape == (2, 2)
    assert np.array_equal(both[0], ttc_percentiles(rows[0], (0.1, 0.5)))
    assert np.all(np.isnan(both[1]))


# ----------------------------------------------------------------------------- a followed run
def _followed_run(seconds: int = 300, seed: int = 2):
    """A 2x2 grid under random 20 s phases without yellow (so vehicles brake hard), stepped 1 s at
    a time; returns the engine and what was counted by following every vehicle."""
    engine = Engine(
        grid_scenario(2, 2, rate=900, seed=seed, duration=seconds),
        timing=SignalTiming(20, 0, 0),
        horizon=seconds,
    )
    st_, dy = engine.static, engine.state
    n = len(dy.veh_state)
    harsh = np.zeros(n, dtype=bool)
    wait = np.zeros(n)
    link_wait = np.zeros(n)  # LLMLight's: restarts on a new drivable
    visits: list[dict[int, list[float]]] = [{} for _ in range(engine.n_signals)]
    present: list[set[int]] = [set() for _ in range(engine.n_signals)]
    lane_end_signal = np.full(engine.network.n_lanes, -1)
    sig_of = {int(i): s for s, i in enumerate(engine.signal_intersections)}
    for lane in range(engine.network.n_lanes):
        road = engine.network.lane_road[lane]
        lane_end_signal[lane] = sig_of.get(int(engine.network.road_end[road]), -1)
    hand = {"harsh": 0, "distance": 0.0, "speed_sum": 0.0, "vehicle_steps": 0}
    hand["crossings"] = np.zeros(engine.n_signals)
    requests = np.random.default_rng(seed)
    for step in range(seconds):
        if step % 20 == 0:
            engine.set_phases(requests.integers(0, engine.n_green_phases))
        if step == seconds - 30:
            engine.begin_interval()
            hand["crossings"][:] = 0
        before_state = dy.veh_state.copy()
        before_drv = dy.veh_drivable.copy()
        before_dis = dy.veh_dis.copy()
        before_link = dy.veh_next_link.copy()
        engine.run_steps(1)
        moved = np.flatnonzero(
            (dy.veh_state == RUNNING) | ((dy.veh_state == FINISHED) & (before_state != FINISHED))
        )
        entered = moved[before_state[moved] != RUNNING]
        before_drv[entered] = st_.veh_first_lane[entered]
        before_dis[entered] = 0.0
        before_link[entered] = dy.veh_next_link[entered]  # still on its first lane, or crossed
        # acceleration onsets below -3 m/s^2
        now_harsh = dy.veh_acc[moved] < -3.0
        hand["harsh"] += int(np.count_nonzero(now_harsh & ~harsh[moved]))
        harsh[moved] = now_harsh
        # current waiting times, since the vehicle last moved and on its current drivable
        slow = dy.veh_speed[moved] < 0.1
        wait[moved] = np.where(slow, wait[moved] + 1.0, 0.0)
        same = dy.veh_drivable[moved] == before_drv[moved]
        link_wait[moved] = np.where(slow, np.where(same, link_wait[moved], 0.0) + 1.0, 0.0)
        # LLMLight's visits: who is on each signal's incoming lanes after the step
        for sig in range(engine.n_signals):
            now_in = {
                v
                for lane in np.flatnonzero(lane_end_signal == sig)
                for v in ring_vehicles(engine, int(lane))
            }
            for v in now_in - present[sig]:
                visits[sig].setdefault(v, [engine.time, math.nan])
            for v in (now_in - present[sig]) if not present[sig] else (present[sig] - now_in):
                visits[sig][v][1] = engine.time
            present[sig] = now_in
        hand["speed_sum"] += float(dy.veh_speed[moved].sum())
        hand["vehicle_steps"] += len(moved)
        # metres driven, across drivable boundaries
        for v in moved.tolist():
            d0, d1 = int(before_drv[v]), int(dy.veh_drivable[v])
            if d0 == d1:
                hand["distance"] += dy.veh_dis[v] - before_dis[v]
                continue
            crossed = st_.drv_length[d0] - before_dis[v]
            if d0 < engine.network.n_lanes:  # left a lane: crossed its stop line
                if lane_end_signal[d0] >= 0:
                    hand["crossings"][lane_end_signal[d0]] += 1
                link = engine.network.n_lanes + int(before_link[v])
                if d1 != link:  # drove through the whole lane link in this step
                    crossed += st_.drv_length[link]
            hand["distance"] += crossed + dy.veh_dis[v]
    per_vehicle: dict[int, float] = {}
    for sig_visits in visits:
        for v, (enter, leave) in sig_visits.items():
            spent = (engine.time if math.isnan(leave) else leave) - enter
            per_vehicle[v] = per_vehicle.get(v, 0.0) + spent
    hand["wait"], hand["link_wait"] = wait, link_wait
    hand["llm_att"] = sum(per_vehicle.values()) / len(per_vehicle)
    return engine, hand


@pytest.fixture(scope="module")
def followed():
    return _followed_run()


def test_att_is_cityflows_definition(followed):
    engine, _ = followed
    dy = engine.state
    emitted = engine.counts()["emitted"]
    assert engine.counts()["finished"] > 50 and engine.counts()["waiting"] > 0
    done = dy.veh_state[:emitted] == FINISHED
    enter = dy.veh_enter_time[:emitted]
    assert np.array_equal(enter, engine.static.veh_emit_step[:emitted] * engine.dt)
    total = np.sum(dy.veh_finish_time[:emitted][done] - enter[done]) + np.sum(
        engine.time - enter[~done]
    )
    assert dy.totals[0] == pytest.approx(np.sum(dy.veh_finish_time[:emitted][done] - enter[done]))
    assert network_metrics(engine)["att"] == pytest.approx(total / emitted, rel=1e-12)
    assert engine.average_travel_time() == pytest.approx(total / emitted, rel=1e-12)


def test_distance_speed_and_harsh_brakes_by_hand(followed):
    engine, hand = followed
    m = network_metrics(engine)
    assert hand["harsh"] > 10
    assert m["harsh_brakes"] == hand["harsh"]
    assert engine.state.totals[3] == pytest.approx(hand["distance"], rel=1e-9)
    assert engine.state.veh_distance.sum() == pytest.approx(hand["distance"], rel=1e-9)
    assert m["harsh_brakes_per_km"] == pytest.approx(hand["harsh"] / (hand["distance"] / 1000))
    assert m["vehicle_steps"] == hand["vehicle_steps"]
    assert m["mean_speed"] == pytest.approx(hand["speed_sum"] / hand["vehicle_steps"])


def test_waiting_times_and_llmlight_travel_time_by_hand(followed):
    engine, hand = followed
    dy = engine.state
    assert np.allclose(dy.veh_wait, hand["wait"])
    assert np.allclose(dy.veh_link_wait, hand["link_wait"])
    assert network_metrics(engine)["llm_att"] == pytest.approx(hand["llm_att"], rel=1e-12)


def test_delay_and_stops_from_the_state(followed):
    engine, _ = followed
    dy, now = engine.state, engine.time
    n = engine.counts()["emitted"]
    done = dy.veh_state[:n] == FINISHED
    in_network = np.where(done, dy.veh_finish_time[:n], now) - dy.veh_enter_time[:n]
    m = network_metrics(engine)
    assert m["delay"] == pytest.approx(np.mean(in_network - dy.veh_free_time[:n]))
    assert m["delay"] > 0
    assert m["stops_per_vehicle"] == pytest.approx(dy.veh_stops[:n].mean())


# ----------------------------------------------------------------------------- decisions
def test_oscillation_index_by_hand():
    engine = Engine(grid_scenario(2, 2, rate=300, duration=300), timing=SignalTiming(20, 3, 2))
    decisions = switches = 0
    set_phases = engine.set_phases

    def spy(phases):
        nonlocal decisions, switches
        phases = np.asarray(phases)
        green = engine.signal_modes == 0
        changes = np.where(green, phases != engine.current_phases, phases != engine.target_phases)
        decisions += int(np.count_nonzero(phases >= 0))
        switches += int(np.count_nonzero((phases >= 0) & changes))
        return set_phases(phases)

    engine.set_phases = spy
    run_controller(engine, RandomController(seed=1), 600)
    assert decisions > 0 and 0 < switches < decisions
    assert network_metrics(engine)["oscillation"] == pytest.approx(switches / decisions)


def test_episode_recorder_aql_and_awt_by_hand():
    engine = Engine(grid_scenario(2, 2, rate=900, duration=600), timing=SignalTiming(30, 3, 2))
    recorder = EpisodeRecorder(engine)
    net = engine.network
    signal_inters = set(engine.signal_intersections.tolist())
    incoming = np.array(
        [int(net.road_end[net.lane_road[k]]) in signal_inters for k in range(net.n_lanes)]
    )
    queues, waits = [], []

    def sample(engine, *args):
        recorder.sample(engine, *args)
        dy = engine.state
        on_lane = (
            (dy.veh_state == RUNNING) & (dy.veh_drivable >= 0) & (dy.veh_drivable < net.n_lanes)
        )
        lanes = np.where(on_lane, dy.veh_drivable, 0)
        waiting = on_lane & incoming[lanes] & (dy.veh_speed < 0.1)
        queues.append(int(np.count_nonzero(waiting)))
        waits.append(float(dy.veh_wait[waiting].mean()) if waiting.any() else 0.0)

    run_controller(engine, RandomController(seed=2), 600, on_decision=sample)
    assert len(queues) >= 20 and max(queues) > 5
    assert recorder.queue_samples == pytest.approx(queues)
    assert recorder.wait_samples == pytest.approx(waits)
    m = network_metrics(engine, recorder)
    assert m["aql"] == pytest.approx(np.mean(queues))
    assert m["awt"] == pytest.approx(np.mean(waits))
    assert math.isnan(network_metrics(engine)["aql"])
    assert math.isnan(EpisodeRecorder(engine).awt)


# ----------------------------------------------------------------------------- records
_SIDE_OF_HEADING = {0: 3, 1: 2, 2: 1, 3: 0}  # heading east comes from the west (slot W), ...


def test_intersection_records_by_hand(followed):
    engine, hand = followed
    rec = intersection_records(engine)
    assert rec.dtype == RECORD_DTYPE
    assert rec.shape == (engine.n_signals,)
    assert rec["signal"].tolist() == list(range(engine.n_signals))
    assert np.all(rec["time"] == engine.time)
    assert np.array_equal(rec["phase"], engine.current_phases)
    assert np.array_equal(rec["elapsed"], engine.phase_elapsed)
    net, dy = engine.network, engine.state
    queue = np.zeros((engine.n_signals, 4))
    vehicles = np.zeros((engine.n_signals, 4))
    sig_of = {int(i): s for s, i in enumerate(engine.signal_intersections)}
    for road in range(net.n_roads):
        s = sig_of.get(int(net.road_end[road]))
        if s is None:
            continue
        slot = _SIDE_OF_HEADING[int(net.road_ids[road].rsplit("_", 1)[1])]
        for lane in range(net.road_lane_offsets[road], net.road_lane_offsets[road + 1]):
            on_lane = ring_vehicles(engine, lane)
            vehicles[s, slot] += len(on_lane)
            queue[s, slot] += int(np.count_nonzero(dy.veh_speed[on_lane] < 0.1))
    assert queue.sum() > 0
    assert np.array_equal(rec["queue"], queue)
    assert np.array_equal(rec["vehicles"], vehicles)
    # stopped vehicles on the lanes of the roads that leave each signal
    out_queue = np.zeros(engine.n_signals)
    for road in range(net.n_roads):
        s = sig_of.get(int(net.road_start[road]))
        if s is None:
            continue
        for lane in range(net.road_lane_offsets[road], net.road_lane_offsets[road + 1]):
            out_queue[s] += int(np.count_nonzero(dy.veh_speed[ring_vehicles(engine, lane)] < 0.1))
    assert out_queue.sum() > 0
    assert np.array_equal(rec["outgoing_queue"], out_queue)
    # vehicles that left a lane of the signal's approaches in the 30 s since begin_interval
    assert hand["crossings"].sum() > 20
    assert np.array_equal(rec["throughput"], hand["crossings"])
    for name in ("delay", "throughput", "harsh_brakes", "pressure", "queue", "vehicles"):
        assert np.all(np.isfinite(rec[name])), name
    assert np.all(rec["delay"] >= 0)
    # the vehicle nearest a stop line of each signal
    for s in range(engine.n_signals):
        fronts = []
        for road in range(net.n_roads):
            if sig_of.get(int(net.road_end[road])) == s:
                for lane in range(net.road_lane_offsets[road], net.road_lane_offsets[road + 1]):
                    q = ring_vehicles(engine, lane)
                    if q:
                        fronts.append((net.lane_length[lane] - dy.veh_dis[q[0]], q[0]))
        if not fronts:
            assert math.isnan(rec["near_speed"][s]) and math.isnan(rec["near_distance"][s])
            continue
        dist, v = min(fronts)
        assert rec["near_distance"][s] == pytest.approx(dist)
        assert rec["near_speed"][s] == dy.veh_speed[v] and rec["near_acc"][s] == dy.veh_acc[v]
    ok = ~np.isnan(rec["ttc_p10"])
    assert np.all(rec["ttc_p10"][ok] <= rec["ttc_p50"][ok])


def test_begin_interval_zeroes_the_interval():
    engine = Engine(grid_scenario(2, 2, rate=900, duration=200), horizon=200)
    engine.step(120)
    assert intersection_records(engine)["throughput"].sum() > 0
    engine.begin_interval(np.array([True, False, False, False]))
    rec = intersection_records(engine)
    assert rec["throughput"][0] == 0 and rec["delay"][0] == 0 and np.isnan(rec["ttc_p10"][0])
    assert rec["throughput"][1:].sum() > 0
    engine.begin_interval()
    assert intersection_records(engine)["throughput"].sum() == 0
