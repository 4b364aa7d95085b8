"""Roll out episodes on the C2T engine and fill an observation buffer (paper Algorithm 1).

This is the only module of :mod:`c2t_reward` that imports :mod:`c2t_env`, and only inside
:func:`collect`: the rest of the reward layer reads record arrays and works with any env.

At every decision point of a signal (``c2t_env.controllers.run_controller``'s ``on_decision``),
the record of that signal over the interval since its previous decision is stored with its
caption, episode, junction (signal index) and time, and the signal's interval statistics are
reset. The first decision of an episode (time 0) closes an empty interval and is not stored;
the interval still open when the episode ends is not stored either (it ended at no decision).
Each record is taken right after the decision's phase request: ``phase``/``elapsed``/
``changing`` and the instantaneous slots (queues, pressure, nearest vehicle) describe the
junction at that moment, the interval slots (delay, throughput, TTC, harsh brakes, red-light
risk) the interval that just ended.

Episode ``k`` (0-based) resets the engine with seed ``seed + k`` (the engine's only random
draw is a vehicle's first lane); the ``random`` controller is seeded with ``seed + k`` too.
The demand of a scenario is the same in every episode.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Callable
from importlib import metadata as _importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np

from c2t_reward.captions import SCHEMA_HASH, SCHEMA_VERSION
from c2t_reward.pairs import BUFFER_FORMAT, ObservationBuffer
from c2t_reward.records import RewardError

#: Controllers :func:`collect` can roll out.
COLLECT_CONTROLLERS: tuple[str, ...] = ("random", "fixedtime", "maxpressure")


class CollectError(RewardError):
    """A collection option is invalid (bad scenario, controller, episodes, seconds)."""


def env_user_errors() -> tuple[type[BaseException], ...]:
    """The env's user-error classes (``c2t_env.errors.C2TError``), or ``()`` without the env."""
    try:
        from c2t_env.errors import C2TError
    except ImportError:  # the reward layer works without c2t_env
        return ()
    return (C2TError,)


def c2t_version() -> str:
    """The installed c2t package version (``unknown`` when not installed)."""
    try:
        return _importlib_metadata.version("c2t")
    except _importlib_metadata.PackageNotFoundError:
        return "unknown"


def _looks_like_path(controller: str) -> bool:
    return (
        os.sep in controller
        or "/" in controller
        or controller.endswith((".pt", ".pth", ".ckpt"))
        or Path(controller).exists()
    )


def collect(
    scenario: str | Any,
    controller: str = "maxpressure",
    episodes: int = 1,
    seed: int = 0,
    seconds: float = 3600.0,
    *,
    dt: float = 1.0,
    engine_options: dict[str, Any] | None = None,
    progress: bool | Callable[[float], None] = False,
) -> ObservationBuffer:
    """Roll out ``episodes`` episodes and return the observation buffer.

    Args:
        scenario: A scenario name (built-in or dataset under ``C2T_DATA_DIR``), a
            ``(roadnet, flow)`` path pair or a ``c2t_env`` ``Scenario``.
        controller: ``random``, ``fixedtime`` or ``maxpressure``. A policy checkpoint comes
            with the recipes (issue 6).
        episodes: Number of episodes (>= 1).
        seed: Seed of episode 0; episode ``k`` uses ``seed + k``.
        seconds: Simulated seconds per episode (> 0).
        dt: Engine step (s).
        engine_options: Extra ``c2t_env.engine.Engine`` keyword arguments (``timing``,
            ``phase_set``, ...).
        progress: ``True`` for a tqdm bar on stderr, or a callable given the simulated seconds
            of each step.

    Returns:
        The buffer, with metadata: scenario, controller, episodes, seconds, dt, seeds, number
        and ids of signals, schema version and hash, c2t version, creation time (UTC).

    Raises:
        CollectError: For an invalid option, unknown scenario or controller, or a scenario
            error of the env (the env's message is kept).
    """
    from c2t_env.controllers import make_controller, run_controller
    from c2t_env.engine import Engine
    from c2t_env.errors import C2TError
    from c2t_env.metrics import intersection_records
    from c2t_env.scenarios import get_scenario

    if not isinstance(controller, str):
        raise CollectError(f"controller: expected a name, got {type(controller).__name__}")
    if controller.lower() not in COLLECT_CONTROLLERS:
        if _looks_like_path(controller):
            raise CollectError(
                f"controller {controller!r}: collecting with a policy checkpoint comes with the "
                f"recipes (issue 6); use one of {', '.join(COLLECT_CONTROLLERS)} for now"
            )
        raise CollectError(
            f"unknown controller {controller!r}; valid: {', '.join(COLLECT_CONTROLLERS)}"
        )
    if not (isinstance(episodes, int | np.integer) and episodes >= 1):
        raise CollectError(f"episodes: expected an integer >= 1, got {episodes!r}")
    if not (isinstance(seconds, int | float) and seconds > 0):
        raise CollectError(f"seconds: expected a number > 0, got {seconds!r}")
    try:
        scen = get_scenario(scenario)
        engine = Engine(scen, dt=dt, seed=int(seed), **(engine_options or {}))
    except C2TError as exc:
        raise CollectError(str(exc)) from None

    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=float(seconds) * episodes, unit="sim s", desc="collect", leave=False)
        step_progress: Callable[[float], None] | None = bar.update
    else:
        step_progress = progress or None

    parts: list[np.ndarray] = []
    episode_ids: list[np.ndarray] = []
    seeds = [int(seed) + k for k in range(int(episodes))]
    layout = None
    try:
        for k, episode_seed in enumerate(seeds):
            engine.reset(seed=episode_seed)
            engine.begin_interval()
            kwargs = {"seed": episode_seed} if controller.lower() == "random" else {}
            ctl = make_controller(controller, **kwargs)
            if layout is None:
                from c2t_env.layout import SignalLayout

                layout = SignalLayout.build(engine.network, engine.signal_intersections)
            interval_start = np.full(engine.n_signals, engine.time)

            def on_decision(
                eng: Any, due: np.ndarray, k: int = k, start=interval_start, layout=layout
            ) -> None:
                closed = due & (eng.time > start)
                if closed.any():
                    rec = intersection_records(eng, layout)[closed]
                    parts.append(rec)
                    episode_ids.append(np.full(len(rec), k, dtype=np.int32))
                eng.begin_interval(due)
                start[due] = eng.time

            run_controller(
                engine, ctl, float(seconds), on_decision=on_decision, progress=step_progress
            )
    except C2TError as exc:
        raise CollectError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()

    if parts:
        records = np.concatenate(parts)
        episode_arr = np.concatenate(episode_ids)
    else:
        records = intersection_records(engine, layout)[:0]
        episode_arr = np.zeros(0, dtype=np.int32)
    meta = {
        "format": BUFFER_FORMAT,
        "scenario": scen.name if hasattr(scen, "name") else str(scenario),
        "controller": controller.lower(),
        "episodes": int(episodes),
        "seconds": float(seconds),
        "dt": float(dt),
        "seed": int(seed),
        "seeds": seeds,
        "n_signals": int(engine.n_signals),
        "signal_ids": [str(s) for s in engine.signal_ids],
        "engine_options": {k: repr(v) for k, v in (engine_options or {}).items()},
        "env": "c2t_env",
        "schema_version": SCHEMA_VERSION,
        "schema_hash": SCHEMA_HASH,
        "c2t_version": c2t_version(),
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    return ObservationBuffer.from_records(records, episode_arr, meta)


__all__ = ["COLLECT_CONTROLLERS", "CollectError", "c2t_version", "collect", "env_user_errors"]
