"""The array MDP over a batch: copy ``b`` is the PettingZoo env with its seed and actions."""

from __future__ import annotations

import numpy as np
import pytest

import c2t_env
from c2t_env.errors import ConfigError
from c2t_env.vector import VectorTrafficEnv

SEEDS = (0, 3, 7)
OPTIONS = {"horizon": 600.0, "observation": "phase_pressure", "reward": "pressure_delay"}


@pytest.mark.parametrize("decision", ["fixed", "phase_switch"])
def test_each_copy_is_the_pettingzoo_env_with_its_seed(decision):
    vec = VectorTrafficEnv("grid_3x4", len(SEEDS), seeds=SEEDS, decision=decision, **OPTIONS)
    pars = [c2t_env.parallel_env("grid_3x4", decision=decision, seed=s, **OPTIONS) for s in SEEDS]
    obs = vec.reset()
    for b, par in enumerate(pars):
        o, _ = par.reset()
        assert np.array_equal(obs[b], np.stack([o[a] for a in par.possible_agents]))
    rng = np.random.default_rng(2)
    steps = 0
    finished = np.zeros(len(SEEDS), dtype=int)
    while finished.min() < 1:
        actions = rng.integers(0, vec.n_actions, size=(vec.num_envs, vec.n_agents))
        out = vec.step(actions)
        for b, par in enumerate(pars):
            acting = par.acting
            o, r, _, trunc, info = par.step(
                {a: int(actions[b, k]) for k, a in enumerate(par.possible_agents) if acting[k]}
            )
            agents = par.possible_agents
            assert np.array_equal(out.observation[b], np.stack([o[a] for a in agents]))
            assert np.array_equal(out.reward[b], np.array([r[a] for a in agents]))
            assert np.array_equal(out.acting[b], np.array([info[a]["acting"] for a in agents]))
            assert bool(out.truncated[b]) == trunc[agents[0]]
            if trunc[agents[0]]:
                assert vec.episode_metrics(b)["att"] == par.episode_metrics()["att"]
        steps += 1
        if out.truncated.any():  # copies may end at different steps: restart the ended ones
            ended = out.truncated
            finished += ended
            obs = vec.reset(mask=ended)
            for b in np.flatnonzero(ended):
                o, _ = pars[b].reset()
                assert np.array_equal(obs[b], np.stack([o[a] for a in pars[b].possible_agents]))
    assert steps >= 19


def test_a_partial_reset_restarts_only_the_copies_asked_for():
    vec = VectorTrafficEnv("grid_3x4", 2, seeds=(0, 1), decision="fixed", horizon=300.0)
    for _ in range(3):
        vec.step(np.zeros((2, vec.n_agents), dtype=np.int64))
    before = vec.batch.steps.copy()
    vec.reset(seeds=[5], mask=np.array([False, True]))
    assert vec.batch.steps.tolist() == [before[0], 0]
    assert vec.batch.seeds == [0, 5]


def test_vector_env_errors():
    vec = VectorTrafficEnv("grid_3x4", 2, decision="fixed", horizon=60.0)
    with pytest.raises(ConfigError, match=r"actions must have shape \(2, 12\)"):
        vec.step(np.zeros((1, 12), dtype=np.int64))
    bad = np.zeros((2, 12), dtype=np.int64)
    bad[1, 3] = 4
    with pytest.raises(
        ConfigError, match=r"action 4 of agent tls_3 \(copy 1\) is outside Discrete\(4\)"
    ):
        vec.step(bad)
    vec.step(np.zeros((2, 12), dtype=np.int64))
    vec.step(np.zeros((2, 12), dtype=np.int64))
    with pytest.raises(ConfigError, match="episode has ended"):
        vec.step(np.zeros((2, 12), dtype=np.int64))
    with pytest.raises(ConfigError, match="num_envs"):
        VectorTrafficEnv("grid_3x4", 0)
    with pytest.raises(ConfigError, match="as many seeds"):
        VectorTrafficEnv("grid_3x4", 2, seeds=[1])
