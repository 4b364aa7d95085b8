"""The baselines' observations (MPLight, PressLight, the CoLight family, AttendLight): their
features against the engine's own counts, and the phase structure their networks read."""

from __future__ import annotations

import numpy as np
import pytest

import c2t_env
from c2t_env.controllers import lane_running_near_stop_line, phase_own_movements
from c2t_env.observations import EFFECTIVE_RANGE, JAM_SPACING, LANE_SEGMENTS


def _stepped(observation: str, steps: int = 6):
    env = c2t_env.parallel_env("grid_3x4", decision="fixed", observation=observation, horizon=600)
    env.reset(seed=2)
    for k in range(steps):
        obs, *_ = env.step({a: k % 4 for a in env.agents})
    return env, np.stack([obs[a] for a in env.possible_agents])


def test_phase_slots_are_each_phases_own_movements():
    env, _ = _stepped("movement_pressure", steps=1)
    fn, engine = env._vec.observation, env.engine
    own = phase_own_movements(engine)
    first = engine.network.intersection_roadlink_offsets[engine.signal_intersections]
    offsets = engine.signal_green_offsets
    for s in range(engine.n_signals):
        for k in range(int(engine.n_green_phases[s])):
            slots = fn.phase_slots[s, k]
            got = sorted((slots[slots >= 0] + first[s]).tolist())
            assert got == sorted(own[offsets[s] + k])
            assert len(got) == 2  # the grid's phases: a straight and a left turn each


def test_movement_pressure_is_pressure_queues_pressure_column():
    env, obs = _stepped("movement_pressure")
    _, plain = _stepped("pressure_queue")
    head = env._vec.observation.max_phases + 1
    np.testing.assert_allclose(obs[:, head:], plain[:, head:][:, 3::4], atol=1e-6)
    assert np.abs(obs[:, head:]).sum() > 0


def test_movement_pressure_counts_are_raw_counts_in_minus_out():
    env, obs = _stepped("movement_pressure_counts", steps=8)
    fn, engine = env._vec.observation, env.engine
    head = fn.max_phases + 1
    layout, counts = fn.layout, engine.lane_vehicle_counts()
    net = engine.network
    for s in range(engine.n_signals):
        lo = net.intersection_roadlink_offsets[engine.signal_intersections[s]]
        for m in range(int(fn._mask[s].sum())):
            rl = lo + m
            a, b = layout.roadlink_in_offsets[rl], layout.roadlink_in_offsets[rl + 1]
            c, d = layout.roadlink_out_offsets[rl], layout.roadlink_out_offsets[rl + 1]
            # every lane of the road the movement enters (LLMTSCS sums them, does not average)
            end_road = net.roadlink_end_road[rl]
            assert sorted(layout.roadlink_out_lanes[c:d].tolist()) == list(
                range(net.road_lane_offsets[end_road], net.road_lane_offsets[end_road + 1])
            )
            want = counts[layout.roadlink_in_lanes[a:b]].sum()
            want -= counts[layout.roadlink_out_lanes[c:d]].sum()
            assert obs[s, head + m] == want
    assert np.abs(obs[:, head:]).max() > 1.0  # counts, not the scaled pressure
    space = env.observation_space(env.possible_agents[0])
    assert space.high[0] == fn.bound > 10.0 and np.all(np.abs(obs) <= fn.bound)
    # the same phase structure as movement_pressure (FRAP reads either)
    plain, _ = _stepped("movement_pressure", steps=1)
    np.testing.assert_array_equal(fn.phase_slots, plain._vec.observation.phase_slots)


def test_queue_pressure_reward_is_minus_the_absolute_queue_difference():
    env = c2t_env.parallel_env(
        "grid_3x4", decision="fixed", reward="queue_pressure", horizon=600, delta_time=30
    )
    env.reset(seed=2)
    for k in range(6):
        _, rewards, *_ = env.step({a: k % 4 for a in env.agents})
    rec = env.records()
    want = -np.abs(rec["queue"].sum(axis=1) - rec["outgoing_queue"])
    got = np.array([rewards[a] for a in env.possible_agents])
    np.testing.assert_array_equal(got, want)
    assert (got < 0).any()


def test_advanced_state_counts_running_vehicles_near_the_stop_line():
    env, obs = _stepped("advanced_state", steps=8)
    fn, engine = env._vec.observation, env.engine
    head = fn.max_phases + 1
    feats = obs[:, head:].reshape(len(obs), -1, 2)
    layout = fn.layout
    running = lane_running_near_stop_line(engine, EFFECTIVE_RANGE)
    cap = np.maximum(engine.network.lane_length / JAM_SPACING, 1.0)
    for s in range(engine.n_signals):
        lo = engine.network.intersection_roadlink_offsets[engine.signal_intersections[s]]
        for m in range(int(fn._mask[s].sum())):
            rl = lo + m
            lanes = layout.roadlink_in_lanes[
                layout.roadlink_in_offsets[rl] : layout.roadlink_in_offsets[rl + 1]
            ]
            want = running[lanes].mean() / max(cap[lanes].mean(), 1.0)
            assert feats[s, m, 1] == pytest.approx(want, abs=1e-6)
    assert feats[..., 1].sum() > 0
    # efficient pressure is the same in efficient_pressure
    _, eff = _stepped("efficient_pressure", steps=8)
    np.testing.assert_allclose(feats[..., 0], eff[:, head:], atol=1e-6)


def test_lane_segments_add_up_to_the_lanes_vehicles():
    env, obs = _stepped("lane_segments", steps=8)
    fn, engine = env._vec.observation, env.engine
    head = fn.max_phases + 1
    segs = obs[:, head : head + LANE_SEGMENTS * fn.max_lanes].reshape(len(obs), -1, LANE_SEGMENTS)
    cap = np.maximum(engine.network.lane_length / JAM_SPACING, 1.0)
    counts = engine.lane_vehicle_counts()
    seg_cap = np.maximum(cap / LANE_SEGMENTS, 1.0)
    lanes = fn._lane[fn._mask]
    vehicles = (segs[fn._mask] * seg_cap[lanes][:, None]).sum(-1)
    np.testing.assert_allclose(vehicles, counts[lanes], atol=1e-3)
    assert counts[lanes].sum() > 0
    # every phase's lanes are incoming-lane slots of that agent
    assert (fn.phase_lanes < fn.max_lanes).all() and (fn.phase_lanes[..., 0] >= 0).all()
