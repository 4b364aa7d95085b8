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
