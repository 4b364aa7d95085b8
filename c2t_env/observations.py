"""Observation functions of the traffic env, in a registry selectable by name.

An observation function is built once per env (it may precompute index arrays) and then maps the
engine's current state to a ``float32[n_agents, dim]`` array, or the states of a batch of copies
of one scenario (:meth:`Observation.batch`) to ``float32[n_copies, n_agents, dim]``: the built-in
ones compute a single engine as a batch of one. It declares its own ``Box`` space: every value it
returns lies inside (values are scaled and clipped to the declared bounds).

* ``pressure_queue`` (default): per agent, the one-hot of the current green phase, a flag for
  "changing" (yellow/all-red), then per movement (road link, padded to the most movements of any
  agent): incoming vehicles, stopped vehicles (queue), outgoing vehicles and the movement's
  pressure, each as vehicles per lane divided by a lane's jam capacity (length / 7.5 m).
* ``lane_counts``: the phase one-hot and changing flag, then vehicles per incoming lane (padded),
  divided by the lane's jam capacity.
* ``phase_pressure``: the ``pressure_queue`` features, then per green phase (padded to the most
  phases of any agent): the phase's pressure (the sum of its movements' per-lane pressures, the
  quantity MaxPressure maximises) and its queue (stopped vehicles per lane summed over its
  movements), each divided by :data:`PHASE_SCALE` vehicles. Phase-level inputs put the choice
  "which phase relieves the most" one linear layer away, which a small shared policy learns
  far sooner than from the movements alone.

Custom observations: subclass :class:`Observation` and register it with
:func:`register_observation`, or pass the class itself as ``observation=`` to the env.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from gymnasium import spaces

from c2t_env.engine import Engine
from c2t_env.errors import ConfigError
from c2t_env.layout import SignalLayout, segment_sums

#: Metres of lane per vehicle in a standing queue (5 m car + 2.5 m gap): the jam density scale.
JAM_SPACING = 7.5
#: Scaled values are clipped to this bound; the ``Box`` spaces use it.
OBS_BOUND = 10.0
#: Vehicles per unit of the ``phase_pressure`` phase features.
PHASE_SCALE = 20.0


class Observation:
    """Base class of observation functions.

    Args:
        engine: The env's engine (for sizes and geometry).
        layout: The signals' approaches and movements.
    """

    name = "observation"

    def __init__(self, engine: Engine, layout: SignalLayout) -> None:
        self.engine = engine
        self.layout = layout
        self.max_phases = int(engine.n_green_phases.max()) if engine.n_signals else 1

    @property
    def dim(self) -> int:
        """Length of one agent's observation vector."""
        raise NotImplementedError

    def space(self) -> spaces.Box:
        """The ``Box`` every agent's observation lies in."""
        return spaces.Box(-OBS_BOUND, OBS_BOUND, shape=(self.dim,), dtype=np.float32)

    def __call__(self, engine: Engine) -> np.ndarray:
        """Observations of all agents now, ``float32[n_agents, dim]``."""
        return self.batch([engine])[0]

    def batch(self, engines: Sequence[Engine]) -> np.ndarray:
        """Observations of every copy's agents, ``float32[n_copies, n_agents, dim]``.

        ``engines`` run the scenario this function was built for. The default stacks the
        single-engine calls; a subclass that overrides only ``__call__`` gets it for free.
        """
        if type(self).__call__ is Observation.__call__:
            raise NotImplementedError(f"{type(self).__name__} defines neither __call__ nor batch")
        return np.stack([self(e) for e in engines])

    def _phase_part(self, engines: Sequence[Engine]) -> np.ndarray:
        phase = np.stack([e.state.signal_phase for e in engines])
        changing = np.stack([e.state.signal_mode for e in engines]) != 0
        b, n = phase.shape
        part = np.zeros((b, n, self.max_phases + 1), dtype=np.float32)
        np.put_along_axis(part, phase[..., None].astype(np.int64), 1.0, axis=2)
        part[..., -1] = changing
        return part


def _padded_index(groups: list[np.ndarray], width: int) -> tuple[np.ndarray, np.ndarray]:
    """An index matrix ``int64[n, width]`` (padding points at 0) and its validity mask."""
    index = np.zeros((len(groups), width), dtype=np.int64)
    mask = np.zeros((len(groups), width), dtype=bool)
    for i, g in enumerate(groups):
        index[i, : len(g)] = g
        mask[i, : len(g)] = True
    return index, mask


class PressureQueue(Observation):
    """Phase one-hot, changing flag, and per movement: incoming, queue, outgoing, pressure."""

    name = "pressure_queue"

    def __init__(self, engine: Engine, layout: SignalLayout) -> None:
        super().__init__(engine, layout)
        net = engine.network
        groups = []
        for inter in engine.signal_intersections.tolist():
            lo, hi = (
                net.intersection_roadlink_offsets[inter],
                net.intersection_roadlink_offsets[inter + 1],
            )
            groups.append(np.arange(lo, hi))
        self.max_movements = max((len(g) for g in groups), default=1)
        self._movement, self._mask = _padded_index(groups, self.max_movements)
        capacity = np.maximum(net.lane_length / JAM_SPACING, 1.0)
        n_in = np.diff(layout.roadlink_in_offsets)
        n_out = np.diff(layout.roadlink_out_offsets)
        self._in_scale = _segment_mean(
            capacity[layout.roadlink_in_lanes], layout.roadlink_in_offsets, n_in
        )
        self._out_scale = _segment_mean(
            capacity[layout.roadlink_out_lanes], layout.roadlink_out_offsets, n_out
        )
        # lanes per road link on each side (at least 1), the per-lane means' divisors
        self._n_in = np.maximum(n_in, 1)
        self._n_out = np.maximum(n_out, 1)

    @property
    def dim(self) -> int:
        return self.max_phases + 1 + 4 * self.max_movements

    def movement_counts(
        self, engines: Sequence[Engine]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per copy and road link, vehicles per lane: incoming, stopped (queue) and outgoing,
        each ``float64[n_copies, n_roadlinks]``."""
        layout = self.layout
        n_lanes = engines[0].network.n_lanes
        counts = np.stack([e.state.ring_count[:n_lanes] for e in engines]).astype(np.float64)
        stopped = np.stack([e.state.lane_stopped for e in engines]).astype(np.float64)
        in_lanes, in_offsets = layout.roadlink_in_lanes, layout.roadlink_in_offsets
        incoming = segment_sums(counts[:, in_lanes], in_offsets) / self._n_in
        queue = segment_sums(stopped[:, in_lanes], in_offsets) / self._n_in
        outgoing = (
            segment_sums(counts[:, layout.roadlink_out_lanes], layout.roadlink_out_offsets)
            / self._n_out
        )
        return incoming, queue, outgoing

    def _parts(self, engines: Sequence[Engine], counts: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        incoming, queue, outgoing = counts
        feats = np.stack(
            [
                incoming / self._in_scale,
                queue / self._in_scale,
                outgoing / self._out_scale,
                incoming / self._in_scale - outgoing / self._out_scale,
            ],
            axis=-1,
        )
        per_agent = feats[:, self._movement] * self._mask[..., None]
        b, n = per_agent.shape[:2]
        return [self._phase_part(engines), per_agent.reshape(b, n, -1)]

    def batch(self, engines: Sequence[Engine]) -> np.ndarray:
        out = np.concatenate(self._parts(engines, self.movement_counts(engines)), axis=-1)
        return np.clip(out, -OBS_BOUND, OBS_BOUND).astype(np.float32)


class PhasePressure(PressureQueue):
    """:class:`PressureQueue`, then per green phase: its pressure and its queue (vehicles / 20)."""

    name = "phase_pressure"

    def __init__(self, engine: Engine, layout: SignalLayout) -> None:
        super().__init__(engine, layout)
        net = engine.network
        offsets = engine.signal_green_offsets
        rows: list[int] = []
        links: list[int] = []
        for s in range(engine.n_signals):
            for k, p in enumerate(engine.signal_green_phases[offsets[s] : offsets[s + 1]].tolist()):
                lo, hi = net.phase_roadlink_offsets[p], net.phase_roadlink_offsets[p + 1]
                rl = net.phase_roadlinks[lo:hi].tolist()
                rows += [s * self.max_phases + k] * len(rl)
                links += rl
        # rows grow with (signal, phase): cell c sums links[cell_offsets[c]:cell_offsets[c + 1]]
        self._links = np.asarray(links, dtype=np.int64)
        self._n_cells = engine.n_signals * self.max_phases
        self._cell_offsets = np.searchsorted(
            np.asarray(rows, dtype=np.int64), np.arange(self._n_cells + 1)
        )

    @property
    def dim(self) -> int:
        return super().dim + 2 * self.max_phases

    def _parts(self, engines: Sequence[Engine], counts: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        incoming, queue, outgoing = counts
        parts = super()._parts(engines, counts)
        # per-lane pressure of every movement (SignalLayout.movement_pressure), then per phase
        for values in (incoming - outgoing, queue):
            summed = segment_sums(values[:, self._links], self._cell_offsets)
            parts.append(summed.reshape(len(engines), -1, self.max_phases) / PHASE_SCALE)
        return parts


class LaneCounts(Observation):
    """Phase one-hot, changing flag, and vehicles per incoming lane (scaled by jam capacity)."""

    name = "lane_counts"

    def __init__(self, engine: Engine, layout: SignalLayout) -> None:
        super().__init__(engine, layout)
        net = engine.network
        offsets = layout.approach_lane_offsets
        groups = [
            layout.approach_lanes[offsets[s * 4] : offsets[(s + 1) * 4]]
            for s in range(engine.n_signals)
        ]
        self.max_lanes = max((len(g) for g in groups), default=1)
        self._lane, self._mask = _padded_index(groups, self.max_lanes)
        self._scale = np.maximum(net.lane_length / JAM_SPACING, 1.0)

    @property
    def dim(self) -> int:
        return self.max_phases + 1 + self.max_lanes

    def batch(self, engines: Sequence[Engine]) -> np.ndarray:
        n_lanes = engines[0].network.n_lanes
        counts = np.stack([e.state.ring_count[:n_lanes] for e in engines]) / self._scale
        lanes = counts[:, self._lane] * self._mask
        out = np.concatenate([self._phase_part(engines), lanes], axis=-1)
        return np.clip(out, -OBS_BOUND, OBS_BOUND).astype(np.float32)


def _segment_mean(values: np.ndarray, offsets: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.maximum(segment_sums(values, offsets) / np.maximum(n, 1), 1.0)


OBSERVATIONS: dict[str, type[Observation]] = {
    PressureQueue.name: PressureQueue,
    LaneCounts.name: LaneCounts,
    PhasePressure.name: PhasePressure,
}


def register_observation(cls: type[Observation]) -> type[Observation]:
    """Register an :class:`Observation` subclass under its ``name`` (usable as a decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Observation)):
        raise ConfigError(f"register_observation needs an Observation subclass, got {cls!r}")
    OBSERVATIONS[cls.name] = cls
    return cls


def make_observation(
    spec: str | type[Observation] | Callable[..., Observation], engine: Engine, layout: SignalLayout
) -> Observation:
    """Build the observation function named (or given by) ``spec``."""
    if isinstance(spec, str):
        try:
            cls = OBSERVATIONS[spec]
        except KeyError:
            valid = ", ".join(sorted(OBSERVATIONS))
            raise ConfigError(f"unknown observation {spec!r}; valid: {valid}") from None
        return cls(engine, layout)
    if callable(spec):
        obs = spec(engine, layout)
        if not isinstance(obs, Observation):
            raise ConfigError("a custom observation must build an Observation instance")
        return obs
    raise ConfigError(f"observation must be a name or an Observation class, got {spec!r}")
