"""Reward functions of the traffic env, in a registry selectable by name.

A reward function is pure: ``reward(prev, curr) -> float64[n_agents]`` where ``prev`` and ``curr``
are the agents' intersection records (dtype :data:`c2t_env.metrics.RECORD_DTYPE`) at the
agent's previous and current decision points; ``curr``'s interval statistics (delay, throughput,
TTC, harsh brakes) cover the time between the two. It must not change its inputs or the env.

* ``pressure``: the paper's eq. 1, minus the sum over approaches of incoming minus outgoing
  vehicles: ``-(incoming - outgoing)`` at the current decision point.
* ``queue``: minus the stopped vehicles on the incoming lanes.
* ``queue_pressure``: minus the absolute difference between the stopped vehicles on the incoming
  and on the outgoing lanes: the ``pressure`` reward of LLMTSCS's MPLight and PressLight
  (``Intersection.get_reward`` in usail-hkust/LLMTSCS ``utils/cityflow_env.py``).
* ``waiting``: minus the summed current waiting time (s) of the stopped vehicles on the incoming
  lanes, in minutes.
* ``delay``: minus the average delay (s) per vehicle present over the interval.
* ``pressure_delay``: the paper's TLC reward, ``-pressure - lambda * delay`` (``delay_weight``,
  default 0.1).

A callable with the same signature works too.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np

from c2t_env.errors import ConfigError

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def pressure_reward(prev: np.ndarray, curr: np.ndarray) -> np.ndarray:
    """Paper eq. 1: ``-(incoming - outgoing)`` vehicles at the intersection."""
    return -(curr["incoming"] - curr["outgoing"]).astype(np.float64)


def queue_reward(prev: np.ndarray, curr: np.ndarray) -> np.ndarray:
    """Minus the stopped vehicles on the incoming lanes."""
    return -curr["queue"].sum(axis=1).astype(np.float64)


def queue_pressure_reward(prev: np.ndarray, curr: np.ndarray) -> np.ndarray:
    """Minus ``|stopped on the incoming lanes - stopped on the outgoing lanes|``."""
    return -np.abs(curr["queue"].sum(axis=1) - curr["outgoing_queue"]).astype(np.float64)


def waiting_reward(prev: np.ndarray, curr: np.ndarray) -> np.ndarray:
    """Minus the summed current waiting time on the incoming lanes, in minutes."""
    return -curr["waiting_time"].astype(np.float64) / 60.0


def delay_reward(prev: np.ndarray, curr: np.ndarray) -> np.ndarray:
    """Minus the average delay per vehicle present over the interval (s)."""
    return -curr["delay"].astype(np.float64)


def pressure_delay_reward(
    prev: np.ndarray, curr: np.ndarray, delay_weight: float = 0.1
) -> np.ndarray:
    """The paper's TLC reward: ``-pressure - delay_weight * delay``."""
    return pressure_reward(prev, curr) - delay_weight * curr["delay"].astype(np.float64)


REWARDS: dict[str, Callable[..., np.ndarray]] = {
    "pressure": pressure_reward,
    "queue": queue_reward,
    "queue_pressure": queue_pressure_reward,
    "waiting": waiting_reward,
    "delay": delay_reward,
    "pressure_delay": pressure_delay_reward,
}


def make_reward(spec: str | RewardFn, **kwargs) -> RewardFn:
    """The reward function named (or given by) ``spec``, with keyword parameters bound."""
    if isinstance(spec, str):
        try:
            fn = REWARDS[spec]
        except KeyError:
            valid = ", ".join(sorted(REWARDS))
            raise ConfigError(f"unknown reward {spec!r}; valid: {valid}") from None
        return partial(fn, **kwargs) if kwargs else fn
    if callable(spec):
        return partial(spec, **kwargs) if kwargs else spec
    raise ConfigError(f"reward must be a name or a callable, got {spec!r}")
