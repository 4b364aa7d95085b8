"""The Python face of the simulator core: build state arrays, step k seconds, read statistics.

``Engine`` validates options, lays a :class:`~c2t_env.scenarios.network.Scenario` out as the
struct of arrays of :mod:`c2t_env.core.state`, draws all randomness (the only random choice is a
vehicle's first lane when several lanes lead on, as in CityFlow) and calls the numba kernels of
:mod:`c2t_env.core.kernels`. One :meth:`Engine.step` call of ``k`` seconds is one kernel call.

Example:
    >>> from c2t_env.engine import Engine
    >>> from c2t_env.scenarios import get_scenario
    >>> engine = Engine(get_scenario("grid_3x4"), seed=0)
    >>> engine.step(30)          # 30 simulated seconds
    >>> engine.average_travel_time()
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass

import numpy as np

from c2t_env import limits
from c2t_env.core import kernels
from c2t_env.core.state import (
    C_EMITTED,
    C_FINISHED,
    C_RUNNING,
    C_SHADOWS,
    C_STEP,
    C_WAITING,
    GREEN,
    MODE_GREEN,
    N_COUNTERS,
    N_INTERVAL,
    N_TOTALS,
    PENDING,
    T_TRAVEL_TIME_FINISHED,
    Dynamic,
    Static,
)
from c2t_env.crossings import build_crosses
from c2t_env.errors import ConfigError
from c2t_env.options import PHASE_SETS
from c2t_env.scenarios.network import (
    GO_STRAIGHT,
    TURN_LEFT,
    TURN_RIGHT,
    V_LENGTH,
    V_MAX_SPEED,
    V_USUAL_NEG_ACC,
    Network,
    Scenario,
)

#: CityFlow's fixed turn speed (m/s) on turning lane links (``VehicleInfo::turnSpeed``).
TURN_SPEED = 8.3333
#: CityFlow's yield distance (m): a vehicle giving way stops this far before the crossing.
YIELD_DISTANCE = 5.0
#: Harsh braking threshold (m/s^2), the paper's a < -3 m/s^2.
HARSH_BRAKE = -3.0
#: Largest ``demand_noise`` (s): ten minutes of departure noise already reshapes the demand.
MAX_DEMAND_NOISE = 600.0
#: Speed below which a vehicle counts as stopped / waiting (m/s), as LLMLight and CityFlow.
STOP_SPEED = 0.1
#: TTC histogram: bin width (s) and number of bins; the last bin collects TTC >= 50 s.
TTC_BIN_WIDTH = 0.05
TTC_BINS = 1000


@dataclass(frozen=True)
class SignalTiming:
    """Signal timing: green time per decision and the change interval between two phases.

    Attributes:
        green: Minimum green (s): what controllers run a phase for between two decisions.
        yellow: Yellow time (s) on a phase change. During yellow a vehicle that can stop stops.
        all_red: All-red time (s) after the yellow.
    """

    green: float = 30.0
    yellow: float = 3.0
    all_red: float = 2.0

    def __post_init__(self) -> None:
        if not self.green > 0:
            raise ConfigError(f"signal timing: green must be > 0 s, got {self.green}")
        for name in ("yellow", "all_red"):
            value = getattr(self, name)
            if not value >= 0:
                raise ConfigError(f"signal timing: {name} must be >= 0 s, got {value}")

    @property
    def change_time(self) -> float:
        """Seconds from a phase-change request to the new green (yellow + all-red)."""
        return self.yellow + self.all_red


#: Named timing presets: the paper's (30 s green, 3 s yellow, 2 s all-red) and LLMLight's
#: (30 s decisions, 5 s yellow, no all-red).
TIMING_PRESETS: dict[str, SignalTiming] = {
    "paper": SignalTiming(30.0, 3.0, 2.0),
    "llmlight": SignalTiming(30.0, 5.0, 0.0),
}


def timing_preset(name: str) -> SignalTiming:
    """The :class:`SignalTiming` preset called ``name`` (``paper`` or ``llmlight``)."""
    try:
        return TIMING_PRESETS[name]
    except KeyError:
        valid = ", ".join(sorted(TIMING_PRESETS))
        raise ConfigError(f"unknown signal timing preset {name!r}; valid: {valid}") from None


def classify_phases(network: Network, inter: int) -> tuple[list[int], list[int]]:
    """Split intersection ``inter``'s light phases into greens and transitions.

    A phase is a *transition* (a yellow or clearance interval, not a green to choose) when every
    road link it makes available turns right, none included (an all-red), while another phase
    of the intersection serves a through or left movement. The datasets' phase 0 (right turns
    only, 5 s) is one; so is each short phase of a layout that alternates greens with all-red or
    right-turn-only intervals. Every other phase is a green.

    Args:
        network: The road network.
        inter: The intersection's index.

    Returns:
        ``(greens, transitions)``: local (file) phase indices of each kind, in file order.
    """
    lo = int(network.intersection_phase_offsets[inter])
    hi = int(network.intersection_phase_offsets[inter + 1])
    right_only = []
    for p in range(lo, hi):
        links = network.phase_roadlinks[
            network.phase_roadlink_offsets[p] : network.phase_roadlink_offsets[p + 1]
        ]
        right_only.append(bool(np.all(network.roadlink_type[links] == TURN_RIGHT)))
    if all(right_only):  # nothing but right turns anywhere: each phase is a green
        return list(range(hi - lo)), []
    greens = [k for k, r in enumerate(right_only) if not r]
    transitions = [k for k, r in enumerate(right_only) if r]
    return greens, transitions


def controlled_phases(network: Network, inter: int, phase_set: str) -> list[int]:
    """Local indices of the phases a controller may pick at intersection ``inter``.

    ``auto``: the green phases (:func:`classify_phases`); in the datasets' 9-phase layout (one
    transition, phase 0, then eight greens: four two-movement pairs, then four one-approach
    phases) the first four, the 4-phase setting of the benchmarks. ``4`` and ``8``: the first
    four or eight green phases. ``all``: every phase of the file, transitions included.

    Raises:
        ConfigError: For an unknown ``phase_set``, an intersection with fewer green phases than
            asked for, or one whose phases are all transitions (naming it and saying why).
    """
    if phase_set not in PHASE_SETS:
        raise ConfigError(f"phase_set must be one of {', '.join(PHASE_SETS)}; got {phase_set!r}")
    n = int(
        network.intersection_phase_offsets[inter + 1] - network.intersection_phase_offsets[inter]
    )
    if phase_set == "all":
        return list(range(n))
    greens, transitions = classify_phases(network, inter)
    name = network.intersection_ids[inter]
    if not greens:
        raise ConfigError(  # pragma: no cover - classify_phases never leaves none
            f"intersection {name}: none of its {n} phases is a green"
        )
    if phase_set == "auto":
        datasets_layout = transitions == [0] and len(greens) == 8
        return greens[:4] if datasets_layout else greens
    want = int(phase_set)
    if len(greens) < want:
        raise ConfigError(
            f"phase_set={phase_set!r} needs {want} green phases, but intersection {name} has "
            f"{len(greens)} (phases {greens}) besides {len(transitions)} transition phase(s) "
            f"{transitions} (all-red or right turns only)"
        )
    return greens[:want]


class Engine:
    """A CityFlow-compatible microscopic simulator over one scenario.

    Args:
        scenario: The road network and demand.
        dt: Step length in seconds (0.1 to 1.0; CityFlow's ``interval``).
        seed: Seed of the random draws: a vehicle's first lane where several lanes lead on to
            its route, the crossing priorities (the last tie-break), with ``lane_change`` the
            lane-change priorities, and with ``demand_noise`` the departure times. Where every
            entry road has one lane per route (most grids, the datasets) and ``demand_noise``
            is 0, different seeds give the same episode, as different seeds do in CityFlow.
        timing: Signal timing (yellow and all-red on a phase change; ``green`` is used by
            controllers and the env).
        phase_set: Which light phases controllers pick from (:func:`controlled_phases`):
            ``auto`` (the green phases, phases 1-4 in the datasets' 9-phase layout), ``4`` or
            ``8`` (the first four or eight greens), or ``all``; transitions (all-red or right
            turns only, :func:`classify_phases`) are not greens.
        horizon: Seconds of demand to lay out in advance (at most a week,
            :data:`c2t_env.limits.MAX_SECONDS`); stepping beyond extends it.
        turn_speed: Speed cap (m/s) on turning lane links.
        harsh_brake: Acceleration (m/s^2, negative) below which braking counts as harsh.
        lane_change: Vehicles change lanes, CityFlow's ``laneChange: true``
            (:mod:`c2t_env.core.lanechange`); off by default, as in CityFlow.
        crossing_yield: Vehicles give way where lane links cross or merge inside a junction, as
            in CityFlow (default). False lets them drive through each other: what a CityFlow
            build without ``Cross::canPass`` does, for measuring what yielding changes.
        demand_noise: Seconds of departure-time noise: each vehicle leaves at its flow time
            moved by a draw of the seed, uniform over the whole steps in
            ``[-demand_noise, +demand_noise]`` (never before time 0), so that seeds give
            different episodes of the same demand. 0 (default) keeps the flow file's
            schedule exactly, as CityFlow does.

    Raises:
        ConfigError: For an invalid option, or one out of the bounds of :mod:`c2t_env.limits`
            (a seed outside 0 to 2**32 - 1, signal times that are not finite multiples of
            ``dt``, demand whose queues or schedule within ``horizon`` would not fit memory).
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        dt: float = 1.0,
        seed: int = 0,
        timing: SignalTiming | None = None,
        phase_set: str = "auto",
        horizon: float = 3600.0,
        turn_speed: float = TURN_SPEED,
        harsh_brake: float = HARSH_BRAKE,
        lane_change: bool = False,
        crossing_yield: bool = True,
        demand_noise: float = 0.0,
    ) -> None:
        if not isinstance(scenario, Scenario):
            raise ConfigError(f"Engine needs a Scenario, got {type(scenario).__name__}")
        dt = limits.check_dt(dt)
        seed = limits.check_seed(seed)
        limits.check_seconds(horizon, dt, "horizon", positive=True)
        if turn_speed not in limits.SPEED:
            raise ConfigError(f"turn_speed must be {limits.SPEED.describe()}, got {turn_speed}")
        if not -limits.ACCELERATION.high <= harsh_brake < 0:
            raise ConfigError(
                f"harsh_brake must be < 0 and >= {-limits.ACCELERATION.high:g} m/s^2, "
                f"got {harsh_brake}"
            )
        if not 0.0 <= demand_noise <= MAX_DEMAND_NOISE:
            raise ConfigError(
                f"demand_noise must be between 0 and {MAX_DEMAND_NOISE:.0f} s, got {demand_noise}"
            )
        self.scenario = scenario
        self.network = scenario.network
        self.flows = scenario.flows
        self.dt = float(dt)
        self.timing = timing or TIMING_PRESETS["paper"]
        self.phase_set = phase_set
        self.turn_speed = float(turn_speed)
        self.harsh_brake = float(harsh_brake)
        self._seed = int(seed)
        self.lane_change = bool(lane_change)
        self.crossing_yield = bool(crossing_yield)
        self.demand_noise = float(demand_noise)
        for name in ("green", "yellow", "all_red"):
            value = getattr(self.timing, name)
            limits.check_signal_time(
                value, self.dt, f"signal timing {name}", positive=name == "green"
            )
        self._check_demand_fits(horizon)
        self._build_layout()
        # lane-change shadows: at most one per lane at a time is far more than ever seen
        self._n_pool = self.network.n_lanes if self.lane_change else 0
        self._horizon_steps = 0
        self._windows_checked = False
        self._extend_schedule(self._seconds_to_steps(horizon))
        self.reset(seed)

    # ------------------------------------------------------------------ construction
    def _check_demand_fits(self, horizon: float) -> None:
        """Refuse demand whose queues or schedule would not fit the engine's memory bounds
        (the loader refuses it in files; this catches ``Flows`` built by hand)."""
        flows = self.flows
        min_length = float(flows.vehicle[:, V_LENGTH].min()) if flows.n_flows else 5.0
        slots = self.network.queue_slots(min_length)
        if not slots <= limits.MAX_QUEUE_SLOTS:
            raise ConfigError(
                f"scenario {self.scenario.name!r}: vehicles {min_length:g} m long would need "
                f"{slots:,.0f} queue slots on its lanes; at most {limits.MAX_QUEUE_SLOTS:,} "
                "(c2t_env.limits.MAX_QUEUE_SLOTS)"
            )
        limits.check_vehicles(flows, horizon, f"horizon={horizon:g} s", repr(self.scenario.name))

    def _seconds_to_steps(self, seconds: float) -> int:
        steps = seconds / self.dt
        n = round(steps)
        if abs(steps - n) > 1e-6:
            raise ConfigError(f"{seconds} s is not a whole number of steps of dt={self.dt} s")
        return int(n)

    def _build_layout(self) -> None:
        net = self.network
        self.crosses = build_crosses(net)  # first: it checks the lane-link geometry
        n_lanes = net.n_lanes
        n_links = net.n_lanelinks
        n_drv = n_lanes + n_links
        # signals: non-virtual intersections with light phases
        signals = net.signalized
        self.signal_intersections = signals
        self.signal_ids = tuple(net.intersection_ids[i] for i in signals)
        inter_signal = np.full(net.n_intersections, -1, dtype=np.int32)
        inter_signal[signals] = np.arange(len(signals), dtype=np.int32)
        green_offsets = [0]
        green_phases: list[int] = []
        self.signal_transition_phases = tuple(
            tuple(classify_phases(net, int(i))[1]) for i in signals
        )
        for i in signals:
            local = controlled_phases(net, int(i), self.phase_set)
            green_phases.extend(int(net.intersection_phase_offsets[i]) + k for k in local)
            green_offsets.append(len(green_phases))
        self.signal_green_offsets = np.asarray(green_offsets, dtype=np.int32)
        self.signal_green_phases = np.asarray(green_phases, dtype=np.int32)
        self.n_green_phases = np.diff(self.signal_green_offsets).astype(np.int32)
        rl_lo = net.intersection_roadlink_offsets[signals]
        rl_hi = net.intersection_roadlink_offsets[signals + 1]
        sig_rl_offsets = np.concatenate([[0], np.cumsum(rl_hi - rl_lo)]).astype(np.int32)
        sig_rl = (
            np.concatenate([np.arange(a, b) for a, b in zip(rl_lo, rl_hi, strict=True)])
            if len(signals)
            else np.zeros(0)
        ).astype(np.int32)
        roadlink_signal = inter_signal[net.roadlink_intersection].astype(np.int32)
        #: signal at the end of each road (whose incoming lanes its lanes are), or -1
        self.road_end_signal = inter_signal[net.road_end].astype(np.int32)

        # drivables
        link_start = net.lanelink_start_lane
        link_end = net.lanelink_end_lane
        drv_length = np.concatenate([net.lane_length, net.lanelink_length]).astype(np.float64)
        link_speed = np.minimum(net.lane_max_speed[link_start], net.lane_max_speed[link_end])
        drv_max_speed = np.concatenate([net.lane_max_speed, link_speed]).astype(np.float64)
        lane_end_inter = net.road_end[net.lane_road]
        lane_owner = inter_signal[lane_end_inter]
        link_owner = inter_signal[net.roadlink_intersection[net.lanelink_roadlink]]
        drv_owner = np.concatenate([lane_owner, link_owner]).astype(np.int32)
        drv_incoming = np.concatenate([lane_owner >= 0, np.zeros(n_links, bool)]).astype(np.int8)
        min_len = float(self.flows.vehicle[:, V_LENGTH].min()) if self.flows.n_flows else 5.0
        capacity = (np.ceil(drv_length / min_len) + 8).astype(np.int32)
        ring_offset = np.concatenate([[0], np.cumsum(capacity)[:-1]]).astype(np.int32)
        self._ring_size = int(capacity.sum())

        link_type = net.roadlink_type[net.lanelink_roadlink]
        priority = np.select(
            [link_type == GO_STRAIGHT, link_type == TURN_LEFT, link_type == TURN_RIGHT], [0, 1, 2]
        ).astype(np.int32)

        self._drv = {
            "drv_length": drv_length,
            "drv_max_speed": drv_max_speed,
            "drv_inv_max_speed": 1.0 / drv_max_speed,
            "drv_owner": drv_owner,
            "drv_incoming": drv_incoming,
            "ring_offset": ring_offset,
            "ring_capacity": capacity,
            "lane_index": net.lane_index.astype(np.int32),
            "lane_road_lanes": np.diff(net.road_lane_offsets)[net.lane_road].astype(np.int32),
            "lane_width": net.lane_width.astype(np.float64),
            "lane_out_offsets": net.lane_out_offsets.astype(np.int32),
            "lane_out_links": net.lane_out_lanelinks.astype(np.int32),
            "link_start_lane": link_start.astype(np.int32),
            "link_end_lane": link_end.astype(np.int32),
            "link_roadlink": net.lanelink_roadlink.astype(np.int32),
            "link_is_turn": (link_type != GO_STRAIGHT),
            "link_priority": priority,
            "link_cross_offsets": self.crosses.link_offsets,
            "link_cross": self.crosses.link_cross,
            "link_cross_slot": self.crosses.link_slot,
            "cross_link": self.crosses.links,
            "cross_distance": self.crosses.distance,
            "roadlink_signal": roadlink_signal,
            "signal_green_offsets": self.signal_green_offsets,
            "signal_green_phases": self.signal_green_phases,
            "signal_roadlink_offsets": sig_rl_offsets,
            "signal_roadlinks": sig_rl,
            "phase_roadlink_offsets": net.phase_roadlink_offsets.astype(np.int32),
            "phase_roadlinks": net.phase_roadlinks.astype(np.int32),
        }
        self._build_routes()

        self.n_drivables = n_drv

    def _build_routes(self) -> None:
        """Unique routes and CityFlow's lane choice at each junction of each route."""
        net = self.network
        flows = self.flows
        max_lanes = int(np.diff(net.road_lane_offsets).max()) if net.n_roads else 1
        # lane links from each lane grouped by end road
        out_by_road: dict[int, dict[int, list[int]]] = {}
        for lane in range(net.n_lanes):
            links = net.lane_out_lanelinks[
                net.lane_out_offsets[lane] : net.lane_out_offsets[lane + 1]
            ]
            groups: dict[int, list[int]] = {}
            for link in links.tolist():
                road = int(net.lane_road[net.lanelink_end_lane[link]])
                groups.setdefault(road, []).append(link)
            out_by_road[lane] = groups
        lists = (
            net.road_lane_offsets.tolist(),
            net.lanelink_end_lane.tolist(),
            net.lane_index.tolist(),
        )
        route_ids: dict[tuple[int, ...], int] = {}
        flow_route = np.empty(flows.n_flows, dtype=np.int32)
        route_offsets = [0]
        route_roads: list[int] = []
        link_offsets: list[int] = []
        link_table: list[int] = []
        first_lanes: list[np.ndarray] = []
        for f in range(flows.n_flows):
            route = tuple(flows.route(f).tolist())
            rid = route_ids.get(route)
            if rid is None:
                rid = len(route_ids)
                route_ids[route] = rid
                route_roads.extend(route)
                route_offsets.append(len(route_roads))
                link_offsets.append(len(link_table))
                table, first = self._route_table(route, out_by_road, max_lanes, lists)
                link_table.extend(table)
                first_lanes.append(first)
            flow_route[f] = rid
        self._max_lanes = max_lanes
        self._flow_route = flow_route
        self._route_first_lanes = first_lanes
        self._routes = {
            "route_offsets": np.asarray(route_offsets, dtype=np.int32),
            "route_roads": np.asarray(route_roads, dtype=np.int32),
            "route_link_offsets": np.asarray([*link_offsets, len(link_table)], dtype=np.int32),
            "route_link_table": np.asarray(link_table if link_table else [-1], dtype=np.int32),
        }

    def _route_table(
        self, route: tuple[int, ...], out_by_road: dict, max_lanes: int, lists: tuple
    ) -> tuple[list[int], np.ndarray]:
        # lists: the network's road_lane_offsets, lanelink_end_lane and lane_index as Python
        # lists (a numpy scalar read per lane and link made this most of Engine construction)
        road_lane_offsets, lanelink_end_lane, lane_index = lists
        n = len(route)

        def lanes_of(road: int) -> range:
            return range(road_lane_offsets[road], road_lane_offsets[road + 1])

        # feasible[i]: lanes of route[i] from which the rest of the route can be driven
        feasible: list[set[int]] = [set() for _ in range(n)]
        feasible[n - 1] = set(lanes_of(route[n - 1]))
        table = [-1] * (max(n - 1, 0) * max_lanes)
        for i in range(n - 2, -1, -1):
            for lane in lanes_of(route[i]):
                best, best_diff = -1, None
                for link in out_by_road[lane].get(route[i + 1], ()):
                    end = lanelink_end_lane[link]
                    if end not in feasible[i + 1]:
                        continue
                    diff = abs(lane_index[end] - lane_index[lane])
                    if best_diff is None or diff < best_diff:
                        best, best_diff = link, diff
                if best >= 0:
                    feasible[i].add(lane)
                    table[i * max_lanes + lane_index[lane]] = best
        first = np.asarray(sorted(feasible[0]) or list(lanes_of(route[0])), dtype=np.int32)
        return table, first

    def _extend_schedule(self, n_steps: int) -> None:
        """Lay out emissions for the first ``n_steps`` steps (keeps earlier vehicles' order)."""
        if n_steps <= self._horizon_steps:
            return
        flows = self.flows
        noise = round(self.demand_noise / self.dt)
        veh_flow, veh_step = kernels.emission_steps(
            flows.interval.astype(np.float64),
            flows.start_time.astype(np.float64),
            flows.end_time.astype(np.float64),
            self.dt,
            n_steps + noise,
        )
        if not self._windows_checked:  # once per scenario and dt: reseeds and twins share it
            _warn_stepped_over(flows, veh_flow, self.dt, n_steps)
            self._windows_checked = True
        if noise:
            # each vehicle's shift is drawn by its place in the flow schedule, which does not
            # depend on how far ahead it is laid out; the vehicles leaving before n_steps, in
            # order of (shifted step, schedule place), are then a prefix of any longer layout
            shift = np.floor(_block_draws(self._seed, 2, 0, len(veh_step)) * (2 * noise + 1))
            moved = np.maximum(veh_step + shift.astype(np.int64) - noise, 0)
            order = np.argsort(moved, kind="stable")
            order = order[moved[order] < n_steps]
            veh_flow, veh_step = veh_flow[order], moved[order]
        old = getattr(self, "_veh_flow", np.zeros(0, dtype=np.int32))
        n_old = len(old)
        if n_old and not np.array_equal(veh_flow[:n_old], old):
            raise RuntimeError("emission schedule is not a prefix extension")  # pragma: no cover
        first_lane = np.empty(len(veh_flow), dtype=np.int32)
        if n_old:
            first_lane[:n_old] = self._veh_first_lane
        routes = self._flow_route[veh_flow[n_old:]]
        draws = _block_draws(self._seed, 0, n_old, len(veh_flow))
        for j, (rid, u) in enumerate(zip(routes.tolist(), draws.tolist(), strict=True)):
            cands = self._route_first_lanes[rid]
            first_lane[n_old + j] = cands[int(u * len(cands))] if len(cands) > 1 else cands[0]
        # CityFlow's distinct random priorities (the last tie-break at a crossing)
        priority = np.empty(len(veh_flow), dtype=np.int64)
        if n_old:
            priority[:n_old] = self._veh_priority
        priority[n_old:] = (
            _block_draws(self._seed, 1, n_old, len(veh_flow)) * float(2**62)
        ).astype(np.int64)
        self._veh_flow = veh_flow
        self._veh_step = veh_step
        self._veh_first_lane = first_lane
        self._veh_priority = priority
        route_len = np.diff(self._routes["route_offsets"])[self._flow_route[veh_flow]]
        visit_offset = np.concatenate([[0], np.cumsum(route_len)]).astype(np.int64)
        self._horizon_steps = n_steps
        n_real = len(veh_flow)
        n_pool = self._n_pool
        params = np.ascontiguousarray(self.flows.vehicle[veh_flow], dtype=np.float64)
        vmax = params[:, V_MAX_SPEED]
        approach = vmax * vmax / params[:, V_USUAL_NEG_ACC] / 2.0 + vmax * self.dt * 2.0
        veh_route = self._flow_route[veh_flow]
        pool_rows = {
            "veh_route": np.zeros(n_pool, dtype=np.int32),
            "veh_first_lane": np.zeros(n_pool, dtype=np.int32),
            "veh_emit_step": np.full(n_pool, np.iinfo(np.int64).max, dtype=np.int64),
            "veh_params": np.ones((n_pool, params.shape[1])),
            "veh_approach": np.zeros(n_pool),
            "veh_inv_max_speed": np.zeros(n_pool),
            "veh_priority": np.zeros(n_pool, dtype=np.int64),
        }
        if n_old and n_pool:  # shadows made so far keep their rows
            for name in pool_rows:
                pool_rows[name] = getattr(self._static, name)[n_old:].copy()
        real_rows = {
            "veh_route": veh_route,
            "veh_first_lane": first_lane,
            "veh_emit_step": veh_step,
            "veh_params": params,
            "veh_approach": approach,
            "veh_inv_max_speed": 1.0 / vmax,
            "veh_priority": priority,
        }
        rows = {name: np.concatenate([real_rows[name], pool_rows[name]]) for name in real_rows}
        self._static = Static(
            dt=self.dt,
            n_lanes=self.network.n_lanes,
            max_lanes=self._max_lanes,
            yield_steps_yellow=round(self.timing.yellow / self.dt),
            yield_steps_all_red=round(self.timing.all_red / self.dt),
            turn_speed=self.turn_speed,
            yield_distance=YIELD_DISTANCE,
            harsh_brake=self.harsh_brake,
            stop_speed=STOP_SPEED,
            ttc_bin_width=TTC_BIN_WIDTH,
            **self._drv,
            **self._routes,
            **rows,
            veh_visit_offset=visit_offset,
            n_real=n_real,
            lane_change=self.lane_change,
            crossing_yield=self.crossing_yield,
            lc_seed=self._seed,
        )
        if hasattr(self, "_dyn") and n_old:
            self._dyn = self._grow_dynamic(self._dyn, n_old, len(veh_flow))

    def _new_dynamic(self, n_real: int) -> Dynamic:
        net = self.network
        n_sig = len(self.signal_intersections)
        n_crosses = self.crosses.n_crosses
        n_visits = int(self._static.veh_visit_offset[n_real])
        n_pool = self._n_pool
        n_vehicles = n_real + n_pool  # the schedule's vehicles, then the lane-change shadow pool
        return Dynamic(
            veh_state=np.full(n_vehicles, PENDING, dtype=np.int8),
            veh_drivable=np.full(n_vehicles, -1, dtype=np.int32),
            veh_route_pos=np.zeros(n_vehicles, dtype=np.int32),
            veh_next_link=np.full(n_vehicles, -1, dtype=np.int32),
            veh_dis=np.zeros(n_vehicles),
            veh_speed=np.zeros(n_vehicles),
            veh_acc=np.zeros(n_vehicles),
            veh_next_speed=np.zeros(n_vehicles),
            veh_enter_time=np.full(n_vehicles, -1.0),
            veh_finish_time=np.full(n_vehicles, -1.0),
            veh_distance=np.zeros(n_vehicles),
            veh_free_time=np.zeros(n_vehicles),
            veh_stops=np.zeros(n_vehicles, dtype=np.int32),
            veh_wait=np.zeros(n_vehicles),
            veh_wait_total=np.zeros(n_vehicles),
            veh_link_wait=np.zeros(n_vehicles),
            veh_flags=np.zeros(n_vehicles, dtype=np.int8),
            veh_wait_next=np.full(n_vehicles, -1, dtype=np.int32),
            ring=np.full(self._ring_size, -1, dtype=np.int32),
            ring_head=np.zeros(self.n_drivables, dtype=np.int32),
            ring_count=np.zeros(self.n_drivables, dtype=np.int32),
            wait_head=np.full(net.n_lanes, -1, dtype=np.int32),
            wait_tail=np.full(net.n_lanes, -1, dtype=np.int32),
            wait_count=np.zeros(net.n_lanes, dtype=np.int32),
            signal_phase=np.zeros(n_sig, dtype=np.int32),
            signal_target=np.zeros(n_sig, dtype=np.int32),
            signal_mode=np.full(n_sig, MODE_GREEN, dtype=np.int8),
            signal_timer=np.zeros(n_sig, dtype=np.int32),
            signal_elapsed=np.zeros(n_sig),
            roadlink_light=np.full(net.n_roadlinks, GREEN, dtype=np.int8),
            counters=np.zeros(N_COUNTERS, dtype=np.int64),
            totals=np.zeros(N_TOTALS),
            ttc_hist=np.zeros(TTC_BINS + 1, dtype=np.int64),
            signal_ttc_hist=np.zeros((n_sig, TTC_BINS + 1), dtype=np.int64),
            signal_interval=np.zeros((n_sig, N_INTERVAL)),
            veh_leader=np.full(n_vehicles, -1, dtype=np.int32),
            veh_gap=np.zeros(n_vehicles),
            veh_prev_drivable=np.full(n_vehicles, -1, dtype=np.int32),
            veh_link_enter_step=np.full(n_vehicles, kernels.NOT_ON_LINK, dtype=np.int64),
            veh_blocker=np.full(n_vehicles, -1, dtype=np.int32),
            veh_next_blocker=np.full(n_vehicles, -1, dtype=np.int32),
            cross_notify_veh=np.full((n_crosses, 2), -1, dtype=np.int32),
            cross_notify_dist=np.zeros((n_crosses, 2)),
            visit_enter=np.full(n_visits, -1.0),
            visit_leave=np.full(n_visits, -1.0),
            signal_was_empty=np.ones(n_sig, dtype=np.int8),
            lane_stopped=np.zeros(net.n_lanes, dtype=np.int32),
            lane_wait=np.zeros(net.n_lanes),
            lane_front=np.full(net.n_lanes, -1, dtype=np.int32),
            move_vehicle=np.zeros(max(n_vehicles, 1), dtype=np.int32),
            move_key=np.zeros(max(n_vehicles, 1)),
            front_scratch=np.zeros(max(self.n_drivables, 1), dtype=np.int32),
            veh_partner=np.full(n_vehicles, -1, dtype=np.int32),
            veh_lc_target=np.full(n_vehicles, -1, dtype=np.int32),
            veh_lc_from=np.full(n_vehicles, -1, dtype=np.int32),
            veh_lc_dir=np.zeros(n_vehicles, dtype=np.int8),
            veh_lc_offset=np.zeros(n_vehicles),
            veh_lc_signal=np.zeros(n_vehicles, dtype=np.int8),
            veh_lc_recv=np.full(n_vehicles, -1, dtype=np.int32),
            veh_lc_leader=np.full(n_vehicles, -1, dtype=np.int32),
            veh_lc_follower=np.full(n_vehicles, -1, dtype=np.int32),
            veh_lc_leader_gap=np.zeros(n_vehicles),
            veh_lc_follower_gap=np.zeros(n_vehicles),
            veh_lc_last_change=np.zeros(n_vehicles),
            shadow_free=np.arange(n_real + n_pool - 1, n_real - 1, -1, dtype=np.int32),
            lc_buffer=np.zeros(max(n_vehicles, 1), dtype=np.int32),
        )

    def _grow_dynamic(self, dy: Dynamic, n_old: int, n_new: int) -> Dynamic:
        """The state with the schedule grown from ``n_old`` to ``n_new`` vehicles: the shadow
        pool moves up behind the new vehicles, and every reference to a shadow with it."""
        fresh = self._new_dynamic(n_new)
        shift = n_new - n_old
        fields = {}
        for name in Dynamic._fields:
            old, new = getattr(dy, name), getattr(fresh, name)
            if name.startswith(("veh_", "visit_")):
                if name.startswith("veh_"):
                    new[:n_old] = old[:n_old]
                    new[n_new:] = old[n_old:]
                else:
                    new[: len(old)] = old
                fields[name] = new
            elif name in ("move_vehicle", "move_key", "lc_buffer"):  # scratch, kept as it was
                new[: len(old)] = old
                fields[name] = new
            else:
                fields[name] = old
        for name in _VEHICLE_REFERENCES:
            ids = fields[name]
            ids[ids >= n_old] += shift
        return Dynamic(**fields)

    # ------------------------------------------------------------------ episode control
    def reset(self, seed: int | None = None) -> None:
        """Start over at time 0 (with a new seed for the first-lane draws, if given)."""
        if seed is not None and int(seed) != self._seed:
            self._seed = int(seed)
            horizon = self._horizon_steps
            self._horizon_steps = 0
            del self._veh_flow
            self._extend_schedule(horizon)
        self._dyn = self._new_dynamic(len(self._veh_flow))
        # every signal starts settled in its first green phase
        for s in range(len(self.signal_intersections)):
            kernels.set_signal_lights(self._static, self._dyn, s)
        self.decisions = np.zeros(len(self.signal_intersections), dtype=np.int64)
        self.switches = np.zeros(len(self.signal_intersections), dtype=np.int64)

    @property
    def seed(self) -> int:
        """The seed of the current episode's random draws."""
        return self._seed

    @property
    def time(self) -> float:
        """Simulated seconds since the last reset."""
        return float(self._dyn.counters[C_STEP]) * self.dt

    @property
    def steps(self) -> int:
        """Steps simulated since the last reset."""
        return int(self._dyn.counters[C_STEP])

    def step(self, seconds: float) -> None:
        """Advance the simulation by ``seconds`` (a whole number of steps) in one kernel call."""
        self.run_steps(self._seconds_to_steps(seconds))

    def run_steps(self, n_steps: int) -> None:
        """Advance the simulation by ``n_steps`` steps of ``dt``."""
        self.ensure_horizon(n_steps)
        kernels.simulate(self._static, self._dyn, n_steps)

    def ensure_horizon(self, n_steps: int) -> bool:
        """Lay demand out far enough for ``n_steps`` more steps; True if the state arrays were
        replaced by larger ones (a batch holding them must take the new ones)."""
        if n_steps < 0:
            raise ConfigError(f"cannot step a negative number of steps ({n_steps})")
        end = self.steps + n_steps
        if end <= self._horizon_steps:
            return False
        self._extend_schedule(max(end, 2 * self._horizon_steps))
        return True

    def spawn(self, seed: int) -> Engine:
        """Another engine on the same scenario and options with its own seed and state, sharing
        this one's read-only layout (drivables, crossings, routes) instead of rebuilding it."""
        twin = copy.copy(self)
        twin._seed = int(seed)
        twin._horizon_steps = 0
        del twin._veh_flow, twin._dyn
        twin._extend_schedule(self._horizon_steps)
        twin.reset()
        return twin

    # ------------------------------------------------------------------ signals
    @property
    def n_signals(self) -> int:
        """Number of signalised intersections (traffic-light controllers)."""
        return len(self.signal_intersections)

    def set_phases(self, phases: np.ndarray | list[int]) -> np.ndarray:
        """Request a green phase per signal (index into its green phases; -1 = no request).

        Counts one decision per signal with a request, and a switch where the phase changes.

        Returns:
            ``bool[n_signals]``: where a phase change started.
        """
        req = np.asarray(phases, dtype=np.int64)
        if req.shape != (self.n_signals,):
            raise ConfigError(f"set_phases needs {self.n_signals} phase indices, got {req.shape}")
        bad = (req >= self.n_green_phases) | (req < -1)
        if bad.any():
            s = int(np.flatnonzero(bad)[0])
            raise ConfigError(
                f"phase {int(req[s])} for signal {self.signal_ids[s]} is out of range: it has "
                f"{int(self.n_green_phases[s])} green phases (0..{int(self.n_green_phases[s]) - 1})"
            )
        switched = np.zeros(self.n_signals, dtype=np.int8)
        kernels.request_phases(self._static, self._dyn, req.astype(np.int32), switched)
        self.decisions += req >= 0
        self.switches += switched.astype(bool)
        return switched.astype(bool)

    @property
    def current_phases(self) -> np.ndarray:
        """Index (into its green phases) of each signal's current phase, ``int32[n_signals]``."""
        return self._dyn.signal_phase.copy()

    @property
    def target_phases(self) -> np.ndarray:
        """Phase each signal is changing to (its current phase when settled)."""
        return self._dyn.signal_target.copy()

    @property
    def signal_modes(self) -> np.ndarray:
        """0 green, 1 yellow, 2 all-red, per signal, ``int8[n_signals]``."""
        return self._dyn.signal_mode.copy()

    @property
    def phase_elapsed(self) -> np.ndarray:
        """Seconds since each signal's current phase turned green, ``float64[n_signals]``."""
        return self._dyn.signal_elapsed.copy()

    def green_phase_ids(self, signal: int) -> np.ndarray:
        """Local (file) phase indices of a signal's green phases."""
        inter = self.signal_intersections[signal]
        lo = self.signal_green_offsets[signal]
        hi = self.signal_green_offsets[signal + 1]
        return self.signal_green_phases[lo:hi] - self.network.intersection_phase_offsets[inter]

    @property
    def roadlink_light(self) -> np.ndarray:
        """0 red, 1 green, 2 yellow per road link, ``int8[n_roadlinks]``."""
        return self._dyn.roadlink_light.copy()

    # ------------------------------------------------------------------ read-outs
    @property
    def state(self) -> Dynamic:
        """The raw dynamic arrays (read-only use; see :mod:`c2t_env.core.state`)."""
        return self._dyn

    @property
    def static(self) -> Static:
        """The raw static arrays (see :mod:`c2t_env.core.state`)."""
        return self._static

    @property
    def vehicle_flow(self) -> np.ndarray:
        """Flow index of every vehicle of the schedule, in emission order."""
        return self._veh_flow

    def counts(self) -> dict[str, int]:
        """Vehicles emitted, waiting to enter, running and finished so far."""
        c = self._dyn.counters
        return {
            "emitted": int(c[C_EMITTED]),
            "waiting": int(c[C_WAITING]),
            "running": int(c[C_RUNNING]),
            "finished": int(c[C_FINISHED]),
            "shadows": int(c[C_SHADOWS]),
        }

    def average_travel_time(self) -> float:
        """ATT as CityFlow's engine defines it.

        (sum of finished trips' times + sum over every emitted, unfinished vehicle of
        now - emission time) / (finished + unfinished). 0 when no vehicle was emitted.
        """
        dy = self._dyn
        emitted = int(dy.counters[C_EMITTED])
        if emitted == 0:
            return 0.0
        now = self.time
        state = dy.veh_state[:emitted]
        unfinished = state != 3
        total = dy.totals[T_TRAVEL_TIME_FINISHED] + float(
            np.sum(now - dy.veh_enter_time[:emitted][unfinished])
        )
        return total / emitted

    def lane_vehicle_counts(self) -> np.ndarray:
        """Vehicles on each lane (not counting entry buffers), ``int32[n_lanes]``."""
        return self._dyn.ring_count[: self.network.n_lanes].copy()

    def lane_waiting_counts(self) -> np.ndarray:
        """Vehicles slower than 0.1 m/s on each lane, ``int32[n_lanes]``."""
        return self.lane_stop_stats()[0].copy()

    def lane_stop_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """Per lane: stopped vehicles (< 0.1 m/s) and the sum of their current waiting times (s).

        Refreshed by the kernel at the end of every step call (read-only views).
        """
        return self._dyn.lane_stopped, self._dyn.lane_wait

    def lane_front_vehicles(self) -> np.ndarray:
        """Index of the vehicle nearest each lane's end, or -1, ``int32[n_lanes]``."""
        return self._dyn.lane_front.copy()

    def entry_buffer_counts(self) -> np.ndarray:
        """Vehicles waiting to enter each lane, ``int32[n_lanes]``."""
        return self._dyn.wait_count.copy()

    def running_vehicles(self) -> tuple[np.ndarray, np.ndarray]:
        """Running vehicles and their drivables, drivable by drivable, front first."""
        n = int(self._dyn.counters[C_RUNNING])
        veh = np.zeros(n, dtype=np.int32)
        drv = np.zeros(n, dtype=np.int32)
        got = kernels.gather_vehicles(self._static, self._dyn, veh, drv)
        return veh[:got], drv[:got]

    def begin_interval(self, signals: np.ndarray | None = None) -> None:
        """Zero the per-signal statistics of the current decision interval.

        Args:
            signals: Boolean mask or indices of the signals to reset (default: all).
        """
        if signals is None:
            self._dyn.signal_interval[:] = 0.0
            self._dyn.signal_ttc_hist[:] = 0
        else:
            self._dyn.signal_interval[signals] = 0.0
            self._dyn.signal_ttc_hist[signals] = 0

    def oscillation_index(self) -> float:
        """Phase switches per decision over all signals since reset, in [0, 1]."""
        decisions = int(self.decisions.sum())
        return float(self.switches.sum()) / decisions if decisions else 0.0

    def __repr__(self) -> str:
        return (
            f"Engine({self.scenario.name!r}, signals={self.n_signals}, lanes="
            f"{self.network.n_lanes}, vehicles={len(self._veh_flow)}, t={self.time:g} s)"
        )


_DRAW_BLOCK = 4096

#: Dynamic fields that hold vehicle indices (shifted with the shadow pool when the schedule grows).
_VEHICLE_REFERENCES = (
    "ring",
    "veh_leader",
    "veh_blocker",
    "veh_next_blocker",
    "veh_partner",
    "veh_lc_recv",
    "veh_lc_leader",
    "veh_lc_follower",
    "cross_notify_veh",
    "lane_front",
    "shadow_free",
)


def _warn_stepped_over(flows, veh_flow: np.ndarray, dt: float, n_steps: int) -> None:
    """Warn when flows that start within the first ``n_steps`` steps emit nothing: a window
    (``startTime`` to ``endTime``) that no step's clock falls in. CityFlow's clock is a running
    sum of ``dt``, which at ``dt`` < 1 s misses whole seconds by a rounding error, so a
    one-vehicle flow (``startTime == endTime``, as in the real datasets) is stepped over;
    CityFlow does the same, and the engine reproduces it."""
    horizon = (n_steps - 1) * dt
    end = flows.end_time
    windowed = (end != -1.0) & (flows.start_time <= horizon)
    if not windowed.any():
        return
    emitted = np.bincount(veh_flow, minlength=len(end)) > 0
    silent = windowed & ~emitted
    if silent.any():
        warnings.warn(
            f"{int(silent.sum())} of {int(windowed.sum())} flows with an endTime that start in "
            f"the first {horizon:g} s emit no vehicle at dt {dt:g} s: the clock (a running sum "
            f"of dt, as CityFlow's) never falls in their startTime-endTime window (e.g. "
            f"startTime == endTime). CityFlow at this interval emits the same vehicles. Use "
            f"dt 1 s for these flows, or widen their windows to at least dt.",
            UserWarning,
            stacklevel=3,
        )


def _block_draws(seed: int, stream: int, start: int, stop: int) -> np.ndarray:
    """Uniform draws for vehicles ``start..stop-1``: vehicle ``i`` always gets the same draw for a
    seed, however far ahead the schedule is laid out (one generator per block of vehicles).
    ``stream`` 0 draws the first lanes, 1 the crossing priorities, 2 the departure noise."""
    out = np.empty(stop - start)
    for block in range(start // _DRAW_BLOCK, (stop - 1) // _DRAW_BLOCK + 1 if stop > start else 0):
        lo = block * _DRAW_BLOCK
        key = [seed, block] if stream == 0 else [seed, block, stream]
        values = np.random.default_rng(key).random(_DRAW_BLOCK)
        a, b = max(lo, start), min(lo + _DRAW_BLOCK, stop)
        out[a - start : b - start] = values[a - lo : b - lo]
    return out
