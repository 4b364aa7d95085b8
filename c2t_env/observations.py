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

The baselines' states (:mod:`recipes.dqn`), each its paper's; a movement is one of a phase's own
road links (:func:`~c2t_env.controllers.phase_own_movements`, the right turns green in every
phase left out of the phase structure but kept as features), and each declares the structure its
network reads (:class:`MovementObservation`: ``phase_slots``; ``lane_segments``: ``phase_lanes``):

* ``movement_pressure`` (MPLight, Chen et al. 2020): the phase one-hot and changing flag, then
  per movement its pressure (vehicles per incoming lane minus per outgoing lane, each by jam
  capacity).
* ``movement_pressure_counts``: MPLight's state as LLMTSCS computes it
  (``traffic_movement_pressure_num``): the phase part, then per movement the vehicles on its
  incoming lanes minus all the vehicles on its outgoing lanes, raw counts, neither per lane nor
  scaled (bounded by the movements' jam capacities instead of :data:`OBS_BOUND`).
* ``efficient_pressure`` (Efficient-CoLight, Wu et al. 2021): the phase part, then per movement
  its efficient pressure (waiting vehicles per incoming lane minus per outgoing lane, by capacity).
* ``advanced_state`` (Advanced-CoLight, Zhang et al. 2022): the phase part, then per movement
  its efficient pressure and its running vehicles (at least 0.1 m/s) within
  :data:`EFFECTIVE_RANGE` of the stop line, per incoming lane (by capacity).
* ``lane_segments`` (PressLight, Wei et al. 2019; AttendLight): the phase part, then per
  incoming lane the vehicles in each of :data:`LANE_SEGMENTS` equal segments (stop line first,
  each by the segment's jam capacity), then vehicles per outgoing lane (by capacity).

Custom observations: subclass :class:`Observation` and register it with
:func:`register_observation`, or pass the class itself as ``observation=`` to the env.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from gymnasium import spaces

from c2t_env.controllers import lane_running_near_stop_line, phase_own_movements
from c2t_env.engine import Engine
from c2t_env.errors import ConfigError
from c2t_env.layout import SignalLayout, segment_sums

#: Metres of lane per vehicle in a standing queue (5 m car + 2.5 m gap): the jam density scale.
JAM_SPACING = 7.5
#: Scaled values are clipped to this bound; the ``Box`` spaces use it.
OBS_BOUND = 10.0
#: Vehicles per unit of the ``phase_pressure`` phase features.
PHASE_SCALE = 20.0
#: Segments of an incoming lane in ``lane_segments`` (PressLight's 3, Wei et al. 2019 sec. 4.2).
LANE_SEGMENTS = 3
#: Metres before the stop line in which ``advanced_state`` counts running vehicles: the authors'
#: ``OBS_LENGTH`` (LiangZhang1996/Advanced_XLight and usail-hkust/LLMTSCS ``utils/config.py``).
EFFECTIVE_RANGE = 167.0


class Observation:
    """Base class of observation functions.

    Args:
        engine: The env's engine (for sizes and geometry).
        layout: The signals' approaches and movements.
    """

    name = "observation"
    #: The bound of every value (the ``Box``'s ``high``, minus it its ``low``).
    bound = OBS_BOUND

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
        return spaces.Box(-self.bound, self.bound, shape=(self.dim,), dtype=np.float32)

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


def _lane_counts(engines: Sequence[Engine]) -> np.ndarray:
    """Vehicles on every lane of every copy, ``float64[n_copies, n_lanes]``."""
    n_lanes = engines[0].network.n_lanes
    return np.stack([e.state.ring_count[:n_lanes] for e in engines]).astype(np.float64)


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
        counts = _lane_counts(engines)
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
        counts = _lane_counts(engines) / self._scale
        lanes = counts[:, self._lane] * self._mask
        out = np.concatenate([self._phase_part(engines), lanes], axis=-1)
        return np.clip(out, -OBS_BOUND, OBS_BOUND).astype(np.float32)


class MovementObservation(PressureQueue):
    """The phase part, then ``movement_features`` values per road link of the signal (padded like
    :class:`PressureQueue`'s movements).

    Attributes:
        movement_features: Values per movement.
        phase_slots: ``int64[n_agents, max_phases, most own movements]``: for every green phase,
            the movement slots of its own movements (:func:`phase_own_movements`), -1 padded.
    """

    movement_features = 1

    def __init__(self, engine: Engine, layout: SignalLayout) -> None:
        super().__init__(engine, layout)
        net = engine.network
        own = phase_own_movements(engine)
        offsets = engine.signal_green_offsets
        first = net.intersection_roadlink_offsets[engine.signal_intersections]
        width = max((len(m) for m in own), default=1) or 1
        self.phase_slots = np.full((engine.n_signals, self.max_phases, width), -1, dtype=np.int64)
        for s in range(engine.n_signals):
            for k, links in enumerate(own[offsets[s] : offsets[s + 1]]):
                self.phase_slots[s, k, : len(links)] = np.asarray(links) - first[s]
        n_out = np.diff(layout.roadlink_out_offsets)
        self._n_out = np.maximum(n_out, 1)

    @property
    def dim(self) -> int:
        return self.max_phases + 1 + self.movement_features * self.max_movements

    def movement_values(self, engines: Sequence[Engine]) -> list[np.ndarray]:
        """The features, each ``float64[n_copies, n_roadlinks]``."""
        raise NotImplementedError

    def _waiting_pressure(self, engines: Sequence[Engine]) -> np.ndarray:
        """Efficient pressure of every road link: waiting vehicles per incoming lane minus per
        outgoing lane, each by its mean jam capacity."""
        layout = self.layout
        stopped = np.stack([e.state.lane_stopped for e in engines]).astype(np.float64)
        q_in = segment_sums(stopped[:, layout.roadlink_in_lanes], layout.roadlink_in_offsets)
        q_out = segment_sums(stopped[:, layout.roadlink_out_lanes], layout.roadlink_out_offsets)
        return q_in / self._n_in / self._in_scale - q_out / self._n_out / self._out_scale

    def batch(self, engines: Sequence[Engine]) -> np.ndarray:
        feats = np.stack(self.movement_values(engines), axis=-1)
        per_agent = feats[:, self._movement] * self._mask[..., None]
        b, n = per_agent.shape[:2]
        out = np.concatenate([self._phase_part(engines), per_agent.reshape(b, n, -1)], axis=-1)
        return np.clip(out, -self.bound, self.bound).astype(np.float32)


class MovementPressure(MovementObservation):
    """MPLight's state: the phase part and per movement its pressure (per lane, by capacity)."""

    name = "movement_pressure"

    def movement_values(self, engines: Sequence[Engine]) -> list[np.ndarray]:
        incoming, _, outgoing = self.movement_counts(engines)
        return [incoming / self._in_scale - outgoing / self._out_scale]


class MovementPressureCounts(MovementObservation):
    """MPLight's state as its authors' code feeds it: the phase part and per movement the raw
    count on its incoming lanes minus the raw count on its outgoing lanes (LLMTSCS
    ``_get_traffic_movement_pressure_general`` over ``lane_num_vehicle``: one incoming lane per
    movement there, minus the sum over the three lanes of the road it enters).

    That is LLMLight's pressure, :meth:`~c2t_env.layout.SignalLayout.movement_pressure_sum`
    (with several incoming lanes: each lane's count minus the outgoing total, summed). The values
    are vehicle counts, bounded by the most vehicles the lanes of any movement hold (jam capacity,
    length / :data:`JAM_SPACING`: the incoming lanes', plus the outgoing lanes' once per incoming
    lane, doubled).
    """

    name = "movement_pressure_counts"

    def __init__(self, engine: Engine, layout: SignalLayout) -> None:
        super().__init__(engine, layout)
        capacity = np.maximum(engine.network.lane_length / JAM_SPACING, 1.0)
        cap_in = segment_sums(capacity[layout.roadlink_in_lanes], layout.roadlink_in_offsets)
        cap_out = segment_sums(capacity[layout.roadlink_out_lanes], layout.roadlink_out_offsets)
        held = cap_in + self._n_in * cap_out
        self.bound = float(max(OBS_BOUND, 2.0 * np.ceil(held.max(initial=0.0))))

    def movement_values(self, engines: Sequence[Engine]) -> list[np.ndarray]:
        return [self.layout.movement_pressure_sum(_lane_counts(engines))]


class EfficientPressure(MovementObservation):
    """Efficient-CoLight's state: the phase part and per movement its efficient pressure."""

    name = "efficient_pressure"

    def movement_values(self, engines: Sequence[Engine]) -> list[np.ndarray]:
        return [self._waiting_pressure(engines)]


class AdvancedState(MovementObservation):
    """Advanced-CoLight's state: the phase part and per movement its efficient pressure and its
    running vehicles within :data:`EFFECTIVE_RANGE` of the stop line per incoming lane."""

    name = "advanced_state"
    movement_features = 2

    def movement_values(self, engines: Sequence[Engine]) -> list[np.ndarray]:
        layout = self.layout
        running = np.stack([lane_running_near_stop_line(e, EFFECTIVE_RANGE) for e in engines])
        near = segment_sums(running[:, layout.roadlink_in_lanes], layout.roadlink_in_offsets)
        return [self._waiting_pressure(engines), near / self._n_in / self._in_scale]


class LaneSegments(Observation):
    """PressLight's state: the phase part, vehicles per segment of every incoming lane, vehicles
    per outgoing lane.

    Attributes:
        max_lanes: Incoming lanes per agent (padded).
        max_out_lanes: Outgoing lanes per agent (padded).
        phase_lanes: ``int64[n_agents, max_phases, most lanes]``: for every green phase, the
            incoming-lane slots of its own movements, -1 padded (AttendLight's lanes of a phase).
    """

    name = "lane_segments"
    segments = LANE_SEGMENTS

    def __init__(self, engine: Engine, layout: SignalLayout) -> None:
        super().__init__(engine, layout)
        net = engine.network
        offsets = layout.approach_lane_offsets
        incoming = [
            layout.approach_lanes[offsets[s * 4] : offsets[(s + 1) * 4]]
            for s in range(engine.n_signals)
        ]
        outgoing = [
            layout.outgoing_lanes[layout.outgoing_signal == s] for s in range(engine.n_signals)
        ]
        self.max_lanes = max((len(g) for g in incoming), default=1) or 1
        self.max_out_lanes = max((len(g) for g in outgoing), default=1) or 1
        self._lane, self._mask = _padded_index(incoming, self.max_lanes)
        self._out, self._out_mask = _padded_index(outgoing, self.max_out_lanes)
        self._capacity = np.maximum(net.lane_length / JAM_SPACING, 1.0)
        self._length = net.lane_length.astype(np.float64)
        own = phase_own_movements(engine)
        g_off = engine.signal_green_offsets
        lanes_of = [
            [
                sorted(
                    {
                        int(np.flatnonzero(incoming[s] == lane)[0])
                        for rl in links
                        for lane in layout.roadlink_in_lanes[
                            layout.roadlink_in_offsets[rl] : layout.roadlink_in_offsets[rl + 1]
                        ].tolist()
                        if lane in incoming[s]
                    }
                )
                for links in own[g_off[s] : g_off[s + 1]]
            ]
            for s in range(engine.n_signals)
        ]
        width = max((len(p) for agent in lanes_of for p in agent), default=1) or 1
        self.phase_lanes = np.full((engine.n_signals, self.max_phases, width), -1, dtype=np.int64)
        for s, agent in enumerate(lanes_of):
            for k, slots in enumerate(agent):
                self.phase_lanes[s, k, : len(slots)] = slots

    @property
    def dim(self) -> int:
        return self.max_phases + 1 + self.segments * self.max_lanes + self.max_out_lanes

    def _segment_counts(self, engine: Engine) -> np.ndarray:
        """Vehicles per lane and segment (0: at the stop line), ``float64[n_lanes, segments]``."""
        n_lanes = engine.network.n_lanes
        vehicles, drivables = engine.running_vehicles()
        on_lane = drivables < n_lanes
        vehicles, lanes = vehicles[on_lane], drivables[on_lane]
        to_end = self._length[lanes] - engine.state.veh_dis[vehicles]
        seg = np.clip(
            (to_end / self._length[lanes] * self.segments).astype(np.int64), 0, self.segments - 1
        )
        counts = np.bincount(lanes * self.segments + seg, minlength=n_lanes * self.segments)
        return counts.reshape(n_lanes, self.segments).astype(np.float64)

    def batch(self, engines: Sequence[Engine]) -> np.ndarray:
        seg_capacity = np.maximum(self._capacity / self.segments, 1.0)[:, None]
        segs = np.stack([self._segment_counts(e) for e in engines]) / seg_capacity
        incoming = segs[:, self._lane] * self._mask[..., None]
        counts = _lane_counts(engines) / self._capacity
        outgoing = counts[:, self._out] * self._out_mask
        b, n = incoming.shape[:2]
        out = np.concatenate(
            [self._phase_part(engines), incoming.reshape(b, n, -1), outgoing], axis=-1
        )
        return np.clip(out, -OBS_BOUND, OBS_BOUND).astype(np.float32)


def _segment_mean(values: np.ndarray, offsets: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.maximum(segment_sums(values, offsets) / np.maximum(n, 1), 1.0)


OBSERVATIONS: dict[str, type[Observation]] = {
    PressureQueue.name: PressureQueue,
    LaneCounts.name: LaneCounts,
    PhasePressure.name: PhasePressure,
    MovementPressure.name: MovementPressure,
    MovementPressureCounts.name: MovementPressureCounts,
    EfficientPressure.name: EfficientPressure,
    AdvancedState.name: AdvancedState,
    LaneSegments.name: LaneSegments,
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
