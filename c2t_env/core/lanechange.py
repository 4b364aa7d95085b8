"""numba kernels of lane changing: CityFlow's ``SimpleLaneChange`` (``laneChange: true``).

Each step, before the crossings are notified (CityFlow's ``planLaneChange``):

1. *signals* (``SimpleLaneChange::makeSignal``): every real vehicle on a lane, unless it is
   changing already, or within 3 s of the start (CityFlow's cooling time counts from its last
   change, and the vehicle that carries on after a change is a fresh object), or less than 30 m
   before its lane's end, makes a signal. It targets a neighbouring lane only when its own gap
   is between 1.5 lengths and ``2 length + 4 dt maxSpeed`` (a leader close enough to matter, not
   too close), the neighbour lets it drive its route on (or it is on its last road), and the
   neighbour's gap ahead beats its own by more than a length (the inner lane must also beat
   the outer);
2. *schedule* (``Engine::scheduleLaneChange``): each vehicle with a target, in lane order, finds
   its target leader and follower on the target lane, signals them (a vehicle keeps the signal of
   the highest-priority sender, and only if its own priority is lower), and if it received no
   signal itself and both gaps are safe (the leader's at least its own braking distance, the
   follower's at least the follower's) it starts changing: a *shadow* copy of it is put on the
   target lane, in front of the follower.

While changing, the vehicle and its shadow move at the lower of their two speeds; a follower
that received the signal slows to keep its gap (``yieldSpeed``); the lateral offset grows by
``max(0.2 v, 1) dt`` per step and at half the two lanes' widths the shadow carries on as the
vehicle. A change is abandoned if either leaves its lane first. Shadows count in the lanes'
vehicle counts (as CityFlow's do) but not in any vehicle statistic.

Shadows live in a pool of vehicle rows after the schedule's (``Static.n_real`` onward): making
one writes its copy of the vehicle's static row (parameters, route, priority) and takes a free
slot from ``Dynamic.shadow_free``. Where CityFlow's order depends on memory addresses (the order
in which signalling vehicles are scheduled), C2T takes lane order, front first.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from c2t_env.core.rules import route_link, wrap
from c2t_env.core.state import (
    C_LANE_CHANGES,
    C_LC_ABORTS,
    C_LC_NO_SLOT,
    C_SHADOWS,
    C_SHADOWS_MADE,
    RUNNING,
)
from c2t_env.scenarios.network import V_LENGTH, V_MAX_NEG_ACC, V_MAX_SPEED

COOLING_TIME = 3.0  # SimpleLaneChange::coolingTime (s)
MIN_DISTANCE_TO_END = 30.0  # no signal this close to the lane's end (m)
NO_GAP = 1.0e300  # std::numeric_limits<double>::max() stand-in for "no follower"

_jit = njit(cache=True, error_model="numpy", nogil=True)


@_jit
def _ring_index(ring, base, cap, head, n, v):
    """Position of vehicle ``v`` in a ring (front first), or -1."""
    for k in range(n):
        if ring[base + wrap(head + k, cap)] == v:
            return k
    return -1


@_jit
def _ring_remove(ring, ring_offset, ring_capacity, ring_head, ring_count, d, v):
    """Take vehicle ``v`` out of drivable ``d``'s ring, keeping the others' order."""
    base = ring_offset[d]
    cap = ring_capacity[d]
    head = ring_head[d]
    n = ring_count[d]
    k = _ring_index(ring, base, cap, head, n, v)
    if k < 0:
        return
    for j in range(k, n - 1):
        ring[base + wrap(head + j, cap)] = ring[base + wrap(head + j + 1, cap)]
    ring_count[d] = n - 1


@_jit
def _mix(x):
    """splitmix64 finaliser: a well-spread 62-bit value from an integer."""
    z = np.uint64(x) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return np.int64(z >> np.uint64(2))


@_jit
def plan_lane_changes(st, dy, now):
    """Lane-change signals, their schedule and the new shadows of this step (see module doc)."""
    dt = st.dt
    n_lanes = st.n_lanes
    n_real = st.n_real
    max_lanes = st.max_lanes
    length = st.drv_length
    lane_index = st.lane_index
    road_lanes = st.lane_road_lanes
    out_off = st.lane_out_offsets
    out_links = st.lane_out_links
    route_offsets = st.route_offsets
    route_link_offsets = st.route_link_offsets
    route_link_table = st.route_link_table
    veh_route = st.veh_route
    params = st.veh_params
    approach = st.veh_approach
    inv_vmax = st.veh_inv_max_speed
    priority = st.veh_priority
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    state = dy.veh_state
    drivable = dy.veh_drivable
    route_pos = dy.veh_route_pos
    next_link = dy.veh_next_link
    dis = dy.veh_dis
    speed = dy.veh_speed
    acc = dy.veh_acc
    enter_time = dy.veh_enter_time
    gap_of = dy.veh_gap
    prev_drivable = dy.veh_prev_drivable
    link_enter = dy.veh_link_enter_step
    blocker = dy.veh_blocker
    next_blocker = dy.veh_next_blocker
    leader_of = dy.veh_leader
    partner = dy.veh_partner
    target = dy.veh_lc_target
    source_lane = dy.veh_lc_from
    direction = dy.veh_lc_dir
    offset = dy.veh_lc_offset
    signalled = dy.veh_lc_signal
    received = dy.veh_lc_recv
    t_leader = dy.veh_lc_leader
    t_follower = dy.veh_lc_follower
    leader_gap = dy.veh_lc_leader_gap
    follower_gap = dy.veh_lc_follower_gap
    last_change = dy.veh_lc_last_change
    shadow_free = dy.shadow_free
    buffer = dy.lc_buffer
    counters = dy.counters
    n_pool = shadow_free.shape[0]

    # signals of the previous step are gone (LaneChange::clearSignal), changing vehicles' kept
    for d in range(length.shape[0]):
        base = ring_offset[d]
        cap = ring_capacity[d]
        head = ring_head[d]
        for k in range(ring_count[d]):
            v = ring[base + wrap(head + k, cap)]
            received[v] = -1
            if v < n_real and partner[v] < 0:
                signalled[v] = 0
                target[v] = -1

    # 1. signals (SimpleLaneChange::makeSignal), collected in lane order
    count = 0
    for d in range(n_lanes):
        base = ring_offset[d]
        cap = ring_capacity[d]
        head = ring_head[d]
        for k in range(ring_count[d]):
            v = ring[base + wrap(head + k, cap)]
            if v >= n_real:
                continue
            if partner[v] >= 0:  # changing: its plan stands
                buffer[count] = v
                count += 1
                continue
            if now - last_change[v] < COOLING_TIME:
                continue
            signalled[v] = 1
            x = dis[v]
            if length[d] - x < MIN_DISTANCE_TO_END:
                continue
            own_len = params[v, V_LENGTH]
            cur_est = gap_of[v]
            expected = 2.0 * own_len + 4.0 * dt * params[v, V_MAX_SPEED]
            if cur_est > expected or cur_est < 1.5 * own_len:
                continue
            r = veh_route[v]
            rpos = route_pos[v]
            on_last = rpos >= route_offsets[r + 1] - route_offsets[r] - 1
            idx = lane_index[d]
            chosen = -1
            outer_est = 0.0
            for side in range(2):  # outer lane first, then inner
                if side == 0:
                    if idx >= road_lanes[d] - 1:
                        continue
                    lane = d + 1
                else:
                    if idx <= 0:
                        continue
                    lane = d - 1
                if not on_last and (
                    route_link(
                        route_link_table,
                        route_link_offsets,
                        route_offsets,
                        max_lanes,
                        r,
                        rpos,
                        lane_index[lane],
                    )
                    < 0
                ):
                    continue
                # SimpleLaneChange::estimateGap: the nearest vehicle at or ahead of x
                est = length[lane] - x
                lbase = ring_offset[lane]
                lcap = ring_capacity[lane]
                lhead = ring_head[lane]
                best = -1
                for j in range(ring_count[lane]):
                    u = ring[lbase + wrap(lhead + j, lcap)]
                    if dis[u] >= x and (best < 0 or dis[u] < dis[best]):
                        best = u
                if best >= 0:
                    est = dis[best] - x - params[best, V_LENGTH]
                if side == 0:
                    outer_est = est
                    if est > cur_est + own_len:
                        chosen = lane
                elif est > cur_est + own_len and est > outer_est:
                    chosen = lane
            if chosen >= 0:
                target[v] = chosen
                direction[v] = 1 if chosen == d + 1 else -1
                buffer[count] = v
                count += 1

    # 2. the schedule (Engine::scheduleLaneChange)
    for i in range(count):
        v = buffer[i]
        lane_t = target[v]
        cur = drivable[v]
        x = dis[v]
        # LaneChange::updateLeaderAndFollower on the target lane
        tl = -1
        tf = -1
        lbase = ring_offset[lane_t]
        lcap = ring_capacity[lane_t]
        lhead = ring_head[lane_t]
        for j in range(ring_count[lane_t]):
            u = ring[lbase + wrap(lhead + j, lcap)]
            if dis[u] >= x:
                if tl < 0 or dis[u] < dis[tl]:
                    tl = u
            elif tf < 0 or dis[u] > dis[tf]:
                tf = u
        if tl < 0:
            rest = length[cur] - x
            lgap = rest
            nearest = NO_GAP
            for j in range(out_off[lane_t], out_off[lane_t + 1]):
                dj = n_lanes + out_links[j]
                cj = ring_count[dj]
                if cj > 0:
                    u = ring[ring_offset[dj] + wrap(ring_head[dj] + cj - 1, ring_capacity[dj])]
                    if dis[u] + rest < nearest:
                        nearest = dis[u] + rest
                        if nearest < params[u, V_LENGTH]:
                            tl = u
                            lgap = rest - (params[u, V_LENGTH] - nearest)
        else:
            lgap = dis[tl] - x - params[tl, V_LENGTH]
        fgap = x - dis[tf] - params[v, V_LENGTH] if tf >= 0 else NO_GAP
        t_leader[v] = tl
        t_follower[v] = tf
        leader_gap[v] = lgap
        follower_gap[v] = fgap
        # SimpleLaneChange::sendSignal -> Vehicle::receiveSignal
        for side in range(2):
            r_ = tl if side == 0 else tf
            if r_ < 0 or (r_ < n_real and partner[r_] >= 0):
                continue
            src = received[r_]
            if (src < 0 or priority[src] < priority[v]) and (
                not signalled[r_] or priority[r_] < priority[v]
            ):
                received[r_] = v
        # start the change: planned, may change, not changing, both gaps safe, on a lane
        if partner[v] >= 0 or received[v] >= 0 or lane_t == cur or cur >= n_lanes:
            continue
        own_brake = 0.5 * speed[v] * speed[v] / params[v, V_MAX_NEG_ACC]
        follower_brake = 0.5 * speed[tf] * speed[tf] / params[tf, V_MAX_NEG_ACC] if tf >= 0 else 0.0
        if lgap < own_brake or fgap < follower_brake:
            continue
        n_active = counters[C_SHADOWS]
        if n_active >= n_pool:
            counters[C_LC_NO_SLOT] += 1
            continue
        s = shadow_free[n_pool - 1 - n_active]
        # the shadow: the vehicle's copy on the target lane (Engine::insertShadow)
        params[s, :] = params[v, :]
        veh_route[s] = veh_route[v]
        approach[s] = approach[v]
        inv_vmax[s] = inv_vmax[v]
        priority[s] = _mix(st.lc_seed * 1000003 + counters[C_SHADOWS_MADE])
        state[s] = RUNNING
        drivable[s] = lane_t
        route_pos[s] = route_pos[v]
        next_link[s] = route_link(
            route_link_table,
            route_link_offsets,
            route_offsets,
            max_lanes,
            veh_route[v],
            route_pos[v],
            lane_index[lane_t],
        )
        dis[s] = x
        speed[s] = speed[v]
        acc[s] = acc[v]
        enter_time[s] = enter_time[v]
        gap_of[s] = gap_of[v]
        leader_of[s] = -1
        prev_drivable[s] = prev_drivable[v]
        link_enter[s] = link_enter[v]
        blocker[s] = -1
        next_blocker[s] = -1
        partner[s] = v
        partner[v] = s
        received[s] = -1
        signalled[s] = 0
        target[s] = -1
        source_lane[v] = cur
        offset[v] = 0.0
        # into the target lane's queue, just in front of the target follower
        n_t = ring_count[lane_t]
        if n_t >= lcap:
            raise RuntimeError("c2t core: a drivable's vehicle queue overflowed")
        at = n_t
        if tf >= 0:
            at = _ring_index(ring, lbase, lcap, lhead, n_t, tf)
        for j in range(n_t, at, -1):
            ring[lbase + wrap(lhead + j, lcap)] = ring[lbase + wrap(lhead + j - 1, lcap)]
        ring[lbase + wrap(lhead + at, lcap)] = s
        ring_count[lane_t] = n_t + 1
        counters[C_SHADOWS] = n_active + 1
        counters[C_SHADOWS_MADE] += 1


@_jit
def settle_lane_changes(st, dy, now):
    """After the movement: the changes' lateral progress, their ends and their abandonments."""
    dt = st.dt
    n_real = st.n_real
    stop_speed = st.stop_speed
    lane_width = st.lane_width
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    state = dy.veh_state
    drivable = dy.veh_drivable
    route_pos = dy.veh_route_pos
    next_link = dy.veh_next_link
    dis = dy.veh_dis
    speed = dy.veh_speed
    acc = dy.veh_acc
    prev_drivable = dy.veh_prev_drivable
    link_enter = dy.veh_link_enter_step
    blocker = dy.veh_blocker
    next_blocker = dy.veh_next_blocker
    link_wait = dy.veh_link_wait
    partner = dy.veh_partner
    target = dy.veh_lc_target
    source_lane = dy.veh_lc_from
    direction = dy.veh_lc_dir
    offset = dy.veh_lc_offset
    signalled = dy.veh_lc_signal
    last_change = dy.veh_lc_last_change
    shadow_free = dy.shadow_free
    counters = dy.counters
    n_pool = shadow_free.shape[0]
    n_total = partner.shape[0]
    done_from = dy.lc_buffer  # scratch: pairs (shadow, vehicle) of the changes that ended
    n_done = 0
    for s in range(n_real, n_total):
        v = partner[s]
        if v < 0:
            continue
        finished_change = False
        abandon = state[v] != RUNNING or drivable[v] != source_lane[v] or drivable[s] != target[v]
        if not abandon:
            step = max(0.2 * speed[v], 1.0) * dt * direction[v]
            widest = (lane_width[target[v]] + lane_width[source_lane[v]]) / 2.0
            new = min(abs(offset[v] + step), widest)
            offset[v] = new * direction[v]
            finished_change = new >= widest
        if not abandon and not finished_change:
            continue
        if abandon:
            at = drivable[s]
            if at >= 0:
                _ring_remove(ring, ring_offset, ring_capacity, ring_head, ring_count, at, s)
            counters[C_LC_ABORTS] += 1
        else:
            # the shadow carries on as the vehicle: the vehicle takes its place and state
            _ring_remove(ring, ring_offset, ring_capacity, ring_head, ring_count, drivable[v], v)
            lane_t = drivable[s]
            base = ring_offset[lane_t]
            cap = ring_capacity[lane_t]
            head = ring_head[lane_t]
            k = _ring_index(ring, base, cap, head, ring_count[lane_t], s)
            ring[base + wrap(head + k, cap)] = v
            drivable[v] = lane_t
            dis[v] = dis[s]
            speed[v] = speed[s]
            acc[v] = acc[s]
            route_pos[v] = route_pos[s]
            next_link[v] = next_link[s]
            prev_drivable[v] = prev_drivable[s]
            link_enter[v] = link_enter[s]
            blocker[v] = blocker[s]
            next_blocker[v] = next_blocker[s]
            if speed[v] < stop_speed:  # LLMLight restarts a wait on a new drivable
                link_wait[v] = dt
            last_change[v] = 0.0  # sic: CityFlow's carrying-on shadow starts a fresh record
            counters[C_LANE_CHANGES] += 1
            done_from[2 * n_done] = s
            done_from[2 * n_done + 1] = v
            n_done += 1
        partner[v] = -1
        partner[s] = -1
        offset[v] = 0.0
        target[v] = -1
        signalled[v] = 0
        state[s] = 0
        drivable[s] = -1
        n_active = counters[C_SHADOWS] - 1
        shadow_free[n_pool - 1 - n_active] = s
        counters[C_SHADOWS] = n_active
    if n_done == 0:
        return
    # whoever gave way to a shadow this step gave way to the vehicle it became; to the vehicle
    # itself, to nobody (CityFlow drops blockers that left)
    for d in range(ring_count.shape[0]):
        base = ring_offset[d]
        cap = ring_capacity[d]
        head = ring_head[d]
        for k in range(ring_count[d]):
            u = ring[base + wrap(head + k, cap)]
            b = next_blocker[u]
            if b < 0:
                continue
            for j in range(n_done):
                if b == done_from[2 * j]:
                    next_blocker[u] = done_from[2 * j + 1]
                    break
                if b == done_from[2 * j + 1]:
                    next_blocker[u] = -1
                    break


__all__ = ["plan_lane_changes", "settle_lane_changes"]
