"""The PettingZoo ``ParallelEnv``: one agent per traffic-light controller (TLC).

``traffic_v0``: agents ``tls_0 .. tls_{n-1}``, one per signalised intersection in roadnet order.

Decisions (``decision=``):

* ``"phase_switch"`` (default, the paper's protocol): an agent acts at time 0 and then whenever
  its green time is over. Its action is the green phase to run next; a change inserts yellow and
  all-red first, so after a switch its next decision comes ``yellow + all_red + delta_time``
  seconds later, after a keep ``delta_time`` seconds later. Each ``step()`` advances to the next
  time any agent acts. Every step returns observations, rewards and infos for *all* agents;
  ``infos[agent]["acting"]`` is 1 for the agents that act at the returned time and 0 for the
  others. Actions of agents that are not acting are ignored, and their reward is 0: an agent's
  reward for an interval is paid at its next decision point.
* ``"fixed"``: every agent acts every ``delta_time`` seconds; a change's yellow and all-red are
  taken out of the new phase's green.

Protocols (``protocol=``, :mod:`c2t_env.protocols`): ``"default"``, or ``"llmlight"``, LLMLight's
evaluation code: 30 s fixed decisions with the 5 s yellow inside, lane changing, and its AQL/AWT
sampled after every step (``episode_metrics()`` then gives LLMLight's ATT, AQL and AWT).

Actions (``action_mode=``): ``"phase"`` (default, ``Discrete(n_green_phases)``: the phase to run)
or ``"keep_switch"`` (``Discrete(2)``: 0 keeps the phase, 1 switches to the next one in order).

Observations, rewards: see :mod:`c2t_env.observations` and :mod:`c2t_env.rewards`.
``state()`` is the concatenation of all agents' observations (for a centralised critic).
``records()`` gives each agent's intersection record (dtype
:data:`c2t_env.metrics.RECORD_DTYPE`) of its last decision interval: the contract that the reward
layer (``c2t_reward``) reads. Episodes end by truncation at ``horizon`` seconds.

Version history:
    v0: first version.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv
from pettingzoo.utils import parallel_to_aec, wrappers

from c2t_env.engine import Engine, SignalTiming, timing_preset
from c2t_env.errors import ConfigError
from c2t_env.layout import SignalLayout
from c2t_env.metrics import (
    RECORD_DTYPE,
    TTC_CAP,
    EpisodeRecorder,
    intersection_records,
    network_metrics,
)
from c2t_env.observations import make_observation
from c2t_env.protocols import get_protocol
from c2t_env.rewards import make_reward
from c2t_env.scenarios import get_scenario
from c2t_env.scenarios.network import Scenario

ENV_NAME = "traffic_v0"

#: Keys of every agent's info dict (fixed from ``reset()`` on, all numeric).
INFO_KEYS = (
    "intersection",
    "acting",
    "time",
    "queue",
    "pressure",
    "delay",
    "throughput",
    "ttc_p10",
    "harsh_brakes",
    "red_light_risk",
)


class TrafficParallelEnv(ParallelEnv, EzPickle):
    """Multi-agent traffic-signal control on a CityFlow-format scenario.

    Args:
        scenario: A built-in or dataset name, a ``(roadnet_path, flow_path)`` pair, or a
            :class:`~c2t_env.scenarios.network.Scenario`.
        delta_time: Green seconds between two decisions of an agent.
        yellow: Yellow seconds on a phase change (default from ``timing``).
        all_red: All-red seconds after the yellow (default from ``timing``).
        timing: Timing preset, ``paper`` (3 s yellow, 2 s all-red) or ``llmlight`` (5 s, 0 s).
        dt: Simulation step (s).
        horizon: Episode length (s); episodes end by truncation.
        observation: Observation name (``pressure_queue``, ``lane_counts``) or class.
        reward: Reward name (``pressure``, ``queue``, ``waiting``, ``delay``,
            ``pressure_delay``) or a callable ``(prev_records, records) -> float64[n_agents]``.
        reward_kwargs: Keyword arguments bound to the reward function.
        action_mode: ``phase`` or ``keep_switch``.
        decision: ``phase_switch`` or ``fixed`` (see the module docstring).
        phase_set: Green phases (see :class:`~c2t_env.engine.Engine`).
        protocol: ``default`` or ``llmlight`` (see the module docstring); ``llmlight`` fixes the
            timing (30/5/0 s) and the decisions (``fixed``), and turns lane changing on.
        lane_change: Vehicles change lanes (default: the protocol's, off for ``default``).
        render_mode: ``None``, ``rgb_array`` or ``human``.
        seed: Default seed used by ``reset()`` when it is given none.
    """

    metadata = {  # noqa: RUF012 - PettingZoo reads this class attribute
        "name": ENV_NAME,
        "render_modes": ["rgb_array", "human"],
        "is_parallelizable": True,
        "render_fps": 4,
    }

    def __init__(
        self,
        scenario: str | tuple[str, str] | Scenario = "grid_3x4",
        *,
        delta_time: float = 30.0,
        yellow: float | None = None,
        all_red: float | None = None,
        timing: str = "paper",
        dt: float = 1.0,
        horizon: float = 3600.0,
        observation: Any = "pressure_queue",
        reward: Any = "pressure",
        reward_kwargs: dict | None = None,
        action_mode: str = "phase",
        decision: str | None = None,
        phase_set: str = "auto",
        protocol: str = "default",
        lane_change: bool | None = None,
        render_mode: str | None = None,
        seed: int | None = None,
    ) -> None:
        EzPickle.__init__(
            self,
            scenario=scenario,
            delta_time=delta_time,
            yellow=yellow,
            all_red=all_red,
            timing=timing,
            dt=dt,
            horizon=horizon,
            observation=observation,
            reward=reward,
            reward_kwargs=reward_kwargs,
            action_mode=action_mode,
            decision=decision,
            phase_set=phase_set,
            protocol=protocol,
            lane_change=lane_change,
            render_mode=render_mode,
            seed=seed,
        )
        self.protocol = get_protocol(protocol)
        if self.protocol.name == "llmlight":
            decision, delta_time, yellow, all_red = _llmlight_options(
                self.protocol, decision, delta_time, yellow, all_red, timing
            )
        decision = decision or "phase_switch"
        if action_mode not in ("phase", "keep_switch"):
            raise ConfigError(f"action_mode must be 'phase' or 'keep_switch', got {action_mode!r}")
        if decision not in ("phase_switch", "fixed"):
            raise ConfigError(f"decision must be 'phase_switch' or 'fixed', got {decision!r}")
        if render_mode not in (None, "rgb_array", "human"):
            raise ConfigError(
                f"render_mode must be None, 'rgb_array' or 'human', got {render_mode!r}"
            )
        if not horizon > 0:
            raise ConfigError(f"horizon must be > 0 s, got {horizon}")
        preset = timing_preset(timing)
        self.timing = SignalTiming(
            green=float(delta_time),
            yellow=preset.yellow if yellow is None else float(yellow),
            all_red=preset.all_red if all_red is None else float(all_red),
        )
        if decision == "fixed" and self.timing.change_time >= self.timing.green:
            raise ConfigError(
                f"decision='fixed' needs delta_time ({delta_time} s) longer than yellow + all-red "
                f"({self.timing.change_time} s)"
            )
        self.scenario = scenario if isinstance(scenario, Scenario) else get_scenario(scenario)
        self.lane_change = self.protocol.lane_change if lane_change is None else bool(lane_change)
        self.engine = Engine(
            self.scenario,
            dt=dt,
            seed=seed or 0,
            timing=self.timing,
            phase_set=phase_set,
            horizon=horizon,
            lane_change=self.lane_change,
        )
        self.horizon = float(horizon)
        self.action_mode = action_mode
        self.decision = decision
        self.render_mode = render_mode
        self._default_seed = seed
        self.layout = SignalLayout.build(self.scenario.network, self.engine.signal_intersections)
        self._observe = make_observation(observation, self.engine, self.layout)
        self._reward_fn = make_reward(reward, **(reward_kwargs or {}))
        n = self.engine.n_signals
        if n == 0:
            raise ConfigError(f"scenario {self.scenario.name!r} has no signalised intersection")
        self.possible_agents = [f"tls_{k}" for k in range(n)]
        self.agents: list[str] = []
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        obs_space = self._observe.space()
        self._obs_spaces = {a: obs_space for a in self.possible_agents}
        if action_mode == "phase":
            self._act_spaces = {
                a: spaces.Discrete(int(self.engine.n_green_phases[k]))
                for a, k in self._index.items()
            }
        else:
            self._act_spaces = {a: spaces.Discrete(2) for a in self.possible_agents}
        self.state_space = spaces.Box(
            float(obs_space.low.min()),
            float(obs_space.high.max()),
            shape=(n * obs_space.shape[0],),
            dtype=np.float32,
        )
        self._records = np.zeros(n, dtype=RECORD_DTYPE)
        self._next_decision = np.zeros(n, dtype=np.int64)
        self._acting = np.ones(n, dtype=bool)
        self._obs = np.zeros((n, obs_space.shape[0]), dtype=np.float32)
        self._recorder: EpisodeRecorder | None = None
        self._renderer = None

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        """The observation space of ``agent`` (the same object on every call)."""
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        """The action space of ``agent`` (the same object on every call)."""
        return self._act_spaces[agent]

    # ------------------------------------------------------------------ API
    def intersection_id(self, agent: str) -> str:
        """The roadnet id of ``agent``'s intersection."""
        return self.engine.signal_ids[self._agent_index(agent)]

    def _agent_index(self, agent: str) -> int:
        try:
            return self._index[agent]
        except KeyError:
            raise ConfigError(
                f"unknown agent {agent!r}; agents are tls_0..tls_{len(self._index) - 1}"
            ) from None

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start an episode. Returns ``(observations, infos)``."""
        if seed is None:
            seed = self._default_seed if self._default_seed is not None else self.engine.seed
        self.engine.reset(int(seed))
        self.agents = self.possible_agents[:]
        self._next_decision[:] = 0
        self._acting[:] = True
        self.engine.begin_interval()
        self._records = intersection_records(self.engine, self.layout)
        self._recorder = EpisodeRecorder(
            self.engine, self.layout, wait_scope=self.protocol.wait_scope
        )
        if not self.protocol.sample_every_interval:  # the default samples the decision at t=0
            self._recorder.sample(self.engine)
        self._obs = self._observe(self.engine)
        zeros = np.zeros(len(self.possible_agents))
        return self._obs_dict(), self._info_dict(zeros)

    def step(self, actions: dict[str, Any]):
        """Apply the acting agents' actions and advance to the next decision point.

        Returns:
            ``(observations, rewards, terminations, truncations, infos)`` for all agents.
        """
        if not self.agents:
            raise ConfigError("step() called on an ended episode: call reset() first")
        engine = self.engine
        n = engine.n_signals
        now = engine.steps
        request = np.full(n, -1, dtype=np.int64)
        for agent, action in actions.items():
            k = self._agent_index(agent)
            if not self._acting[k]:
                continue
            a = self._check_action(agent, action)
            if self.action_mode == "phase":
                request[k] = a
            else:
                target = int(engine.state.signal_target[k])
                request[k] = target if a == 0 else (target + 1) % int(engine.n_green_phases[k])
        acting = self._acting
        # an acting agent that sent no action keeps its phase
        keep = acting & (request < 0)
        request[keep] = engine.state.signal_target[keep]
        switched = engine.set_phases(np.where(acting, request, -1))
        green = round(self.timing.green / engine.dt)
        change = round(self.timing.change_time / engine.dt)
        if self.decision == "phase_switch":
            self._next_decision[acting] = now + green
            if now > 0:
                self._next_decision[acting & switched] += change
        else:
            self._next_decision[:] = now + green
        end = round(self.horizon / engine.dt)
        target = min(int(self._next_decision.min()), end)
        engine.run_steps(max(target - now, 1))

        self._acting = self._next_decision <= engine.steps
        records = intersection_records(engine, self.layout)
        rewards = np.zeros(n)
        if self._acting.any():
            idx = np.flatnonzero(self._acting)
            rewards[idx] = np.asarray(
                self._reward_fn(self._records[idx], records[idx]), dtype=np.float64
            )
            self._records[idx] = records[idx]
            engine.begin_interval(self._acting)
        self._recorder.sample(engine)
        self._obs = self._observe(engine)
        truncated = engine.steps >= end
        obs = self._obs_dict()
        infos = self._info_dict(rewards)
        rew = {a: float(rewards[k]) for a, k in self._index.items()}
        terms = dict.fromkeys(self.possible_agents, False)
        truncs = dict.fromkeys(self.possible_agents, bool(truncated))
        if truncated:
            self.agents = []
        return obs, rew, terms, truncs, infos

    def _check_action(self, agent: str, action: Any) -> int:
        space = self._act_spaces[agent]
        try:
            a = int(np.asarray(action).reshape(()))
        except (TypeError, ValueError):
            raise ConfigError(f"action for {agent} must be an integer, got {action!r}") from None
        if not 0 <= a < space.n:
            raise ConfigError(f"action {a} for {agent} is outside Discrete({space.n})")
        return a

    def _obs_dict(self) -> dict[str, np.ndarray]:
        return {a: self._obs[k] for a, k in self._index.items()}

    def _info_dict(self, rewards: np.ndarray) -> dict[str, dict[str, float]]:
        rec = self._records
        ttc = np.nan_to_num(rec["ttc_p10"], nan=TTC_CAP)
        infos = {}
        for a, k in self._index.items():
            infos[a] = {
                "intersection": float(self.engine.signal_intersections[k]),
                "acting": float(self._acting[k]),
                "time": self.engine.time,
                "queue": float(rec["queue"][k].sum()),
                "pressure": float(rec["incoming"][k] - rec["outgoing"][k]),
                "delay": float(rec["delay"][k]),
                "throughput": float(rec["throughput"][k]),
                "ttc_p10": float(ttc[k]),
                "harsh_brakes": float(rec["harsh_brakes"][k]),
                "red_light_risk": float(rec["red_light_risk"][k]),
            }
        return infos

    def state(self) -> np.ndarray:
        """Global state for a centralised critic: all observations concatenated (float32)."""
        return self._obs.reshape(-1).copy()

    def records(self) -> np.ndarray:
        """Each agent's intersection record of its last decision interval (a copy).

        Row ``k`` belongs to agent ``tls_k``; dtype :data:`c2t_env.metrics.RECORD_DTYPE`.
        """
        return self._records.copy()

    @property
    def acting(self) -> np.ndarray:
        """Which agents act at the current time (``bool[n_agents]``)."""
        return self._acting.copy()

    def episode_metrics(self) -> dict[str, float]:
        """Network metrics of the episode so far (ATT, AQL, AWT, TTC, harsh brakes, ...)."""
        return network_metrics(self.engine, self._recorder)

    # ------------------------------------------------------------------ render
    def render(self):
        """``rgb_array``: an ``uint8[H, W, 3]`` frame; ``human``: a window where possible."""
        if self.render_mode is None:
            warnings.warn(
                "render() called without render_mode; pass render_mode='rgb_array'", stacklevel=2
            )
            return None
        from c2t_env.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.engine, self.layout)
        frame = self._renderer.frame(self.engine)
        if self.render_mode == "rgb_array":
            return frame
        if not os.environ.get("DISPLAY") and os.name != "nt":
            warnings.warn(
                "render_mode='human' needs a display (DISPLAY is not set); "
                "use render_mode='rgb_array' or `c2t render --out run.gif`",
                stacklevel=2,
            )
            return None
        self._renderer.show(frame)
        return None

    def close(self) -> None:
        """Release the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __repr__(self) -> str:
        return f"TrafficParallelEnv({self.scenario.name!r}, agents={len(self.possible_agents)})"


def _llmlight_options(protocol, decision, delta_time, yellow, all_red, timing):
    """The env options LLMLight's protocol fixes, or a ConfigError naming the one in the way."""
    t = protocol.timing
    clashes = [
        f"{name}={value!r}"
        for name, value, ok in (
            ("decision", decision, decision in (None, "fixed")),
            ("delta_time", delta_time, float(delta_time) == t.green),
            ("yellow", yellow, yellow is None or float(yellow) == t.yellow),
            ("all_red", all_red, all_red is None or float(all_red) == t.all_red),
            ("timing", timing, timing in ("paper", "llmlight")),
        )
        if not ok
    ]
    if clashes:
        raise ConfigError(
            f"protocol='llmlight' fixes decision='fixed', delta_time={t.green:g}, yellow="
            f"{t.yellow:g}, all_red={t.all_red:g}; got {', '.join(clashes)}"
        )
    return "fixed", t.green, t.yellow, t.all_red


def parallel_env(scenario: Any = "grid_3x4", **options: Any) -> TrafficParallelEnv:
    """The native ``ParallelEnv`` (see :class:`TrafficParallelEnv` for the options)."""
    return TrafficParallelEnv(scenario, **options)


def raw_env(scenario: Any = "grid_3x4", **options: Any):
    """The AEC form without PettingZoo's checking wrappers."""
    return parallel_to_aec(parallel_env(scenario, **options))


def env(scenario: Any = "grid_3x4", **options: Any):
    """The AEC form (``parallel_to_aec``) with PettingZoo's order-enforcing wrapper."""
    return wrappers.OrderEnforcingWrapper(raw_env(scenario, **options))


__all__ = [
    "ENV_NAME",
    "INFO_KEYS",
    "TrafficParallelEnv",
    "env",
    "parallel_env",
    "raw_env",
]
