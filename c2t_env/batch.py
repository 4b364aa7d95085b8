"""Several copies of one scenario stepped together, one numba call over all of them.

:class:`BatchedEngine` holds ``B`` :class:`~c2t_env.engine.Engine` copies of one scenario, each
with its own seed (its own first-lane draws, crossing priorities and state), sharing the
read-only layout. :meth:`BatchedEngine.run_steps` advances every copy with
:func:`c2t_env.core.kernels.simulate_batch`, which runs the single engine's own ``simulate`` on
each copy in a ``prange`` loop: the copies are spread over the cores, and copy ``b`` ends in
exactly the state a lone engine with its seed and phase requests would.

Example:
    >>> batch = BatchedEngine(get_scenario("jinan_1"), seeds=range(8))
    >>> batch.set_phases(np.zeros((8, batch.n_signals), dtype=np.int64))
    >>> batch.step(30)                 # 30 simulated seconds in all eight copies
    >>> [e.average_travel_time() for e in batch.engines]
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numba import typed

from c2t_env.core import kernels
from c2t_env.engine import Engine
from c2t_env.errors import ConfigError
from c2t_env.scenarios.network import Scenario


class BatchedEngine:
    """``B`` copies of one scenario, stepped by one kernel call.

    Args:
        scenario: The scenario every copy runs.
        seeds: One seed per copy (their number is ``B``).
        **options: The :class:`~c2t_env.engine.Engine` options shared by all copies (``dt``,
            ``timing``, ``phase_set``, ``horizon``, ``lane_change``, ...).

    Raises:
        ConfigError: Without any seed, or for an invalid engine option.
    """

    def __init__(self, scenario: Scenario, seeds: Iterable[int], **options) -> None:
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ConfigError("a BatchedEngine needs at least one seed (one copy)")
        first = Engine(scenario, seed=seeds[0], **options)
        self.engines: list[Engine] = [first, *(first.spawn(s) for s in seeds[1:])]
        self._take_state()

    def _take_state(self) -> None:
        # the kernels' view of the copies; rebuilt whenever a copy's arrays are replaced
        self._statics = typed.List([e.static for e in self.engines])
        self._dynamics = typed.List([e.state for e in self.engines])

    # ------------------------------------------------------------------ sizes
    @property
    def num_envs(self) -> int:
        """The number of copies ``B``."""
        return len(self.engines)

    @property
    def n_signals(self) -> int:
        """Signals per copy."""
        return self.engines[0].n_signals

    @property
    def n_green_phases(self) -> np.ndarray:
        """Green phases of each signal, ``int32[n_signals]`` (the same in every copy)."""
        return self.engines[0].n_green_phases

    @property
    def seeds(self) -> list[int]:
        """Each copy's seed."""
        return [e.seed for e in self.engines]

    @property
    def steps(self) -> np.ndarray:
        """Steps simulated since reset, per copy, ``int64[B]``."""
        return np.array([e.steps for e in self.engines], dtype=np.int64)

    # ------------------------------------------------------------------ control
    def reset(self, seeds: Iterable[int] | None = None) -> None:
        """Start every copy over (with new seeds, one per copy, if given)."""
        if seeds is None:
            for e in self.engines:
                e.reset()
        else:
            seeds = [int(s) for s in seeds]
            if len(seeds) != self.num_envs:
                raise ConfigError(f"reset needs {self.num_envs} seeds, got {len(seeds)}")
            for e, s in zip(self.engines, seeds, strict=True):
                e.reset(s)
        self._take_state()

    def reset_copy(self, b: int, seed: int | None = None) -> None:
        """Start copy ``b`` over alone (with a new seed, if given)."""
        self.reset_copies([b], None if seed is None else [seed])

    def reset_copies(self, copies: Iterable[int], seeds: Iterable[int] | None = None) -> None:
        """Start the given copies over (with new seeds, one per copy, if given)."""
        copies = [int(b) for b in copies]
        new = [None] * len(copies) if seeds is None else [int(s) for s in seeds]
        if len(new) != len(copies):
            raise ConfigError(f"reset_copies needs {len(copies)} seeds, got {len(new)}")
        for b, s in zip(copies, new, strict=True):
            self.engines[b].reset(s)
        self._take_state()

    def run_steps(self, n_steps: int | np.ndarray) -> None:
        """Advance copy ``b`` by ``n_steps[b]`` steps (or every copy by ``n_steps``)."""
        steps = np.broadcast_to(np.asarray(n_steps, dtype=np.int64), (self.num_envs,))
        grew = False
        for e, n in zip(self.engines, steps.tolist(), strict=True):
            grew |= e.ensure_horizon(n)
        if grew:
            self._take_state()
        kernels.simulate_batch(self._statics, self._dynamics, np.ascontiguousarray(steps))

    def step(self, seconds: float) -> None:
        """Advance every copy by ``seconds`` (a whole number of steps)."""
        self.run_steps(self.engines[0]._seconds_to_steps(seconds))

    def set_phases(self, phases: np.ndarray) -> np.ndarray:
        """Phase requests, ``[B, n_signals]`` (green-phase index, or -1 for none), as
        :meth:`Engine.set_phases` on each copy; returns where a change started, ``bool[B, n]``."""
        req = np.asarray(phases, dtype=np.int64)
        shape = (self.num_envs, self.n_signals)
        if req.shape != shape:
            raise ConfigError(f"set_phases needs phase indices of shape {shape}, got {req.shape}")
        bad = (req >= self.n_green_phases[None, :]) | (req < -1)
        if bad.any():
            b = int(np.argwhere(bad)[0][0])
            self.engines[b].set_phases(req[b])  # raises with the engine's message
        switched = np.zeros(shape, dtype=np.int8)
        kernels.request_phases_batch(self._statics, self._dynamics, req.astype(np.int32), switched)
        out = switched.astype(bool)
        for e, r, sw in zip(self.engines, req, out, strict=True):
            e.decisions += r >= 0
            e.switches += sw
        return out

    def __repr__(self) -> str:
        e = self.engines[0]
        return f"BatchedEngine({e.scenario.name!r}, copies={self.num_envs}, signals={e.n_signals})"
