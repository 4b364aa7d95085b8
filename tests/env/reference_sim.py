"""A slow, plainly written pure-Python twin of the numba core (tests only).

Two parts:

* CityFlow's scalar rules, written straight from ``REFERENCE.md`` section 1 and CityFlow's
  ``Vehicle::getNoCollisionSpeed``, ``getCarFollowSpeed``, ``getStopBeforeSpeed``,
  ``getReachSteps``, ``canYield``, ``Cross::canPass`` and ``Flow::nextStep``, for the scalar tests
  of ``test_kernels.py``;
* :class:`ReferenceSim`, a whole simulator with the step of CityFlow's ``Engine::nextStep``
  (emission, entry, cross notification, synchronous speed decision with the junction rules and
  the yield at crossings, trapezoid movement with transfers, leaders, signals), written from
  CityFlow's source with Python lists per drivable and one object per vehicle. It builds its own
  router (CityFlow's closest-lane rule), emission schedule, signal lights and junction crossings
  (``Intersection::initCrosses`` in plain Python) from the scenario; it takes from the engine
  only the randomness the engine drew (each vehicle's first lane and crossing priority) and the
  tie order of crosses at equal distances (libstdc++'s ``std::sort``, :mod:`c2t_env.crossings`).

Nothing here is fast; it is meant for a few hundred vehicles and a few hundred steps.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from c2t_env.crossings import std_sort
from c2t_env.metrics import llmlight_travel_time
from c2t_env.scenarios.loader import parse_flows, parse_roadnet
from c2t_env.scenarios.network import (
    GO_STRAIGHT,
    TURN_LEFT,
    TURN_RIGHT,
    V_HEADWAY,
    V_LENGTH,
    V_MAX_NEG_ACC,
    V_MAX_POS_ACC,
    V_MAX_SPEED,
    V_MIN_GAP,
    V_USUAL_NEG_ACC,
    V_USUAL_POS_ACC,
    Scenario,
)
from c2t_env.scenarios.synthetic import DEFAULT_VEHICLE, grid_roadnet, poisson_demand

PENDING, WAITING, RUNNING, FINISHED = 0, 1, 2, 3
RED, GREEN, YELLOW = 0, 1, 2
MODE_GREEN, MODE_YELLOW, MODE_ALL_RED = 0, 1, 2
EPS = 1e-8  # CityFlow's eps in getStopBeforeSpeed
NOT_ON_LINK = 2147483647  # CityFlow's enterLaneLinkTime off lane links
YIELD_DISTANCE = 5.0  # VehicleInfo::yieldDistance
# RoadLinkType: go_straight 3 > turn_left 2 > turn_right 1 (the higher goes first at a crossing)
CITYFLOW_TYPE = {GO_STRAIGHT: 3, TURN_LEFT: 2, TURN_RIGHT: 1}

# An earlier kernel returned 0 from the stop-before rule for a standing vehicle before CityFlow's
# "can I accelerate and still stop" check; the kernel now follows CityFlow. ``True`` replays the
# old rule (kept so that a test can show the twin tells the two apart).
KERNEL_STANDING_STAYS = False


# --------------------------------------------------------------------------- scalar CityFlow rules
def no_collision_speed(v_lead, dec_lead, v_follow, dec_follow, gap, dt, target_gap):
    """CityFlow's getNoCollisionSpeed."""
    c = v_follow * dt / 2 + target_gap - 0.5 * v_lead * v_lead / dec_lead - gap
    a = 0.5 / dec_follow
    b = 0.5 * dt
    if b * b < 4 * a * c:
        return -100.0
    v1 = 0.5 / a * (math.sqrt(b * b - 4 * a * c) - b)
    v2 = 2 * v_lead - dec_lead * dt + 2 * (gap - target_gap) / dt
    return min(v1, v2)


def car_follow_speed(
    speed, max_neg, usual_neg, min_gap, headway, lead_speed, lead_max_neg, lead_usual_neg, gap, dt
):
    """CityFlow's getCarFollowSpeed: items 2-4 of REFERENCE.md section 1."""
    v = no_collision_speed(lead_speed, lead_max_neg, speed, max_neg, gap, dt, 0.0)
    v = min(v, no_collision_speed(lead_speed, lead_usual_neg, speed, usual_neg, gap, dt, min_gap))
    d = max(0.0, speed - lead_speed)
    return min(v, (gap + (lead_speed + d / 2) * dt - speed * dt / 2) / (headway + dt / 2))


def stop_before_speed(speed, usual_pos, usual_neg, distance, dt):
    """CityFlow's getStopBeforeSpeed (``-inf`` where C++ divides by a zero ``takeInterval``)."""
    nxt = speed + usual_pos * dt
    if (speed + nxt) * dt / 2 + nxt * nxt / (2 * usual_neg) < distance:
        return nxt
    t = 2 * distance / (speed + EPS) / dt
    if t >= 1:
        return speed - speed / int(t)
    if t == 0:
        return -math.inf if speed > 0 else math.nan
    return speed - speed / t


def kernel_stop_before_speed(speed, usual_pos, usual_neg, max_neg, distance, dt):
    """The rule as the kernel applies it (see ``KERNEL_STANDING_STAYS``), before the floor."""
    if KERNEL_STANDING_STAYS and speed <= 0.0:
        return 0.0
    v = stop_before_speed(speed, usual_pos, usual_neg, distance, dt)
    # the kernel returns a finite value far below the floor where CityFlow gets -inf
    return -speed / dt - max_neg if v == -math.inf else v


def distance_until_speed(speed, target, acc, dt):
    """CityFlow's Vehicle::getDistanceUntilSpeed (its first stage divides acc by the interval)."""
    if target <= speed:
        return 0.0
    stage1_steps = math.floor((target - speed) / acc / dt)
    stage1_speed = speed + stage1_steps * acc / dt
    stage1_dis = (speed + stage1_speed) * (stage1_steps * dt) / 2
    return stage1_dis + ((stage1_speed + target) * dt / 2 if stage1_speed < target else 0.0)


def reach_steps(speed, distance, target, acc, dt):
    """CityFlow's Vehicle::getReachSteps."""
    if distance <= 0:
        return 0
    if speed > target:
        return math.ceil(distance / speed)
    until = distance_until_speed(speed, target, acc, dt)
    if until > distance:
        return math.ceil((math.sqrt(speed * speed + 2 * acc * distance) - speed) / acc / dt)
    return math.ceil((target - speed) / acc / dt) + math.ceil((distance - until) / target / dt)


def can_yield(distance, speed, max_neg_acc, length):
    """CityFlow's Vehicle::canYield."""
    min_brake = 0.5 * speed * speed / max_neg_acc
    return (distance > 0 and min_brake < distance - YIELD_DISTANCE) or (
        distance < 0 and distance + length < 0
    )


def _sign(x):
    """CityFlow's Point::sign."""
    return int(x + 1e-8 > 0) - int(x < 1e-8)


def _on_segment(x1, y1, x2, y2, px, py):
    """CityFlow's onSegment(A, B, P)."""
    cross = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
    dot = (px - x1) * (px - x2) + (py - y1) * (py - y2)
    return _sign(cross) == 0 and _sign(dot) <= 0


def cityflow_crosses(points_a, points_b):
    """CityFlow's Intersection::initCrosses for one pair of lane-link polylines: the distances
    along each of the first crossing found, or None."""
    dis_a = 0.0
    for ia in range(len(points_a) - 1):
        (a1x, a1y), (a2x, a2y) = points_a[ia], points_a[ia + 1]
        dis_b = 0.0
        for ib in range(len(points_b) - 1):
            (b1x, b1y), (b2x, b2y) = points_b[ib], points_b[ib + 1]
            ux, uy, vx, vy = a2x - a1x, a2y - a1y, b2x - b1x, b2y - b1y
            if _sign(ux * vy - uy * vx) == 0:
                continue  # CityFlow's `continue`: no distance added for this segment of b
            k = ((b1x - a1x) * vy - (b1y - a1y) * vx) / (ux * vy - uy * vx)
            px, py = a1x + ux * k, a1y + uy * k
            if _on_segment(a1x, a1y, a2x, a2y, px, py) and _on_segment(b1x, b1y, b2x, b2y, px, py):
                return (
                    dis_a + math.sqrt((px - a1x) * (px - a1x) + (py - a1y) * (py - a1y)),
                    dis_b + math.sqrt((px - b1x) * (px - b1x) + (py - b1y) * (py - b1y)),
                )
            dis_b += math.sqrt(vx * vx + vy * vy)
        dis_a += math.sqrt(ux * ux + uy * uy)
    return None


def flow_emissions(interval, start_time, end_time, dt, n_steps):
    """Steps at which one CityFlow flow emits, replaying ``Flow::nextStep`` step by step."""
    steps = []
    now_time = interval
    current_time = 0.0
    for step in range(n_steps):
        if end_time != -1 and current_time > end_time:
            break
        if current_time >= start_time:
            while now_time >= interval:
                steps.append(step)
                now_time -= interval
            now_time += dt
        current_time += dt
    return steps


def emission_schedule(flows, dt, n_steps):
    """``[(step, flow), ...]`` of every emission, ordered by step, then flow."""
    out = []
    for f in range(flows.n_flows):
        for step in flow_emissions(
            float(flows.interval[f]),
            float(flows.start_time[f]),
            float(flows.end_time[f]),
            dt,
            n_steps,
        ):
            out.append((step, f))
    out.sort()
    return out


# --------------------------------------------------------------------------- the whole simulator
@dataclass(eq=False)
class Vehicle:
    """One vehicle of the twin, with the same per-vehicle state as ``core.state.Dynamic``."""

    index: int
    flow: int
    route: tuple[int, ...]
    first_lane: int
    emit_step: int
    length: float
    max_pos_acc: float
    max_neg_acc: float
    usual_pos_acc: float
    usual_neg_acc: float
    min_gap: float
    max_speed: float
    headway: float
    state: int = PENDING
    drivable: int = -1
    route_pos: int = 0
    next_link: int = -1  # on a lane: the lane link taken next (-1: the route ends here)
    dis: float = 0.0
    speed: float = 0.0
    acc: float = 0.0
    next_speed: float = 0.0
    enter_time: float = -1.0
    finish_time: float = -1.0
    distance: float = 0.0
    free_time: float = 0.0
    stops: int = 0
    wait: float = 0.0
    wait_total: float = 0.0
    link_wait: float = 0.0
    moved: bool = False
    harsh: bool = False
    priority: int = 0  # the engine's random draw: the last tie-break at a crossing
    leader: Vehicle | None = None  # found at the end of the last step, as CityFlow does
    gap: float = 0.0
    prev_drivable: int = -1
    link_enter_step: int = NOT_ON_LINK
    blocker: Vehicle | None = None
    next_blocker: Vehicle | None = None


@dataclass
class Signal:
    """A signalised intersection: its green phases (global phase ids) and its clock."""

    intersection: int
    green_phases: list[int]
    roadlinks: list[int]
    phase: int = 0
    target: int = 0
    mode: int = MODE_GREEN
    timer: int = 0
    elapsed: float = 0.0
    interval: dict[str, float] = field(default_factory=dict)
    ttc: dict[int, int] = field(default_factory=dict)


INTERVAL_KEYS = (
    "delay",
    "vehicle_steps",
    "throughput",
    "harsh",
    "red_runs",
    "dilemma",
    "steps",
    "speed_sum",
)


class ReferenceSim:
    """The twin simulator.

    Args:
        scenario: The scenario.
        first_lanes: The first lane of each vehicle in emission order (the engine's random draw,
            ``engine.static.veh_first_lane``).
        priorities: Each vehicle's crossing priority (the engine's draw, ``veh_priority``).
        n_steps: Steps of demand to lay out.
        dt: Step length (s).
        yellow: Yellow time (s).
        all_red: All-red time (s).
        green_phases: Per signal (in the network's order of signalised intersections), the local
            light-phase indices a controller picks from (``engine.green_phase_ids(s)``).
        turn_speed, harsh_brake, stop_speed, ttc_bin_width, ttc_bins: As the engine's.
    """

    def __init__(
        self,
        scenario: Scenario,
        first_lanes,
        priorities,
        n_steps: int,
        *,
        dt: float,
        yellow: float,
        all_red: float,
        green_phases: list[list[int]],
        turn_speed: float = 8.3333,
        harsh_brake: float = -3.0,
        stop_speed: float = 0.1,
        ttc_bin_width: float = 0.05,
        ttc_bins: int = 1000,
    ) -> None:
        net = scenario.network
        self.net = net
        self.dt = dt
        self.yellow_steps = round(yellow / dt)
        self.all_red_steps = round(all_red / dt)
        self.turn_speed = turn_speed
        self.harsh_brake = harsh_brake
        self.stop_speed = stop_speed
        self.ttc_bin_width = ttc_bin_width
        self.ttc_bins = ttc_bins
        self.n_lanes = n_lanes = net.n_lanes
        n_links = net.n_lanelinks

        # signals, in the network's order of signalised intersections
        inter_signal = {}
        self.signals: list[Signal] = []
        for s, inter in enumerate(int(i) for i in net.signalized):
            inter_signal[inter] = s
            base = int(net.intersection_phase_offsets[inter])
            rls = [k for k in range(net.n_roadlinks) if int(net.roadlink_intersection[k]) == inter]
            self.signals.append(
                Signal(inter, [base + int(p) for p in green_phases[s]], rls, interval=self._zero())
            )
        self.roadlink_signal = [
            inter_signal.get(int(net.roadlink_intersection[k]), -1) for k in range(net.n_roadlinks)
        ]
        self.light = [GREEN] * net.n_roadlinks

        # drivables: lanes, then lane links
        self.length = [float(x) for x in net.lane_length] + [float(x) for x in net.lanelink_length]
        self.max_speed = [float(x) for x in net.lane_max_speed]
        self.owner = []
        self.incoming = []
        for lane in range(n_lanes):
            s = inter_signal.get(int(net.road_end[int(net.lane_road[lane])]), -1)
            self.owner.append(s)
            self.incoming.append(s >= 0)
        self.link_start = [int(x) for x in net.lanelink_start_lane]
        self.link_end = [int(x) for x in net.lanelink_end_lane]
        self.link_roadlink = [int(x) for x in net.lanelink_roadlink]
        for link in range(n_links):
            a, b = self.link_start[link], self.link_end[link]
            self.max_speed.append(min(self.max_speed[a], self.max_speed[b]))
            self.owner.append(self.roadlink_signal[self.link_roadlink[link]])
            self.incoming.append(False)
        link_type = [int(net.roadlink_type[rl]) for rl in self.link_roadlink]
        self.link_is_turn = [t != GO_STRAIGHT for t in link_type]
        self.link_type = [CITYFLOW_TYPE[t] for t in link_type]
        # lane links leaving each lane in the network's order (by end lane): the leader search
        # takes the first of equally near candidates, as the kernel does
        out_offsets, out_links = net.lane_out_offsets, net.lane_out_lanelinks
        self.links_from = [
            [int(k) for k in out_links[out_offsets[a] : out_offsets[a + 1]]] for a in range(n_lanes)
        ]
        self.queue: list[list[Vehicle]] = [[] for _ in range(n_lanes + n_links)]
        self.buffer: list[deque[Vehicle]] = [deque() for _ in range(n_lanes)]
        self._build_crosses()
        self._router: dict[tuple[tuple[int, ...], int, int], int] = {}

        # vehicles, in emission order
        flows = scenario.flows
        schedule = emission_schedule(flows, dt, n_steps)
        assert len(schedule) == len(first_lanes)
        self.vehicles: list[Vehicle] = []
        rows = zip(schedule, first_lanes, priorities, strict=True)
        for i, ((step, f), lane, priority) in enumerate(rows):
            p = flows.vehicle[f]
            self.vehicles.append(
                Vehicle(
                    index=i,
                    flow=f,
                    route=tuple(int(r) for r in flows.route(f)),
                    first_lane=int(lane),
                    emit_step=step,
                    length=float(p[V_LENGTH]),
                    max_pos_acc=float(p[V_MAX_POS_ACC]),
                    max_neg_acc=float(p[V_MAX_NEG_ACC]),
                    usual_pos_acc=float(p[V_USUAL_POS_ACC]),
                    usual_neg_acc=float(p[V_USUAL_NEG_ACC]),
                    min_gap=float(p[V_MIN_GAP]),
                    max_speed=float(p[V_MAX_SPEED]),
                    headway=float(p[V_HEADWAY]),
                    priority=int(priority),
                )
            )
        self.step_count = 0
        self.next_emit = 0
        self.counters = dict.fromkeys(
            (
                "emitted",
                "waiting",
                "running",
                "finished",
                "harsh",
                "red_runs",
                "follow_overlaps",
                "vehicle_steps",
                "dilemma",
                "ttc_samples",
                "merge_overlaps",
                "yields",
            ),
            0,
        )
        self.totals = dict.fromkeys(("travel_time", "speed_sum", "speed_sq_sum", "distance"), 0.0)
        self.ttc_hist: dict[int, int] = {}
        for s in range(len(self.signals)):
            self._update_lights(s)
        # LLMLight's bookkeeping of each signal's incoming lanes (see _observe_llmlight)
        self.signal_lanes = [
            [lane for lane in range(n_lanes) if self.owner[lane] == s]
            for s in range(len(self.signals))
        ]
        self.llm_present: list[set[Vehicle]] = [set() for _ in self.signals]
        self.llm_visits: list[dict[Vehicle, list[float]]] = [{} for _ in self.signals]

    @staticmethod
    def _zero() -> dict[str, float]:
        return dict.fromkeys(INTERVAL_KEYS, 0.0)

    def _build_crosses(self) -> None:
        """Intersection::initCrosses over every pair of lane links of each intersection, and each
        link's crosses sorted by their distance from its start with std::sort."""
        net = self.net
        points = [
            [tuple(p) for p in net.lanelink_points[a:b].tolist()]
            for a, b in zip(
                net.lanelink_point_offsets[:-1], net.lanelink_point_offsets[1:], strict=True
            )
        ]
        by_inter: dict[int, list[int]] = {}
        for link in range(net.n_lanelinks):
            inter = int(net.roadlink_intersection[self.link_roadlink[link]])
            by_inter.setdefault(inter, []).append(link)
        self.cross_links: list[tuple[int, int]] = []
        self.cross_dist: list[tuple[float, float]] = []
        for links in by_inter.values():
            for i, a in enumerate(links):
                for b in links[i + 1 :]:
                    found = cityflow_crosses(points[a], points[b])
                    if found is not None:
                        self.cross_links.append((a, b))
                        self.cross_dist.append(found)
        per_link: list[list[tuple[int, int]]] = [[] for _ in range(net.n_lanelinks)]
        for c, (a, b) in enumerate(self.cross_links):
            per_link[a].append((c, 0))
            per_link[b].append((c, 1))
        self.link_crosses = [
            std_sort(entries, key=lambda e: self.cross_dist[e[0]][e[1]]) for entries in per_link
        ]
        # per cross and side: [vehicle, distance] of the last notification
        self.notified: list[list[list]] = [[[None, 0.0], [None, 0.0]] for _ in self.cross_links]

    # ------------------------------------------------------------------ routing
    def next_link(self, route: tuple[int, ...], pos: int, lane: int) -> int:
        """CityFlow's router: the lane link from ``lane`` (on ``route[pos]``) onto the next road
        whose end lane can still drive the rest of the route and whose end lane index is closest
        to ``lane``'s (ties: the lower end lane index); -1 on the last road or if none."""
        key = (route, pos, lane)
        if key not in self._router:
            self._router[key] = self._route_link(route, pos, lane)
        return self._router[key]

    def _route_link(self, route, pos, lane):
        if pos >= len(route) - 1:
            return -1
        net = self.net
        best, best_key = -1, None
        for link in self.links_from[lane]:
            end = self.link_end[link]
            if int(net.lane_road[end]) != route[pos + 1]:
                continue
            if pos + 1 < len(route) - 1 and self.next_link(route, pos + 1, end) < 0:
                continue  # the rest of the route cannot be driven from this end lane
            key = (abs(int(net.lane_index[end]) - int(net.lane_index[lane])), end)
            if best_key is None or key < best_key:
                best, best_key = link, key
        return best

    def next_drivable(self, v: Vehicle, d: int, pos: int) -> tuple[int, int]:
        """The drivable after ``d`` on ``v``'s path and the route position there, or (-1, pos)."""
        if d < self.n_lanes:
            link = self.next_link(v.route, pos, d)
            return (self.n_lanes + link, pos) if link >= 0 else (-1, pos)
        return self.link_end[d - self.n_lanes], pos + 1

    # ------------------------------------------------------------------ signals
    def _update_lights(self, s: int) -> None:
        sig = self.signals[s]
        net = self.net

        def links_of(phase_index):
            p = sig.green_phases[phase_index]
            lo, hi = int(net.phase_roadlink_offsets[p]), int(net.phase_roadlink_offsets[p + 1])
            return {int(k) for k in net.phase_roadlinks[lo:hi]}

        current, target = links_of(sig.phase), links_of(sig.target)
        for rl in sig.roadlinks:
            if sig.mode == MODE_GREEN:
                self.light[rl] = GREEN if rl in current else RED
            elif rl in current and rl in target:
                self.light[rl] = GREEN
            elif rl in current and sig.mode == MODE_YELLOW:
                self.light[rl] = YELLOW
            else:
                self.light[rl] = RED

    def set_phases(self, requests) -> list[bool]:
        """Phase requests (index into each signal's green phases, -1 for none)."""
        switched = []
        for s, k in enumerate(int(x) for x in requests):
            sig = self.signals[s]
            if k < 0 or (sig.mode == MODE_GREEN and k == sig.phase):
                switched.append(False)
                continue
            if sig.mode != MODE_GREEN:  # redirect a change under way
                switched.append(k != sig.target)
                if k != sig.target:
                    sig.target = k
                    self._update_lights(s)
                continue
            switched.append(True)
            sig.target = k
            if self.step_count == 0 or (self.yellow_steps == 0 and self.all_red_steps == 0):
                sig.phase = k
                sig.elapsed = 0.0
            elif self.yellow_steps > 0:
                sig.mode, sig.timer = MODE_YELLOW, self.yellow_steps
            else:
                sig.mode, sig.timer = MODE_ALL_RED, self.all_red_steps
            self._update_lights(s)
        return switched

    def begin_interval(self) -> None:
        for sig in self.signals:
            sig.interval = self._zero()
            sig.ttc = {}

    def _tick_signals(self) -> None:
        for s, sig in enumerate(self.signals):
            sig.elapsed += self.dt
            sig.interval["steps"] += 1.0
            if sig.mode == MODE_GREEN:
                continue
            sig.timer -= 1
            if sig.timer > 0:
                continue
            if sig.mode == MODE_YELLOW and self.all_red_steps > 0:
                sig.mode, sig.timer = MODE_ALL_RED, self.all_red_steps
            else:
                sig.mode = MODE_GREEN
                sig.phase = sig.target
                sig.elapsed = 0.0
            self._update_lights(s)

    # ------------------------------------------------------------------ one step
    def step(self) -> None:
        now = self.step_count * self.dt
        self._emit(now)
        self._enter()
        self._notify_crosses()
        self._decide()
        self._move(now)
        self._update_leaders()
        self._tick_signals()
        self.step_count += 1
        self._observe_llmlight()

    def _observe_llmlight(self) -> None:
        """LLMLight's Intersection.update_current_measurements after a step: per signal, the
        vehicles on its incoming lanes, first arrival and latest departure of each."""
        now = self.step_count * self.dt
        for s, visits in enumerate(self.llm_visits):
            present = {v for lane in self.signal_lanes[s] for v in self.queue[lane]}
            before = self.llm_present[s]
            for v in present - before:
                visits.setdefault(v, [now, math.nan])
            for v in (present - before) if not before else (before - present):
                visits[v][1] = now
            self.llm_present[s] = present

    def llm_att(self) -> float:
        """LLMLight's average travel time (utils/oneline.py), unfinished visits to now."""
        now = self.step_count * self.dt
        per_vehicle: dict[int, float] = {}
        for visits in self.llm_visits:
            for v, (enter, leave) in visits.items():
                spent = (now if math.isnan(leave) else leave) - enter
                per_vehicle[v.index] = per_vehicle.get(v.index, 0.0) + spent
        return sum(per_vehicle.values()) / len(per_vehicle) if per_vehicle else 0.0

    def _emit(self, now: float) -> None:
        while (
            self.next_emit < len(self.vehicles)
            and self.vehicles[self.next_emit].emit_step <= self.step_count
        ):
            v = self.vehicles[self.next_emit]
            v.state = WAITING
            v.enter_time = now
            self.buffer[v.first_lane].append(v)
            self.counters["emitted"] += 1
            self.counters["waiting"] += 1
            self.next_emit += 1

    def _enter(self) -> None:
        for lane in range(self.n_lanes):
            if not self.buffer[lane]:
                continue
            v = self.buffer[lane][0]
            q = self.queue[lane]
            if q and q[-1].dis <= q[-1].length + v.min_gap:
                continue
            self.buffer[lane].popleft()
            tail = q[-1] if q else None
            q.append(v)
            v.state, v.drivable, v.route_pos = RUNNING, lane, 0
            v.next_link = self.next_link(v.route, 0, lane)
            v.dis = v.speed = v.acc = 0.0
            v.prev_drivable, v.link_enter_step = -1, NOT_ON_LINK
            v.blocker = v.next_blocker = None
            # Engine::handleWaiting: vehicle->updateLeaderAndGap(tail)
            if tail is not None:
                v.leader, v.gap = tail, tail.dis - tail.length - v.dis
            else:
                self._set_path_leader(v, lane)
            self.counters["waiting"] -= 1
            self.counters["running"] += 1

    def _approach_distance(self, v: Vehicle) -> float:
        return v.max_speed * v.max_speed / v.usual_neg_acc / 2 + v.max_speed * self.dt * 2

    def _path_leader(self, v: Vehicle, d: int) -> tuple[Vehicle | None, float]:
        """Vehicle::updateLeaderAndGap for a drivable's front vehicle: along its path, the last
        vehicle of every lane link out of the same lane at a lane link, the last vehicle of a
        lane, until the distance covered passes the approach distance."""
        n_lanes = self.n_lanes
        cur, pos = d, v.route_pos
        dist = self.length[d] - v.dis
        for _ in range(64):
            nxt, npos = self.next_drivable(v, cur, pos)
            if nxt < 0:
                return None, 0.0
            if nxt >= n_lanes:
                leader, gap = None, 0.0
                for link in self.links_from[cur]:
                    q = self.queue[n_lanes + link]
                    if q:
                        g = dist + q[-1].dis - q[-1].length
                        if leader is None or g < gap:
                            leader, gap = q[-1], g
                if leader is not None:
                    return leader, gap
            elif self.queue[nxt]:
                u = self.queue[nxt][-1]
                return u, dist + u.dis - u.length
            dist += self.length[nxt]
            if dist > self._approach_distance(v):
                return None, 0.0
            cur, pos = nxt, npos
        return None, 0.0

    def _update_leaders(self) -> None:
        """Engine::updateLeaderAndGap over every drivable, and the blockers of this step kept
        (Vehicle::update), less those that left the network (Engine::threadUpdateAction)."""
        for d, q in enumerate(self.queue):
            for k, v in enumerate(q):
                b = v.next_blocker
                v.blocker = b if b is None or b.state == RUNNING else None
                if k > 0:
                    u = q[k - 1]
                    v.leader, v.gap = u, u.dis - u.length - v.dis
                else:
                    self._set_path_leader(v, d)

    def _set_path_leader(self, v: Vehicle, d: int) -> None:
        # CityFlow leaves the gap as it was when no leader is found (lane changes read it)
        leader, gap = self._path_leader(v, d)
        v.leader = leader
        if leader is not None:
            v.gap = gap

    def _notify_crosses(self) -> None:
        """Engine::threadNotifyCross."""
        n_lanes = self.n_lanes
        for side in self.notified:
            side[0][0] = side[1][0] = None
        for link, crosses in enumerate(self.link_crosses):
            d = n_lanes + link
            link_len = self.length[d]
            r = len(crosses) - 1  # CityFlow's reverse iterator over the sorted crosses

            end_q = self.queue[self.link_end[link]]
            if end_q and end_q[-1].prev_drivable == d:
                u = end_q[-1]
                veh_distance = u.dis - u.length
                while r >= 0:
                    c, slot = crosses[r]
                    cross_distance = link_len - self.cross_dist[c][slot]
                    if cross_distance + veh_distance < 0.0:  # leaveDistance 0
                        self.notified[c][slot] = [u, -(u.dis + cross_distance)]
                        r -= 1
                    else:
                        break
            for u in self.queue[d]:
                while r >= 0:
                    c, slot = crosses[r]
                    cross_distance = self.cross_dist[c][slot]
                    if u.dis > cross_distance:
                        if u.dis - cross_distance - u.length <= 0.0:
                            self.notified[c][slot] = [u, cross_distance - u.dis]
                        else:
                            break
                    else:
                        self.notified[c][slot] = [u, cross_distance - u.dis]
                    r -= 1
            start_q = self.queue[self.link_start[link]]
            green = self.light[self.link_roadlink[link]] == GREEN
            if start_q and start_q[0].next_link == link and green:
                f = start_q[0]
                to_start = self.length[self.link_start[link]] - f.dis
                while r >= 0:
                    c, slot = crosses[r]
                    self.notified[c][slot] = [f, to_start + self.cross_dist[c][slot]]
                    r -= 1

    def _reach_steps_on_link(self, v: Vehicle, distance: float, link: int) -> int:
        target = self.turn_speed if self.link_is_turn[link] else v.max_speed
        return reach_steps(v.speed, distance, target, v.usual_pos_acc, self.dt)

    def _can_pass(self, v: Vehicle, link: int, c: int, slot: int, to_start: float) -> bool:
        """Cross::canPass."""
        foe, d2 = self.notified[c][1 - slot]
        foe_link = self.cross_links[c][1 - slot]
        t1, t2 = self.link_type[link], self.link_type[foe_link]
        d1 = self.cross_dist[c][slot] - to_start
        if foe is None:
            return True
        if not can_yield(d1, v.speed, v.max_neg_acc, v.length):
            return True
        result = 0
        if not can_yield(d2, foe.speed, foe.max_neg_acc, foe.length):
            result = 1
        if result == 0:
            if t1 > t2:
                result = -1
            elif t1 < t2:
                if d2 > 0:
                    if self._reach_steps_on_link(foe, d2, foe_link) > self._reach_steps_on_link(
                        v, d1, link
                    ):
                        result = -1
                elif d2 + foe.length < 0:
                    result = -1
                if result == 0:
                    result = 1
            elif d2 > 0:
                foe_steps = self._reach_steps_on_link(foe, d2, foe_link)
                steps = self._reach_steps_on_link(v, d1, link)
                if foe_steps > steps:
                    result = -1
                elif foe_steps < steps:
                    result = 1
                elif v.link_enter_step == foe.link_enter_step:
                    if d1 == d2:
                        result = -1 if v.priority > foe.priority else 1
                    else:
                        result = -1 if d1 < d2 else 1
                else:
                    result = -1 if v.link_enter_step < foe.link_enter_step else 1
            else:
                result = -1 if d2 + foe.length < 0 else 1
        if result == 1:  # a deadlock, a cycle of blockers, lets it go
            fast = slow = foe
            while fast is not None and fast.blocker is not None:
                slow = slow.blocker
                fast = fast.blocker.blocker
                if slow is fast:
                    result = -1
                    break
        return result == -1

    def _decide(self) -> None:
        dt = self.dt
        for d, q in enumerate(self.queue):
            owner = self.owner[d]
            for v in q:
                speed = v.speed
                v.next_blocker = None
                vn = min(v.max_speed, speed + v.max_pos_acc * dt, self.max_speed[d])
                leader, gap = v.leader, v.gap
                if leader is not None:
                    vn = min(
                        vn,
                        car_follow_speed(
                            speed,
                            v.max_neg_acc,
                            v.usual_neg_acc,
                            v.min_gap,
                            v.headway,
                            leader.speed,
                            leader.max_neg_acc,
                            leader.usual_neg_acc,
                            gap,
                            dt,
                        ),
                    )
                    if speed > leader.speed:
                        scaled = max(gap, 0.0) / (speed - leader.speed) * (1.0 / self.ttc_bin_width)
                        b = int(scaled) if scaled < self.ttc_bins else self.ttc_bins
                        self.ttc_hist[b] = self.ttc_hist.get(b, 0) + 1
                        self.counters["ttc_samples"] += 1
                        if owner >= 0:
                            ttc = self.signals[owner].ttc
                            ttc[b] = ttc.get(b, 0) + 1
                vn = self._intersection_speed(v, d, vn)
                v.next_speed = max(vn, speed - v.max_neg_acc * dt)

    def _intersection_speed(self, v: Vehicle, d: int, vn: float) -> float:
        """Vehicle::isIntersectionRelated and getIntersectionRelatedSpeed."""
        if d >= self.n_lanes:
            link, to_start = d - self.n_lanes, v.dis
        else:
            link = self.next_link(v.route, v.route_pos, d)
            distance = self.length[d] - v.dis
            if link < 0 or distance > self._approach_distance(v):
                return vn
            to_start = -distance
            light = self.light[self.link_roadlink[link]]
            blocked = light != GREEN
            if not blocked:
                end_queue = self.queue[self.link_end[link]]
                if end_queue:
                    tail = end_queue[-1]
                    blocked = not (tail.dis > tail.length + v.length or tail.speed >= 2.0)
            if blocked:
                if v.speed * v.speed / (2.0 * v.max_neg_acc) > distance:
                    if light != GREEN:  # too close to stop: it goes on
                        self.counters["dilemma"] += 1
                        owner = self.owner[d]
                        if owner >= 0:
                            self.signals[owner].interval["dilemma"] += 1.0
                else:
                    return min(
                        vn,
                        kernel_stop_before_speed(
                            v.speed,
                            v.usual_pos_acc,
                            v.usual_neg_acc,
                            v.max_neg_acc,
                            distance,
                            self.dt,
                        ),
                    )
            if self.link_is_turn[link]:
                vn = min(vn, self.turn_speed)
        for c, slot in self.link_crosses[link]:
            on_link = self.cross_dist[c][slot]
            if on_link < to_start:
                continue
            if not self._can_pass(v, link, c, slot, to_start):
                vn = min(
                    vn,
                    kernel_stop_before_speed(
                        v.speed,
                        v.usual_pos_acc,
                        v.usual_neg_acc,
                        v.max_neg_acc,
                        on_link - to_start - YIELD_DISTANCE,
                        self.dt,
                    ),
                )
                v.next_blocker = self.notified[c][1 - slot][0]
                self.counters["yields"] += 1
                break
        return vn

    def _move(self, now: float) -> None:
        dt = self.dt
        step = self.step_count
        leaving: list[Vehicle] = []
        speed_sum = speed_sq_sum = distance_sum = 0.0  # this step's, added to the totals after
        for d, q in enumerate(self.queue):
            if not q:
                continue
            owner = self.owner[d]
            stays: list[Vehicle] = []
            leader = None  # the vehicle ahead, if it stays on this drivable
            for v in q:
                speed, vn = v.speed, v.next_speed
                if vn < 0.0:
                    delta = 0.5 * speed * speed / v.max_neg_acc
                    vn = 0.0
                else:
                    delta = (speed + vn) * dt / 2.0
                new_dis = v.dis + delta
                if leader is not None and new_dis > leader.dis - leader.length:
                    self.counters["follow_overlaps"] += 1  # CityFlow lets it overlap
                acc = (vn - speed) / dt
                if acc < self.harsh_brake:
                    if not v.harsh:
                        self.counters["harsh"] += 1
                        if owner >= 0:
                            self.signals[owner].interval["harsh"] += 1.0
                    v.harsh = True
                else:
                    v.harsh = False
                if vn < self.stop_speed:
                    if v.moved and speed >= self.stop_speed:
                        v.stops += 1
                    v.wait += dt
                    v.wait_total += dt
                    v.link_wait += dt
                else:
                    v.moved = True
                    v.wait = v.link_wait = 0.0
                v_free = min(v.max_speed, self.max_speed[d])
                v.distance += delta
                v.free_time += delta / v_free
                v.acc, v.speed, v.dis = acc, vn, new_dis
                speed_sum += vn
                speed_sq_sum += vn * vn
                distance_sum += delta
                if owner >= 0:
                    iv = self.signals[owner].interval
                    iv["delay"] += dt - delta / v_free
                    iv["vehicle_steps"] += 1.0
                    iv["speed_sum"] += vn
                if new_dis <= self.length[d]:
                    stays.append(v)
                    leader = v
                else:
                    leaving.append(v)
                    leader = None
            self.queue[d] = stays
        self.counters["vehicle_steps"] += self.counters["running"]
        self.totals["speed_sum"] += speed_sum
        self.totals["speed_sq_sum"] += speed_sq_sum
        self.totals["distance"] += distance_sum

        arrivals = []
        for v in leaving:
            d, x, pos = v.drivable, v.dis, v.route_pos
            finished = False
            while x > self.length[d]:
                nxt, npos = self.next_drivable(v, d, pos)
                if nxt < 0:
                    finished = True
                    break
                if d < self.n_lanes:  # crossing a stop line
                    rl = self.link_roadlink[nxt - self.n_lanes]
                    s = self.roadlink_signal[rl]
                    if s >= 0:
                        self.signals[s].interval["throughput"] += 1.0
                        if self.light[rl] == RED:
                            self.signals[s].interval["red_runs"] += 1.0
                            self.counters["red_runs"] += 1
                x -= self.length[d]
                d, pos = nxt, npos
            if finished:
                v.state = FINISHED
                v.finish_time = now
                self.counters["finished"] += 1
                self.counters["running"] -= 1
                self.totals["travel_time"] += now - v.enter_time
                continue
            v.prev_drivable = v.drivable
            v.link_enter_step = step if d >= self.n_lanes else NOT_ON_LINK
            if v.speed < self.stop_speed:  # a waiting time restarts on a new drivable
                v.link_wait = dt
            v.drivable, v.dis, v.route_pos = d, x, pos
            if d < self.n_lanes:
                v.next_link = self.next_link(v.route, pos, d)
            arrivals.append(v)
        # arrivals on one drivable queue up farthest first (stable for equal positions)
        arrivals.sort(key=lambda u: (u.drivable, -u.dis))
        for v in arrivals:
            q = self.queue[v.drivable]
            if q and v.dis > q[-1].dis - q[-1].length:
                self.counters["merge_overlaps"] += 1  # CityFlow lets it overlap the tail
            q.append(v)


# --------------------------------------------------------------------------- comparing to an engine
def ring_vehicles(engine, d: int) -> list[int]:
    """The vehicles on drivable ``d`` of an engine, front first, read from the ring buffer."""
    st, dy = engine.static, engine.state
    base, cap = int(st.ring_offset[d]), int(st.ring_capacity[d])
    head, n = int(dy.ring_head[d]), int(dy.ring_count[d])
    return [int(dy.ring[base + (head + k) % cap]) for k in range(n)]


def entry_buffer(engine, lane: int) -> list[int]:
    """The vehicles in a lane's entry buffer, first to enter first."""
    dy = engine.state
    out = []
    v = int(dy.wait_head[lane]) if dy.wait_count[lane] > 0 else -1
    for _ in range(int(dy.wait_count[lane])):
        out.append(v)
        v = int(dy.veh_wait_next[v])
    return out


def twin_for(engine, n_steps: int | None = None) -> ReferenceSim:
    """A twin of ``engine`` (at time 0) with the engine's options and first-lane draws."""
    n = engine._horizon_steps if n_steps is None else n_steps
    schedule = emission_schedule(engine.flows, engine.dt, n)
    # the engine lays out (at least) the same emissions, in the same order
    emit_step = engine.static.veh_emit_step
    laid_out = list(zip(emit_step.tolist(), engine.vehicle_flow.tolist(), strict=True))
    assert laid_out[: len(schedule)] == schedule, "emission schedules differ"
    assert len(laid_out) == len(schedule) or emit_step[len(schedule)] >= n
    return ReferenceSim(
        engine.scenario,
        engine.static.veh_first_lane[: len(schedule)],
        engine.static.veh_priority[: len(schedule)],
        n,
        dt=engine.dt,
        yellow=engine.timing.yellow,
        all_red=engine.timing.all_red,
        green_phases=[engine.green_phase_ids(s).tolist() for s in range(engine.n_signals)],
        turn_speed=engine.turn_speed,
        harsh_brake=engine.harsh_brake,
    )


_VEHICLE_FIELDS = (  # twin attribute, engine field (compared for every vehicle of the schedule)
    ("state", "veh_state"),
    ("drivable", "veh_drivable"),
    ("route_pos", "veh_route_pos"),
    ("next_link", "veh_next_link"),
    ("stops", "veh_stops"),
    ("flags", "veh_flags"),
    ("dis", "veh_dis"),
    ("speed", "veh_speed"),
    ("acc", "veh_acc"),
    ("enter_time", "veh_enter_time"),
    ("finish_time", "veh_finish_time"),
    ("distance", "veh_distance"),
    ("free_time", "veh_free_time"),
    ("wait", "veh_wait"),
    ("wait_total", "veh_wait_total"),
    ("link_wait", "veh_link_wait"),
    ("leader", "veh_leader"),
    ("gap", "veh_gap"),
    ("prev_drivable", "veh_prev_drivable"),
    ("link_enter_step", "veh_link_enter_step"),
    ("blocker", "veh_blocker"),
)
_COUNTERS = (  # twin counter, index into Dynamic.counters
    ("emitted", 0),
    ("waiting", 1),
    ("running", 2),
    ("finished", 3),
    ("harsh", 6),
    ("red_runs", 7),
    ("follow_overlaps", 8),
    ("vehicle_steps", 9),
    ("dilemma", 10),
    ("ttc_samples", 11),
    ("merge_overlaps", 12),
    ("yields", 13),
)
_TOTALS = (("travel_time", 0), ("speed_sum", 1), ("speed_sq_sum", 2), ("distance", 3))


def _vehicle_value(v: Vehicle, attr: str) -> float:
    if attr == "flags":  # core.kernels.FLAG_MOVED | FLAG_HARSH
        return int(v.moved) | (int(v.harsh) << 1)
    value = getattr(v, attr)
    if attr in ("leader", "blocker"):
        return -1 if value is None else value.index
    return value


def differences(sim: ReferenceSim, engine, tol: float = 1e-9, limit: int = 10) -> list[str]:
    """Where the engine's state differs from the twin's (empty if they agree).

    Floats agree when they are within ``tol`` (relative above 1); everything else exactly.
    """
    dy = engine.state
    out: list[str] = []

    def close(a, b):
        return np.abs(a - b) <= tol * np.maximum(1.0, np.maximum(np.abs(a), np.abs(b)))

    if engine.steps != sim.step_count:
        out.append(f"step {engine.steps} != {sim.step_count}")
    counters = dy.counters.tolist()
    if engine.steps != counters[5] or sim.next_emit != counters[4]:
        out.append(f"step/next emission counters {counters[4:6]} twin {sim.next_emit}")
    for name, i in _COUNTERS:
        if counters[i] != sim.counters[name]:
            out.append(f"counter {name}: engine {counters[i]} twin {sim.counters[name]}")
    for name, i in _TOTALS:
        if not close(float(dy.totals[i]), sim.totals[name]):
            out.append(f"total {name}: engine {dy.totals[i]!r} twin {sim.totals[name]!r}")
    hist = np.zeros(sim.ttc_bins + 1, dtype=np.int64)
    for b, c in sim.ttc_hist.items():
        hist[b] = c
    if not np.array_equal(hist, dy.ttc_hist):
        out.append(f"ttc histogram: bins {np.flatnonzero(hist != dy.ttc_hist)[:5]} differ")
    n = len(sim.vehicles)
    for attr, fld in _VEHICLE_FIELDS:
        got = getattr(dy, fld)[:n]
        want = np.array([_vehicle_value(v, attr) for v in sim.vehicles], dtype=got.dtype)
        ok = close(got, want) if got.dtype.kind == "f" else got == want
        for i in np.flatnonzero(~ok)[:limit]:
            out.append(f"vehicle {i}: {attr} engine {got[i]!r} twin {want[i]!r}")
    for d, q in enumerate(sim.queue):
        if int(dy.ring_count[d]) != len(q) or ring_vehicles(engine, d) != [v.index for v in q]:
            out.append(
                f"drivable {d}: engine {ring_vehicles(engine, d)} twin {[v.index for v in q]}"
            )
    for lane, buf in enumerate(sim.buffer):
        if int(dy.wait_count[lane]) != len(buf) or (
            buf and entry_buffer(engine, lane) != [v.index for v in buf]
        ):
            out.append(f"entry buffer {lane}: engine {entry_buffer(engine, lane)} twin {list(buf)}")
    llm_att = llmlight_travel_time(engine)
    if not close(llm_att, sim.llm_att()):
        out.append(f"LLMLight travel time: engine {llm_att!r} twin {sim.llm_att()!r}")
    if dy.roadlink_light.tolist() != sim.light:
        out.append(f"lights: engine {dy.roadlink_light.tolist()} twin {sim.light}")
    for s, sig in enumerate(sim.signals):
        got = (int(dy.signal_phase[s]), int(dy.signal_target[s]), int(dy.signal_mode[s]))
        want = (sig.phase, sig.target, sig.mode)
        if sig.mode != MODE_GREEN:
            got, want = (*got, int(dy.signal_timer[s])), (*want, sig.timer)
        if got != want or not close(float(dy.signal_elapsed[s]), sig.elapsed):
            out.append(f"signal {s}: engine {got} twin {want}")
        iv = np.array([sig.interval[key] for key in INTERVAL_KEYS])
        for j in np.flatnonzero(~close(dy.signal_interval[s, : len(iv)], iv)):
            out.append(
                f"signal {s} interval {INTERVAL_KEYS[j]}: engine {dy.signal_interval[s, j]!r} "
                f"twin {iv[j]!r}"
            )
        hist = np.zeros(sim.ttc_bins + 1, dtype=np.int64)
        for b, c in sig.ttc.items():
            hist[b] = c
        if not np.array_equal(hist, dy.signal_ttc_hist[s]):
            out.append(f"signal {s} ttc histogram differs")
    return out[:limit]


# --------------------------------------------------------------------------- small test scenarios
def scenario_from(roadnet: dict, flows: list[dict], name: str = "test") -> Scenario:
    """A scenario from a roadnet dict and a flow list (as CityFlow JSON would decode)."""
    network = parse_roadnet(roadnet)
    return Scenario(name, network, parse_flows(flows, network))


def vehicle(**overrides: float) -> dict:
    """The datasets' vehicle parameters, with some changed."""
    return {**DEFAULT_VEHICLE, **overrides}


def corridor_scenario(
    n_vehicles: int = 10, interval: float = 4.0, block: float = 300.0, **veh: float
) -> Scenario:
    """One signal and one route: west to east straight through ``intersection_1_1``."""
    roadnet = grid_roadnet(1, 1, block_ew=block, block_ns=block)
    flow = {
        "vehicle": vehicle(**veh),
        "route": ["road_0_1_0", "road_1_1_0"],
        "interval": interval,
        "startTime": 0,
        "endTime": interval * (n_vehicles - 1),
    }
    return scenario_from(roadnet, [flow], "corridor")


def grid_scenario(
    rows: int,
    cols: int,
    *,
    block_ew: float = 200.0,
    block_ns: float = 200.0,
    rate: float = 400.0,
    seed: int = 0,
    duration: float = 300.0,
    **grid: float,
) -> Scenario:
    """A synthetic grid with Poisson demand."""
    roadnet = grid_roadnet(rows, cols, block_ew=block_ew, block_ns=block_ns, **grid)
    flows = poisson_demand(roadnet, duration=duration, rate=rate, seed=seed)
    return scenario_from(roadnet, flows, f"grid_{rows}x{cols}")
