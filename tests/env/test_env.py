"""The PettingZoo ParallelEnv: ecosystem checkers plus what they miss."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test
from pettingzoo.utils import aec_to_parallel, parallel_to_aec

import c2t_env
from c2t_env import traffic_v1
from c2t_env.errors import ConfigError
from c2t_env.metrics import RECORD_DTYPE
from c2t_env.parallel import INFO_KEYS, TrafficParallelEnv

SHORT = {"horizon": 600.0}


def _rollout(env, seed: int, n_steps: int, action_seed: int = 0):
    """Observations, rewards and infos of a seeded random-action rollout."""
    rng = np.random.default_rng(action_seed)
    obs, infos = env.reset(seed=seed)
    trace = [({a: o.copy() for a, o in obs.items()}, None, infos)]
    for _ in range(n_steps):
        if not env.agents:
            break
        actions = {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}
        obs, rew, _, _, infos = env.step(actions)
        trace.append(({a: o.copy() for a, o in obs.items()}, rew, infos))
    return trace


def _assert_same(trace_a, trace_b):
    assert len(trace_a) == len(trace_b)
    for (oa, ra, ia), (ob, rb, ib) in zip(trace_a, trace_b, strict=True):
        for agent in oa:
            assert np.array_equal(oa[agent], ob[agent])
        assert ra == rb
        assert ia == ib


@pytest.fixture(scope="module")
def env() -> TrafficParallelEnv:
    return c2t_env.parallel_env("grid_3x4", **SHORT)


def test_parallel_api(env):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=200)


def test_aec_api():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        api_test(parallel_to_aec(c2t_env.parallel_env("grid_3x4", **SHORT)), num_cycles=100)


def test_module_style_access():
    par = traffic_v1.parallel_env("grid_3x4", **SHORT)
    assert par.metadata["name"] == "traffic_v1"
    aec = traffic_v1.env("grid_3x4", **SHORT)
    aec.reset(seed=0)
    assert aec.agents == par.possible_agents


def test_package_functions_work_on_every_call():
    # importing the submodule behind c2t_env.env() must not replace the function on the package
    for _ in range(2):
        aec = c2t_env.env("grid_3x4", **SHORT)
        par = c2t_env.parallel_env("grid_3x4", **SHORT)
    assert callable(c2t_env.env) and callable(c2t_env.parallel_env)
    aec.reset(seed=0)
    assert aec.agents == par.possible_agents


def test_aec_loop_keeps_the_traffic_methods():
    """PettingZoo's AEC loop, as outside code writes it, then the env's own metrics."""
    aec = c2t_env.env("grid_3x4", **SHORT)
    par = c2t_env.parallel_env("grid_3x4", **SHORT)
    aec.reset(seed=0)
    par.reset(seed=0)
    pending: dict[str, int] = {}
    for agent in aec.agent_iter():
        _, _, term, trunc, _ = aec.last()
        action = None if term or trunc else int(aec.action_space(agent).n - 1)
        aec.step(action)
        if action is not None:
            pending[agent] = action
            if len(pending) == len(par.agents):
                par.step(pending)
                pending = {}
    assert aec.episode_metrics() == par.episode_metrics()
    assert aec.episode_metrics()["att"] > 0
    assert aec.records().dtype == RECORD_DTYPE
    assert aec.intersection_id("tls_0") == par.intersection_id("tls_0")
    assert aec.acting.shape == (len(par.possible_agents),)


def test_space_dicts_for_marl_code(env):
    assert set(env.observation_spaces) == set(env.action_spaces) == set(env.possible_agents)
    for agent in env.possible_agents:
        assert env.observation_spaces[agent] is env.observation_space(agent)
        assert env.action_spaces[agent] is env.action_space(agent)


def test_supersuit_vector_envs():
    """SuperSuit's Markov vector env and its concatenation, as SB3-style code builds them."""
    import supersuit as ss

    par = c2t_env.parallel_env("grid_3x4", horizon=300.0)
    n = len(par.possible_agents)
    vec = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(par), 2, num_cpus=0, base_class="gymnasium"
    )
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2 * n, par.observation_space("tls_0").shape[0])
    for _ in range(3):
        obs, rew, *_ = vec.step(np.zeros(2 * n, dtype=np.int64))
    assert rew.shape == (2 * n,) and np.isfinite(rew).all()
    vec.close()


def test_reset_seed_drives_the_episode_with_demand_noise():
    def first_obs(env, seed):
        env.reset(seed=seed)
        return _rollout(env, seed, 6)

    plain = c2t_env.parallel_env("grid_3x4", **SHORT)
    # documented: without demand noise this grid's seeds give the same episode
    _assert_same(first_obs(plain, 0), first_obs(plain, 1))
    noisy = c2t_env.parallel_env("grid_3x4", demand_noise=15.0, **SHORT)
    a, b, again = first_obs(noisy, 0), first_obs(noisy, 1), first_obs(noisy, 0)
    _assert_same(a, again)
    with pytest.raises(AssertionError):
        _assert_same(a, b)
    with pytest.raises(ConfigError, match="demand_noise"):
        c2t_env.parallel_env("grid_3x4", demand_noise=-5.0)


def test_torchrl_specs():
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    with warnings.catch_warnings():
        # torchrl was tested with pettingzoo 1.24.3 and says so; harmless (STACK.md)
        warnings.filterwarnings("ignore", message=".*pettingzoo.*", category=UserWarning)
        tenv = PettingZooWrapper(
            c2t_env.parallel_env("grid_3x4", **SHORT),
            categorical_actions=True,
            use_mask=False,
            return_state=True,
        )
        assert set(tenv.group_map) == {"tls"}
        check_env_specs(tenv)
        td = tenv.rollout(20)
    assert td["next", "tls", "reward"].shape[:2] == (20, 12)
    assert td["next", "state"].shape == (20, tenv.observation_spec["state"].shape[-1])


def test_agents_and_spaces(env):
    assert env.possible_agents == [f"tls_{k}" for k in range(12)]
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert env.action_space(agent).n == 4
        assert env.intersection_id(agent).startswith("intersection_")
    with pytest.raises(ConfigError, match="unknown agent"):
        env.intersection_id("tls_99")


@pytest.mark.parametrize("decision", ["phase_switch", "fixed"])
@pytest.mark.parametrize(
    "observation",
    [
        "pressure_queue",
        "lane_counts",
        "phase_pressure",
        "movement_pressure",
        "efficient_pressure",
        "advanced_state",
        "lane_segments",
    ],
)
def test_observations_always_in_space(decision, observation):
    env = c2t_env.parallel_env("grid_3x4", decision=decision, observation=observation, **SHORT)
    for obs, _, infos in _rollout(env, seed=3, n_steps=500):
        for agent, o in obs.items():
            space = env.observation_space(agent)
            assert o.dtype == np.float32
            assert space.contains(o), (agent, o.min(), o.max())
            assert set(infos[agent]) == set(INFO_KEYS)
            assert all(isinstance(v, float) and np.isfinite(v) for v in infos[agent].values())
    state = env.state()
    assert state.dtype == np.float32
    assert env.state_space.contains(state)


def test_phase_pressure_features_are_maxpressures_phase_pressures():
    from c2t_env.controllers import MaxPressureController
    from c2t_env.observations import PHASE_SCALE

    env = c2t_env.parallel_env("grid_3x4", decision="fixed", observation="phase_pressure", **SHORT)
    env.reset(seed=1)
    mp = MaxPressureController()
    mp.reset(env.engine)
    base = c2t_env.parallel_env("grid_3x4", decision="fixed", **SHORT)
    base.reset(seed=1)
    saw_queue = False
    for _ in range(8):
        obs, *_ = env.step({a: 1 for a in env.agents})
        plain, *_ = base.step({a: 1 for a in base.agents})
        engine = env.engine
        pressures = mp.phase_pressures(engine)
        offsets = engine.signal_green_offsets
        for i, agent in enumerate(env.possible_agents):
            o = obs[agent]
            width = o.shape[0] - plain[agent].shape[0]
            assert width == 2 * int(engine.n_green_phases.max())
            np.testing.assert_array_equal(o[: plain[agent].shape[0]], plain[agent])
            n = int(engine.n_green_phases[i])
            got_p = o[plain[agent].shape[0] :][: width // 2][:n]
            want = np.clip(pressures[offsets[i] : offsets[i] + n] / PHASE_SCALE, -10, 10)
            np.testing.assert_allclose(got_p, want, rtol=1e-6, atol=1e-6)
            got_q = o[plain[agent].shape[0] :][width // 2 :]
            assert np.all(got_q >= 0) and np.all(got_q[n:] == 0)  # padding phases read 0
            saw_queue |= bool(got_q.sum() > 0) and engine.lane_waiting_counts().sum() > 0
    assert saw_queue


def test_determinism_two_envs_and_rereset():
    a = c2t_env.parallel_env("grid_3x4", **SHORT)
    b = c2t_env.parallel_env("grid_3x4", **SHORT)
    first = _rollout(a, seed=7, n_steps=200)
    _assert_same(first, _rollout(b, seed=7, n_steps=200))
    _assert_same(first, _rollout(a, seed=7, n_steps=200))  # the same env, reset again
    assert a.episode_metrics() == b.episode_metrics()


def test_pickle_round_trip(env):
    clone = pickle.loads(pickle.dumps(env))
    assert isinstance(clone, TrafficParallelEnv)
    assert clone.possible_agents == env.possible_agents
    _assert_same(_rollout(env, seed=1, n_steps=30), _rollout(clone, seed=1, n_steps=30))


def test_phase_switch_decision_times():
    env = c2t_env.parallel_env("grid_3x4", **SHORT)
    env.reset(seed=0)
    env.step({a: 0 for a in env.agents})  # a request at time 0 takes effect at once
    # at 30 s tls_0 switches, all others keep: tls_0 acts again after 3 + 2 + 30 s, others after 30
    actions = {a: 0 for a in env.agents}
    actions["tls_0"] = 2
    _, _, _, _, infos = env.step(actions)
    assert infos["tls_1"]["time"] == 60.0
    assert infos["tls_1"]["acting"] == 1.0 and infos["tls_0"]["acting"] == 0.0
    assert env.engine.signal_modes[0] == 0 and env.engine.current_phases[0] == 2
    # an action of a non-acting agent is ignored
    _, _, _, _, infos = env.step({a: 1 for a in env.agents})
    assert infos["tls_0"]["time"] == 65.0 and infos["tls_0"]["acting"] == 1.0
    assert env.engine.target_phases[0] == 2
    assert env.engine.target_phases[1] == 1  # tls_1 acted at 60 s and asked for phase 1


def test_fixed_decisions_every_delta():
    env = c2t_env.parallel_env("grid_3x4", decision="fixed", delta_time=20, **SHORT)
    env.reset(seed=0)
    times = []
    while env.agents:
        _, _, _, truncs, infos = env.step({a: 1 for a in env.agents})
        times.append(infos["tls_0"]["time"])
        assert all(info["acting"] == 1.0 for info in infos.values())
    assert times == [20.0 * (k + 1) for k in range(30)]
    assert all(truncs.values())


def test_keep_switch_mode():
    env = c2t_env.parallel_env("grid_3x4", action_mode="keep_switch", **SHORT)
    env.reset(seed=0)
    assert env.action_space("tls_0").n == 2
    env.step({a: 0 for a in env.agents})  # keep: phase 0 everywhere
    assert (env.engine.target_phases == 0).all()
    env.step({a: 1 for a in env.agents})  # switch: next phase in order
    assert (env.engine.target_phases == 1).all()


def test_bad_actions_raise(env):
    env.reset(seed=0)
    with pytest.raises(ConfigError, match="outside Discrete"):
        env.step({"tls_0": 7})
    with pytest.raises(ConfigError, match="must be an integer"):
        env.step({"tls_0": "north"})


def test_truncation_and_end():
    env = c2t_env.parallel_env("grid_3x4", horizon=120.0)
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, terms, truncs, _ = env.step({a: 0 for a in env.agents})
        steps += 1
    assert steps == 4 and all(truncs.values()) and not any(terms.values())
    assert env.engine.time == 120.0
    with pytest.raises(ConfigError, match="ended episode"):
        env.step({})


def test_records_contract_and_pressure_reward():
    env = c2t_env.parallel_env("grid_3x4", reward="pressure", **SHORT)
    env.reset(seed=0)
    rec = env.records()
    assert rec.dtype == RECORD_DTYPE and rec.shape == (12,)
    for _ in range(6):
        _, rew, _, _, infos = env.step({a: 1 for a in env.agents})
    rec = env.records()
    acting = [a for a in env.possible_agents if infos[a]["acting"]]
    assert acting
    for a in acting:
        k = int(a.split("_")[1])
        assert rew[a] == pytest.approx(-(rec["incoming"][k] - rec["outgoing"][k]))
        assert infos[a]["queue"] == pytest.approx(rec["queue"][k].sum())
    for a in set(env.possible_agents) - set(acting):
        assert rew[a] == 0.0


def test_reward_registry_and_callable():
    calls = []

    def custom(prev, curr):
        calls.append((prev.copy(), curr.copy()))
        return np.full(len(curr), 2.5)

    env = c2t_env.parallel_env("grid_3x4", reward=custom, decision="fixed", **SHORT)
    env.reset(seed=0)
    _, rew, _, _, _ = env.step({a: 0 for a in env.agents})
    assert set(rew.values()) == {2.5}
    assert calls[0][1]["time"][0] == 30.0 and calls[0][0]["time"][0] == 0.0
    for name in ("queue", "waiting", "delay", "pressure_delay"):
        e = c2t_env.parallel_env("grid_3x4", reward=name, decision="fixed", **SHORT)
        e.reset(seed=0)
        _, rew, _, _, _ = e.step({a: 0 for a in e.agents})
        assert all(np.isfinite(list(rew.values())))
        assert all(r <= 0 for r in rew.values()) or name == "pressure_delay"
    with pytest.raises(ConfigError, match="unknown reward"):
        c2t_env.parallel_env("grid_3x4", reward="speed")
    with pytest.raises(ConfigError, match="unknown observation"):
        c2t_env.parallel_env("grid_3x4", observation="camera")


def test_invalid_options():
    with pytest.raises(ConfigError, match="action_mode"):
        c2t_env.parallel_env("grid_3x4", action_mode="continuous")
    with pytest.raises(ConfigError, match="decision"):
        c2t_env.parallel_env("grid_3x4", decision="async")
    with pytest.raises(ConfigError, match="delta_time"):
        c2t_env.parallel_env("grid_3x4", decision="fixed", delta_time=4)
    with pytest.raises(ConfigError, match=r"unknown name .no_such_city"):
        c2t_env.parallel_env("no_such_city")


def test_episode_metrics_and_parallel_round_trip():
    env = aec_to_parallel(parallel_to_aec(c2t_env.parallel_env("grid_3x4", horizon=300.0)))
    env.reset(seed=0)
    while env.agents:
        env.step({a: env.action_space(a).sample() for a in env.agents})
    metrics = env.unwrapped.episode_metrics()
    for key in ("att", "aql", "awt", "ttc_p10", "ttc_p25", "harsh_brakes_per_km", "oscillation"):
        assert key in metrics
    assert metrics["emitted"] > 0 and 0.0 <= metrics["oscillation"] <= 1.0
    assert np.isfinite(metrics["aql"]) and np.isfinite(metrics["awt"])


def test_render_rgb_array_and_human_without_display(monkeypatch):
    env = c2t_env.parallel_env("grid_3x4", render_mode="rgb_array", horizon=120.0)
    env.reset(seed=0)
    env.step({a: 1 for a in env.agents})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something was drawn
    env.close()
    monkeypatch.delenv("DISPLAY", raising=False)
    human = c2t_env.parallel_env("grid_3x4", render_mode="human", horizon=120.0)
    human.reset(seed=0)
    with pytest.warns(UserWarning, match="needs a display"):
        assert human.render() is None
