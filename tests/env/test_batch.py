"""The batched engine: copy ``b`` of a batch is a lone engine with its seed, to the bit."""

from __future__ import annotations

import numba
import numpy as np
import pytest
from reference_sim import grid_scenario

from c2t_env.batch import BatchedEngine
from c2t_env.engine import Engine, SignalTiming
from c2t_env.errors import ConfigError

SEEDS = (0, 5, 9)
OPTIONS = {"timing": SignalTiming(20, 3, 2), "horizon": 400.0}


def _scenario():
    return grid_scenario(2, 2, rate=900, seed=4, duration=400)


def _same_state(a: Engine, b: Engine) -> None:
    for name in a.state._fields:
        x, y = getattr(a.state, name), getattr(b.state, name)
        assert x.shape == y.shape and np.array_equal(x, y), name
    assert np.array_equal(a.decisions, b.decisions) and np.array_equal(a.switches, b.switches)


def _run_both(batch_options=None, chunks=(20,) * 20, per_copy=False, lane_change=False):
    scenario = _scenario()
    options = {**OPTIONS, **(batch_options or {}), "lane_change": lane_change}
    batch = BatchedEngine(scenario, SEEDS, **options)
    lone = [Engine(scenario, seed=s, **options) for s in SEEDS]
    rng = np.random.default_rng(1)
    for k, chunk in enumerate(chunks):
        req = rng.integers(-1, batch.n_green_phases, size=(len(SEEDS), batch.n_signals))
        batch.set_phases(req)
        for e, r in zip(lone, req, strict=True):
            e.set_phases(r)
        steps = np.array([chunk + (b * k) % 7 for b in range(len(SEEDS))]) if per_copy else chunk
        batch.run_steps(steps)
        for b, e in enumerate(lone):
            e.run_steps(int(steps[b]) if per_copy else chunk)
    return batch, lone


def test_each_copy_is_a_lone_engine_with_its_seed():
    batch, lone = _run_both()
    for a, b in zip(batch.engines, lone, strict=True):
        _same_state(a, b)
        assert a.counts()["finished"] > 50
    # the copies differ from each other (their seeds draw different first lanes)
    assert batch.engines[0].average_travel_time() != batch.engines[1].average_travel_time()


def test_copies_may_advance_by_different_steps():
    batch, lone = _run_both(per_copy=True)
    assert len(set(batch.steps.tolist())) > 1
    for a, b in zip(batch.engines, lone, strict=True):
        _same_state(a, b)


def test_schedules_grow_copy_by_copy():
    # 400 s of demand laid out for 100 s: every copy extends its schedule on the way
    batch, lone = _run_both(batch_options={"horizon": 100.0})
    for a, b in zip(batch.engines, lone, strict=True):
        _same_state(a, b)


def test_lane_changing_copies():
    batch, lone = _run_both(lane_change=True)
    for a, b in zip(batch.engines, lone, strict=True):
        _same_state(a, b)
    assert sum(int(e.state.counters[14]) for e in batch.engines) > 0  # C_LANE_CHANGES


def test_the_same_results_on_one_thread_and_on_all():
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one, _ = _run_both()
    finally:
        numba.set_num_threads(threads)
    many, _ = _run_both()
    for a, b in zip(one.engines, many.engines, strict=True):
        _same_state(a, b)


def test_reset_and_reseed():
    batch, _ = _run_both(chunks=(50,))
    batch.reset()
    assert batch.steps.tolist() == [0, 0, 0] and batch.seeds == list(SEEDS)
    batch.reset([7, 8, 9])
    assert batch.seeds == [7, 8, 9]
    batch.run_steps(10)
    batch.reset_copy(1, seed=3)
    assert batch.steps.tolist() == [10, 0, 10] and batch.seeds == [7, 3, 9]
    batch.run_steps(5)
    assert batch.steps.tolist() == [15, 5, 15]


def test_batch_errors_say_what_is_wrong():
    scenario = _scenario()
    with pytest.raises(ConfigError, match="at least one seed"):
        BatchedEngine(scenario, [])
    batch = BatchedEngine(scenario, SEEDS, **OPTIONS)
    with pytest.raises(ConfigError, match=r"shape \(3, 4\)"):
        batch.set_phases(np.zeros((2, 4), dtype=np.int64))
    bad = np.zeros((3, 4), dtype=np.int64)
    bad[2, 1] = 9
    with pytest.raises(ConfigError, match="phase 9 for signal"):
        batch.set_phases(bad)
    with pytest.raises(ConfigError, match="3 seeds"):
        batch.reset([1, 2])
    with pytest.raises(ConfigError, match="negative"):
        batch.run_steps(-1)
