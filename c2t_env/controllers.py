"""Classic signal controllers and the loop that runs one over an engine.

A controller picks, for each signal at a decision point, the index of a green phase (into the
engine's green phases of that signal). Decision points follow the paper: a signal decides at
time 0 and then when its green time is over; a change inserts yellow and all-red first, so after a
switch the next decision comes ``yellow + all_red + green`` seconds later, after a keep ``green``
seconds later (agents act at phase switches).

* ``RandomController``: a uniformly random green phase (seeded).
* ``FixedTimeController``: the green phases in order, ``green`` seconds each (or, with
  ``min_green``, the next phase only once the current one has been green that long: LLMLight's).
* ``MaxPressureController``: the green phase with the largest pressure (sum over its movements of
  incoming minus outgoing vehicles per lane, see :mod:`c2t_env.layout`); the current phase wins
  ties. Its options give LLMLight's variant: waiting vehicles, the whole exit road, first phase
  on a tie.
* ``EfficientMaxPressureController``: the green phase with the largest efficient pressure (sum
  over the phase's own movements of the mean queue per incoming lane minus the mean queue per
  outgoing lane; Wu et al. 2021).
* ``AdvancedMaxPressureController``: keeps the current phase while its running vehicles within
  reach of the stop line outweigh every phase's efficient pressure, else Efficient-MP's choice
  (Zhang et al. 2022).

``ControllerLoop(change_in_green=True)`` times decisions as LLMLight does: every ``green``
seconds, a change's yellow and all-red inside the interval.
"""

from __future__ import annotations

import inspect
import itertools
import math
from collections.abc import Callable
from importlib.metadata import EntryPoint
from typing import Protocol

import numpy as np

from c2t_env.decisions import DecisionClock
from c2t_env.engine import Engine
from c2t_env.errors import ConfigError
from c2t_env.layout import SignalLayout, segment_sums


class Controller(Protocol):
    """What :func:`run_controller` needs from a controller."""

    name: str

    def reset(self, engine: Engine) -> None:
        """Prepare for a new episode on ``engine``."""

    def act(self, engine: Engine, due: np.ndarray) -> np.ndarray:
        """Green-phase index per signal (only entries where ``due`` is True are used)."""


class RandomController:
    """A uniformly random green phase at every decision.

    Args:
        seed: Seed of the controller's own generator (independent of the engine's).
    """

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def reset(self, engine: Engine) -> None:
        self._rng = np.random.default_rng(self.seed)

    def act(self, engine: Engine, due: np.ndarray) -> np.ndarray:
        draws = self._rng.random(engine.n_signals)
        return (draws * engine.n_green_phases).astype(np.int64)


class FixedTimeController:
    """Each green phase in turn (FixedTime).

    Args:
        min_green: ``None`` (default): every decision moves to the next phase. A number of
            seconds: a decision moves on only if the current phase has been green at least that
            long, else keeps it (LLMLight's FixedTime, which with 30 s decisions and a 5 s yellow
            inside runs every phase after the first for 55 s).
    """

    name = "fixedtime"

    def __init__(self, min_green: float | None = None) -> None:
        if min_green is not None and not min_green >= 0:
            raise ConfigError(f"fixedtime min_green must be >= 0 s, got {min_green}")
        self.min_green = None if min_green is None else float(min_green)

    def reset(self, engine: Engine) -> None:
        self._started = False

    def act(self, engine: Engine, due: np.ndarray) -> np.ndarray:
        if not self._started:
            self._started = True
            return np.zeros(engine.n_signals, dtype=np.int64)
        current = engine.target_phases.astype(np.int64)
        following = (current + 1) % engine.n_green_phases
        if self.min_green is None:
            return following
        done = engine.phase_elapsed >= self.min_green - 1e-9
        return np.where(done, following, current)


class MaxPressureController:
    """The green phase with the largest pressure (MaxPressure).

    Args:
        counts: ``vehicles`` (default: vehicles on a lane) or ``waiting`` (vehicles slower than
            0.1 m/s, LLMLight's "queue").
        outgoing: ``mean`` (default: a movement's pressure is the mean count over its incoming
            lanes minus the mean over its outgoing lanes, Advanced-MaxPressure's efficient
            pressure) or ``sum`` (each incoming lane's count minus the sum over the exit road's
            lanes, summed over the incoming lanes: LLMLight's).
        keep_on_tie: True (default): the current phase wins a tie; False: the first of the
            tied phases does (``numpy.argmax``, LLMLight's).
    """

    name = "maxpressure"

    def __init__(
        self, counts: str = "vehicles", outgoing: str = "mean", keep_on_tie: bool = True
    ) -> None:
        if counts not in ("vehicles", "waiting"):
            raise ConfigError(f"maxpressure counts must be 'vehicles' or 'waiting', got {counts!r}")
        if outgoing not in ("mean", "sum"):
            raise ConfigError(f"maxpressure outgoing must be 'mean' or 'sum', got {outgoing!r}")
        self.counts = counts
        self.outgoing = outgoing
        self.keep_on_tie = bool(keep_on_tie)

    def reset(self, engine: Engine) -> None:
        self._layout = SignalLayout.build(engine.network, engine.signal_intersections)
        offsets = engine.signal_green_offsets
        phases = engine.signal_green_phases
        # road links of every green phase, flattened, with the phase's row
        rows: list[int] = []
        links: list[int] = []
        for g, rl in enumerate(self._phase_movements(engine)):
            rows.extend([g] * len(rl))
            links.extend(rl)
        self._rows = np.asarray(rows, dtype=np.int64)
        self._links = np.asarray(links, dtype=np.int64)
        self._n_green = len(phases)
        self._offsets = offsets
        # padded (signal, phase) -> flat green-phase index, for a vectorised argmax
        n_green = np.diff(offsets)
        width = int(n_green.max()) if len(n_green) else 1
        cols = np.arange(width)
        self._valid = cols[None, :] < n_green[:, None]
        self._flat = np.where(self._valid, offsets[:-1, None] + cols[None, :], 0)

    def _phase_movements(self, engine: Engine) -> list[list[int]]:
        """The road links each green phase's pressure sums over, flattened like the engine's
        green phases: all the links it makes green."""
        net = engine.network
        return [
            net.phase_roadlinks[
                net.phase_roadlink_offsets[p] : net.phase_roadlink_offsets[p + 1]
            ].tolist()
            for p in engine.signal_green_phases.tolist()
        ]

    def _phase_sums(self, movement_values: np.ndarray) -> np.ndarray:
        """Per green phase, the sum of a per-road-link quantity over the phase's movements."""
        return np.bincount(
            self._rows, weights=movement_values[self._links], minlength=self._n_green
        )

    def _table(self, flat: np.ndarray) -> np.ndarray:
        """A per-green-phase quantity as ``float64[n_signals, most phases]``, padded with -inf."""
        return np.where(self._valid, flat[self._flat], -np.inf)

    def phase_pressures(self, engine: Engine) -> np.ndarray:
        """Pressure of every green phase of every signal, flattened like the engine's list."""
        counts = (
            engine.lane_vehicle_counts()
            if self.counts == "vehicles"
            else engine.lane_waiting_counts()
        )
        if self.outgoing == "mean":
            pressure = self._layout.movement_pressure(counts)
        else:
            pressure = self._layout.movement_pressure_sum(counts)
        return self._phase_sums(pressure)

    def act(self, engine: Engine, due: np.ndarray) -> np.ndarray:
        return self._largest(engine, self._table(self.phase_pressures(engine)))

    def _largest(self, engine: Engine, table: np.ndarray) -> np.ndarray:
        """Per signal, the phase of the largest entry of ``table`` (ties as ``keep_on_tie``)."""
        best = table.argmax(axis=1)
        if not self.keep_on_tie:
            return best
        current = engine.target_phases.astype(np.int64)
        rows = np.arange(engine.n_signals)
        keep = table[rows, current] >= table[rows, best]
        return np.where(keep, current, best)


class EfficientMaxPressureController(MaxPressureController):
    """The green phase with the largest efficient pressure (Efficient-MP).

    Wu et al. 2021, "Efficient Pressure: Improving efficiency for signalized intersections"
    (arXiv 2112.02336). A movement's efficient pressure is the mean queue (vehicles slower than
    0.1 m/s) over its incoming lanes minus the mean queue over its outgoing lanes
    (:meth:`SignalLayout.movement_pressure` on the waiting counts); a phase's is the sum over
    its own movements. This follows the authors' code, LiangZhang1996/Advanced_XLight and
    usail-hkust/LLMTSCS ``models/efficient_maxpressure_agent.py``: a phase is the sum of its two
    movements' ``traffic_movement_pressure_queue_efficient``, which ``utils/cityflow_env.py``
    (``_get_traffic_movement_pressure_efficient``) makes from the entering lane's waiting
    vehicles minus the exit road's waiting vehicles over its 3 lanes.

    A phase's own movements leave out the road links green in every green phase of its signal
    (the datasets' right turns), as the authors' phases do: those add the same to every phase
    and change no choice here, but Advanced-MP weighs a phase's demand against the pressures,
    where they would count.

    Args:
        keep_on_tie: True (default): the current phase wins a tie; False: the first of the
            tied phases does (``numpy.argmax``, the authors').
    """

    name = "efficient_maxpressure"

    def __init__(self, keep_on_tie: bool = True) -> None:
        super().__init__(counts="waiting", outgoing="mean", keep_on_tie=keep_on_tie)

    def _phase_movements(self, engine: Engine) -> list[list[int]]:
        """Each green phase's road links less those green in all the signal's green phases."""
        return phase_own_movements(engine)


def phase_own_movements(engine: Engine) -> list[list[int]]:
    """The road links of each green phase less those green in every green phase of its signal
    (the datasets' right turns), flattened like ``engine.signal_green_phases``: the phase's own
    movements, as the authors of Efficient-MP, MPLight and the CoLight family count them."""
    net = engine.network
    movements = [
        net.phase_roadlinks[
            net.phase_roadlink_offsets[p] : net.phase_roadlink_offsets[p + 1]
        ].tolist()
        for p in engine.signal_green_phases.tolist()
    ]
    own: list[list[int]] = []
    for lo, hi in itertools.pairwise(engine.signal_green_offsets.tolist()):
        always = set.intersection(*(set(m) for m in movements[lo:hi])) if hi > lo else set()
        own.extend([rl for rl in m if rl not in always] for m in movements[lo:hi])
    return own


class AdvancedMaxPressureController(EfficientMaxPressureController):
    """Efficient-MP that keeps a phase while it still serves arriving traffic (Advanced-MP).

    Zhang et al. 2022, "Expression might be enough: representing pressure and demand for
    reinforcement learning based traffic signal control" (ICML 2022), the advanced traffic state
    (efficient pressure and effective running vehicles). A phase's demand is the sum over its
    own movements (see :class:`EfficientMaxPressureController`) of the running vehicles (at least
    0.1 m/s) within ``effective_range`` of the stop line, per incoming lane
    (:func:`lane_running_near_stop_line`, averaged over a movement's incoming lanes like the
    pressure). At a decision the current phase is kept if ``weight * its demand >=`` the
    largest efficient pressure of all phases; otherwise the phase of the largest efficient
    pressure is taken. The first decision of an episode is Efficient-MP's.

    This follows the authors' code, usail-hkust/LLMTSCS and LiangZhang1996/Advanced_XLight
    ``models/advanced_maxpressure_agent.py`` (``phase_d[self.action] * W >= max(phase_p)``, with
    ``W`` 1) over the features ``traffic_movement_pressure_queue_efficient`` and
    ``lane_enter_running_part`` of ``utils/cityflow_env.py``
    (``_get_part_traffic_movement_features``: the vehicles in the last ``OBS_LENGTH`` m of an
    entering lane minus the waiting ones there). ``OBS_LENGTH`` is 167 m, 11.1 m/s times
    Advanced_XLight's 15 s action; LLMTSCS keeps 167 m with its 30 s actions (the ``llmlight``
    protocol's variant). The paper words the rule against the other phases' pressures; with the
    current phase's own included, as in the code, the choice differs only on ties.

    Args:
        effective_range: Metres before the stop line in which running vehicles count. ``None``
            (default): per lane, its speed limit times the decision interval (the timing's
            green), the distance a vehicle covers at full speed until the next decision.
        weight: Factor on the demand (the authors' ``W``, 1).
        keep_on_tie: As :class:`EfficientMaxPressureController` (for its choice when switching).
    """

    name = "advanced_maxpressure"

    def __init__(
        self, effective_range: float | None = None, weight: float = 1.0, keep_on_tie: bool = True
    ) -> None:
        if effective_range is not None and not (0 < effective_range < math.inf):
            raise ConfigError(
                f"advanced_maxpressure effective_range must be a finite number > 0 m or None, "
                f"got {effective_range}"
            )
        if not (0 <= weight < math.inf):
            raise ConfigError(f"advanced_maxpressure weight must be finite and >= 0, got {weight}")
        super().__init__(keep_on_tie=keep_on_tie)
        self.effective_range = None if effective_range is None else float(effective_range)
        self.weight = float(weight)

    def reset(self, engine: Engine) -> None:
        super().reset(engine)
        net = engine.network
        if self.effective_range is None:
            self._reach = net.lane_max_speed.astype(np.float64) * engine.timing.green
        else:
            self._reach = np.full(net.n_lanes, self.effective_range)
        self._started = False

    def phase_demands(self, engine: Engine) -> np.ndarray:
        """Running vehicles within the effective range of every green phase, flattened like
        the engine's list (per lane averaged over a movement's incoming lanes, summed over the
        phase's own movements)."""
        layout = self._layout
        running = lane_running_near_stop_line(engine, self._reach)
        n_in = np.maximum(np.diff(layout.roadlink_in_offsets), 1)
        demand = segment_sums(running[layout.roadlink_in_lanes], layout.roadlink_in_offsets) / n_in
        return self._phase_sums(demand)

    def act(self, engine: Engine, due: np.ndarray) -> np.ndarray:
        pressures = self._table(self.phase_pressures(engine))
        best = self._largest(engine, pressures)
        if not self._started:
            self._started = True
            return best
        current = engine.target_phases.astype(np.int64)
        demand = self._table(self.phase_demands(engine))[np.arange(engine.n_signals), current]
        keep = self.weight * demand >= pressures.max(axis=1)
        return np.where(keep, current, best)


def lane_running_near_stop_line(engine: Engine, distance: float | np.ndarray) -> np.ndarray:
    """Running vehicles near each lane's end, ``int64[n_lanes]``.

    A vehicle counts on the lane it is on (not inside a junction) when it is not waiting (at
    least the engine's stop speed, 0.1 m/s) and its front is at most ``distance`` metres before
    the lane's end.

    Args:
        distance: Metres, one for all lanes or ``float64[n_lanes]``.
    """
    n_lanes = engine.network.n_lanes
    vehicles, drivables = engine.running_vehicles()
    on_lane = drivables < n_lanes
    vehicles, lanes = vehicles[on_lane], drivables[on_lane]
    dy, st = engine.state, engine.static
    to_end = st.drv_length[lanes] - dy.veh_dis[vehicles]
    reach = np.broadcast_to(np.asarray(distance, dtype=np.float64), (n_lanes,))[lanes]
    counted = (dy.veh_speed[vehicles] >= st.stop_speed) & (to_end <= reach)
    return np.bincount(lanes[counted], minlength=n_lanes)


CONTROLLERS: dict[str, Callable[..., Controller]] = {
    "random": RandomController,
    "fixedtime": FixedTimeController,
    "maxpressure": MaxPressureController,
    "efficient_maxpressure": EfficientMaxPressureController,
    "advanced_maxpressure": AdvancedMaxPressureController,
}


#: Entry-point group of the controllers other packages add (``llm``, from ``c2t_reward``).
CONTROLLER_ENTRY_POINTS = "c2t.controllers"


def plugin_controllers() -> dict[str, EntryPoint]:
    """The controllers other installed packages declare, by lower-case name (not loaded).

    A package adds a controller with an entry point in the :data:`CONTROLLER_ENTRY_POINTS`
    group whose target is the controller's class or factory, e.g. in its pyproject.toml::

        [project.entry-points."c2t.controllers"]
        llm = "c2t_reward.control.llm:LLMController"

    ``c2t_env`` never imports such a package itself; a name is loaded only when it is asked for.
    The built-in names (:data:`CONTROLLERS`) cannot be overridden.
    """
    from importlib.metadata import entry_points

    found: dict[str, EntryPoint] = {}
    for ep in entry_points(group=CONTROLLER_ENTRY_POINTS):
        found.setdefault(ep.name.lower(), ep)
    return {name: ep for name, ep in found.items() if name not in CONTROLLERS}


def controller_names() -> list[str]:
    """Every controller name :func:`make_controller` accepts: the built-ins, then plugins."""
    return [*CONTROLLERS, *sorted(plugin_controllers())]


def _factory(name: str) -> Callable[..., Controller]:
    key = name.lower()
    if key in CONTROLLERS:
        return CONTROLLERS[key]
    ep = plugin_controllers().get(key)
    if ep is None:
        valid = ", ".join(controller_names())
        raise ConfigError(f"unknown controller {name!r}; valid: {valid}")
    try:
        return ep.load()
    except ImportError as exc:
        raise ConfigError(
            f"controller {name!r} comes from {ep.value} (entry point group "
            f"{CONTROLLER_ENTRY_POINTS!r}), which cannot be imported: {exc}; install the package "
            "that provides it"
        ) from None


def _check_options(name: str, factory: Callable[..., Controller], options: dict) -> None:
    """A clear error for an option the controller does not take (before building it)."""
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):  # no signature to read: let the factory judge
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    takes = [
        p.name
        for p in params.values()
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    ]
    unknown = [key for key in options if key not in takes]
    if unknown:
        raise ConfigError(
            f"controller {name!r} takes no option {', '.join(map(repr, unknown))}; its options: "
            f"{', '.join(takes) or 'none'}"
        )


def make_controller(name: str, **kwargs) -> Controller:
    """A controller by name: a built-in (``random``, ``fixedtime``, ``maxpressure``,
    ``efficient_maxpressure``, ``advanced_maxpressure``) or one another package declares in the
    ``c2t.controllers`` entry-point group (``llm``, see :func:`plugin_controllers`).

    Raises:
        ConfigError: An unknown name (the valid ones listed), a plugin that cannot be imported,
            or an option the controller does not take (its options listed).
    """
    factory = _factory(name)
    _check_options(name, factory, kwargs)
    return factory(**kwargs)


class ControllerLoop:
    """Runs a controller over an engine across several calls, keeping the decision times.

    Args:
        engine: The engine (reset it first for a new episode).
        controller: The controller (reset here).
        on_decision: Called as ``on_decision(engine, due)`` after every decision point, with
            ``due`` the boolean mask of the signals that just decided (for sampling metrics and
            intersection records).
        change_in_green: False (default, the paper's): after a switch the next decision comes
            yellow + all-red + green seconds later. True (LLMLight's): every ``green`` seconds,
            the change taken out of the new phase's green.
    """

    def __init__(
        self,
        engine: Engine,
        controller: Controller,
        *,
        on_decision: Callable[[Engine, np.ndarray], None] | None = None,
        change_in_green: bool = False,
    ) -> None:
        self.engine = engine
        self.controller = controller
        self.on_decision = on_decision
        self.change_in_green = bool(change_in_green)
        timing = engine.timing
        controller.reset(engine)
        #: The env's decision clock, for one copy.
        self.clock = DecisionClock(
            1,
            engine.n_signals,
            round(timing.green / engine.dt),
            round(timing.change_time / engine.dt),
            "fixed" if self.change_in_green else "phase_switch",
        )
        self.clock.reset(now=engine.steps)

    def advance(self, seconds: float, progress: Callable[[float], None] | None = None) -> None:
        """Run for ``seconds`` more, stepping the engine from one decision point to the next."""
        if not seconds >= 0:
            raise ConfigError(f"seconds must be >= 0, got {seconds}")
        engine = self.engine
        end_step = engine.steps + round(seconds / engine.dt)
        clock = self.clock
        while engine.steps < end_step:
            now = engine.steps
            due = clock.due(np.array([now]))[0]
            if due.any():
                wanted = np.asarray(self.controller.act(engine, due), dtype=np.int64)
                switched = engine.set_phases(np.where(due, wanted, -1))
                clock.decided(due[None], np.asarray(switched)[None], np.array([now]))
                if self.on_decision is not None:
                    self.on_decision(engine, due)
            target = int(clock.goal(end_step)[0])
            n = max(target - now, 1)
            engine.run_steps(n)
            if progress is not None:
                progress(n * engine.dt)


def run_controller(
    engine: Engine,
    controller: Controller,
    seconds: float,
    *,
    on_decision: Callable[[Engine, np.ndarray], None] | None = None,
    progress: Callable[[float], None] | None = None,
) -> None:
    """Run ``controller`` on ``engine`` for ``seconds`` from its current time.

    The engine is stepped in one kernel call from one decision point to the next.

    Args:
        engine: The engine (reset it first for a new episode).
        controller: The controller.
        seconds: Simulated seconds to run.
        on_decision: Called as ``on_decision(engine, due)`` after every decision point, with
            ``due`` the boolean mask of the signals that just decided (for sampling metrics and
            intersection records).
        progress: Called with the simulated seconds advanced since the last call.
    """
    ControllerLoop(engine, controller, on_decision=on_decision).advance(seconds, progress)
