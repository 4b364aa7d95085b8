"""numba kernels of the microscopic simulator: state arrays in, state arrays out.

One call of :func:`simulate` advances the whole network by ``n_steps`` steps of ``Static.dt``
seconds. Each step follows CityFlow's ``Engine::nextStep`` (``REFERENCE.md`` section 1):

1. emission: vehicles whose emission step has come join their first lane's entry buffer;
2. entry: the head of each entry buffer enters its lane when the lane's tail is farther than
   the tail's length plus the entering vehicle's ``minGap``;
3. lane changes, with ``Static.lane_change`` (:mod:`c2t_env.core.lanechange`: signals, their
   schedule, new shadows), then every leader again, as CityFlow does;
4. crossings: each junction crossing of two lane links learns, per side, the vehicle nearest to
   it (:func:`notify_crosses`, CityFlow's ``notifyCross``);
5. decision: every running vehicle's next speed from the state at the start of the step
   (synchronous update): CityFlow's safe-speed car following behind the leader found at the end
   of the previous step, the lane-change yields, then the junction rules (red or yellow, a full
   end lane, the turn speed) and the yield at crossings (``rules.must_yield``, CityFlow's
   ``Cross::canPass``);
6. movement: trapezoid position update, transfers between drivables, trip completion; then the
   lane changes' progress and ends, and LLMLight's look at the signals' incoming lanes;
7. leaders: every vehicle's leader and gap from the new positions (:func:`update_leaders`);
8. signals: yellow and all-red timers advance.

:func:`simulate_batch` runs :func:`simulate` on every copy of a batch in a ``prange`` loop.

Implementation note: every phase function copies the arrays it uses out of the ``Static`` and
``Dynamic`` named tuples into locals before its loops. Touching a tuple of many arrays inside a
loop makes numba reference-count every member on each iteration, which was measured at ~60x
slower on this kernel. Per-vehicle helpers are inlined and take scalars or plain arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from c2t_env.core.lanechange import plan_lane_changes, settle_lane_changes
from c2t_env.core.rules import (
    NOT_ON_LINK,
    car_follow_speed,
    must_yield,
    no_collision_speed,
    route_link,
    stop_before_speed,
    wrap,
)
from c2t_env.core.state import (
    C_DILEMMA,
    C_EMITTED,
    C_FINISHED,
    C_FOLLOW_OVERLAPS,
    C_HARSH,
    C_MERGE_OVERLAPS,
    C_NEXT_EMIT,
    C_RED_RUNS,
    C_RUNNING,
    C_STEP,
    C_TTC_SAMPLES,
    C_VEHICLE_STEPS,
    C_WAITING,
    C_YIELDS,
    FINISHED,
    GREEN,
    I_DELAY,
    I_DILEMMA,
    I_HARSH,
    I_RED_RUNS,
    I_SPEED_SUM,
    I_STEPS,
    I_THROUGHPUT,
    I_VEHICLE_STEPS,
    MODE_ALL_RED,
    MODE_GREEN,
    MODE_YELLOW,
    RED,
    RUNNING,
    T_DISTANCE,
    T_SPEED_SQ_SUM,
    T_SPEED_SUM,
    T_TRAVEL_TIME_FINISHED,
    WAITING,
    YELLOW,
)
from c2t_env.scenarios.network import (
    V_HEADWAY,
    V_LENGTH,
    V_MAX_NEG_ACC,
    V_MAX_POS_ACC,
    V_MAX_SPEED,
    V_MIN_GAP,
    V_USUAL_NEG_ACC,
    V_USUAL_POS_ACC,
)

FLAG_MOVED = 1  # veh_flags bit: the vehicle has moved once (a later stop counts as a stop)
FLAG_HARSH = 2  # veh_flags bit: the vehicle braked harshly in the previous step
MAX_PATH_LOOKAHEAD = 64  # drivables a leader search may cross (the distance limit ends it first)

_jit = njit(cache=True, error_model="numpy", nogil=True)


# ----------------------------------------------------------------------------- signals
@_jit
def set_signal_lights(st, dy, s):
    """Recompute the lights of signal ``s``'s road links from its phase, target and mode."""
    light = dy.roadlink_light
    sig_rl = st.signal_roadlinks
    ph_off = st.phase_roadlink_offsets
    ph_rl = st.phase_roadlinks
    first = st.signal_green_offsets[s]
    cur_phase = st.signal_green_phases[first + dy.signal_phase[s]]
    tgt_phase = st.signal_green_phases[first + dy.signal_target[s]]
    lo = st.signal_roadlink_offsets[s]
    hi = st.signal_roadlink_offsets[s + 1]
    mode = dy.signal_mode[s]
    for j in range(lo, hi):
        light[sig_rl[j]] = 0
    # bit 0: available in the current phase; bit 1: available in the target phase
    for j in range(ph_off[cur_phase], ph_off[cur_phase + 1]):
        light[ph_rl[j]] |= 1
    for j in range(ph_off[tgt_phase], ph_off[tgt_phase + 1]):
        light[ph_rl[j]] |= 2
    for j in range(lo, hi):
        rl = sig_rl[j]
        bits = light[rl]
        if mode == MODE_GREEN:
            light[rl] = GREEN if bits & 1 else RED
        elif bits == 3:
            light[rl] = GREEN  # green in both phases: stays green through the change
        elif bits == 1 and mode == MODE_YELLOW:
            light[rl] = YELLOW
        else:
            light[rl] = RED


@_jit
def request_phases(st, dy, requested, switched):
    """Apply phase requests (``requested[s]`` = green-phase index, or -1 for none).

    A request for another phase starts yellow, then all-red, then the new phase. A request at
    time 0 takes effect at once. A request during a change redirects the change. ``switched[s]``
    is set to 1 where a change started or was redirected.
    """
    at_start = dy.counters[C_STEP] == 0
    yellow_steps = st.yield_steps_yellow
    all_red_steps = st.yield_steps_all_red
    phase = dy.signal_phase
    target = dy.signal_target
    mode = dy.signal_mode
    timer = dy.signal_timer
    elapsed = dy.signal_elapsed
    for s in range(requested.shape[0]):
        switched[s] = 0
        k = requested[s]
        if k < 0:
            continue
        if mode[s] == MODE_GREEN and k == phase[s]:
            continue
        if mode[s] != MODE_GREEN:
            if k != target[s]:
                target[s] = k
                switched[s] = 1
                set_signal_lights(st, dy, s)
            continue
        switched[s] = 1
        target[s] = k
        if at_start or (yellow_steps == 0 and all_red_steps == 0):
            phase[s] = k
            elapsed[s] = 0.0
        elif yellow_steps > 0:
            mode[s] = MODE_YELLOW
            timer[s] = yellow_steps
        else:
            mode[s] = MODE_ALL_RED
            timer[s] = all_red_steps
        set_signal_lights(st, dy, s)


@_jit
def tick_signals(st, dy):
    """Advance every signal's clock by one step; end yellow and all-red when due."""
    dt = st.dt
    all_red_steps = st.yield_steps_all_red
    phase = dy.signal_phase
    target = dy.signal_target
    mode = dy.signal_mode
    timer = dy.signal_timer
    elapsed = dy.signal_elapsed
    interval = dy.signal_interval
    for s in range(phase.shape[0]):
        elapsed[s] += dt
        interval[s, I_STEPS] += 1.0
        m = mode[s]
        if m == MODE_GREEN:
            continue
        timer[s] -= 1
        if timer[s] > 0:
            continue
        if m == MODE_YELLOW and all_red_steps > 0:
            mode[s] = MODE_ALL_RED
            timer[s] = all_red_steps
        else:
            mode[s] = MODE_GREEN
            phase[s] = target[s]
            elapsed[s] = 0.0
        set_signal_lights(st, dy, s)


# ----------------------------------------------------------------------------- step phases
@_jit
def emit_vehicles(st, dy, step, now):
    """Vehicles whose emission step has come join their first lane's entry buffer."""
    emit_step = st.veh_emit_step
    first_lane = st.veh_first_lane
    state = dy.veh_state
    enter_time = dy.veh_enter_time
    wait_next = dy.veh_wait_next
    wait_head = dy.wait_head
    wait_tail = dy.wait_tail
    wait_count = dy.wait_count
    counters = dy.counters
    n_vehicles = emit_step.shape[0]
    i = counters[C_NEXT_EMIT]
    while i < n_vehicles and emit_step[i] <= step:
        lane = first_lane[i]
        state[i] = WAITING
        enter_time[i] = now
        wait_next[i] = -1
        if wait_count[lane] == 0:
            wait_head[lane] = i
        else:
            wait_next[wait_tail[lane]] = i
        wait_tail[lane] = i
        wait_count[lane] += 1
        counters[C_EMITTED] += 1
        counters[C_WAITING] += 1
        i += 1
    counters[C_NEXT_EMIT] = i


@_jit
def enter_vehicles(st, dy, now):
    """The head of each entry buffer enters its lane if the lane's tail has moved far enough."""
    params = st.veh_params
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    wait_head = dy.wait_head
    wait_count = dy.wait_count
    wait_next = dy.veh_wait_next
    state = dy.veh_state
    drivable = dy.veh_drivable
    route_pos = dy.veh_route_pos
    next_link = dy.veh_next_link
    veh_route = st.veh_route
    route_offsets = st.route_offsets
    route_link_offsets = st.route_link_offsets
    route_link_table = st.route_link_table
    lane_index = st.lane_index
    max_lanes = st.max_lanes
    dis = dy.veh_dis
    speed = dy.veh_speed
    acc = dy.veh_acc
    counters = dy.counters
    n_lanes = st.n_lanes
    fronts = dy.front_scratch
    owner_of = st.drv_owner
    visit_offset = st.veh_visit_offset
    visit_enter = dy.visit_enter
    visit_leave = dy.visit_leave
    was_empty = dy.signal_was_empty
    seen_at = now + st.dt
    prev_drivable = dy.veh_prev_drivable
    link_enter = dy.veh_link_enter_step
    blocker = dy.veh_blocker
    next_blocker = dy.veh_next_blocker
    leader_of = dy.veh_leader
    gap_of = dy.veh_gap
    for lane in range(n_lanes):
        if wait_count[lane] == 0:
            continue
        v = wait_head[lane]
        n = ring_count[lane]
        cap = ring_capacity[lane]
        tail = -1
        if n > 0:
            tail = ring[ring_offset[lane] + wrap(ring_head[lane] + n - 1, cap)]
            if dis[tail] <= params[tail, V_LENGTH] + params[v, V_MIN_GAP]:
                continue
        if n >= cap:
            continue
        wait_head[lane] = wait_next[v]
        wait_count[lane] -= 1
        ring[ring_offset[lane] + wrap(ring_head[lane] + n, cap)] = v
        ring_count[lane] = n + 1
        state[v] = RUNNING
        drivable[v] = lane
        route_pos[v] = 0
        next_link[v] = route_link(
            route_link_table,
            route_link_offsets,
            route_offsets,
            max_lanes,
            veh_route[v],
            0,
            lane_index[lane],
        )
        dis[v] = 0.0
        speed[v] = 0.0
        acc[v] = 0.0
        prev_drivable[v] = -1
        link_enter[v] = NOT_ON_LINK
        if owner_of[lane] >= 0:  # seen on a signal's incoming lane after this step
            visit_enter[visit_offset[v]] = seen_at
            if was_empty[owner_of[lane]]:
                visit_leave[visit_offset[v]] = seen_at
        blocker[v] = -1
        next_blocker[v] = -1
        if n > 0:
            leader_of[v] = tail
            gap_of[v] = dis[tail] - params[tail, V_LENGTH]
        else:  # CityFlow looks ahead at once (handleWaiting), before the next lane's entry
            fronts[0] = v
            path_leaders(st, dy, fronts, 1)
        counters[C_WAITING] -= 1
        counters[C_RUNNING] += 1


@_jit
def path_leaders(st, dy, vehicles, n):
    """CityFlow's leader search for the front vehicles of drivables (``updateLeaderAndGap``).

    For ``vehicles[:n]``, each the front vehicle of its drivable, walks the path ahead: at a lane
    link the last vehicle of *every* lane link out of the same start lane (they overlap at their
    start), at a lane its last vehicle; stops at the first drivable that holds one, or once the
    distance covered exceeds the vehicle's approach distance. Writes ``veh_leader`` (-1: none)
    and ``veh_gap``.
    """
    n_lanes = st.n_lanes
    max_lanes = st.max_lanes
    length = st.drv_length
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    out_off = st.lane_out_offsets
    out_links = st.lane_out_links
    link_end = st.link_end_lane
    lane_index = st.lane_index
    route_offsets = st.route_offsets
    route_link_offsets = st.route_link_offsets
    route_link_table = st.route_link_table
    veh_route = st.veh_route
    params = st.veh_params
    approach = st.veh_approach
    dis = dy.veh_dis
    drivable = dy.veh_drivable
    next_link_of = dy.veh_next_link
    route_pos_of = dy.veh_route_pos
    leader_of = dy.veh_leader
    gap_of = dy.veh_gap
    for i in range(n):
        v = vehicles[i]
        d = drivable[v]
        horizon = approach[v]
        leader = -1
        gap = 0.0
        cur = d
        rpos = route_pos_of[v]
        dist = length[d] - dis[v]
        for _ in range(MAX_PATH_LOOKAHEAD):
            if cur < n_lanes:
                if cur == d:
                    nl = next_link_of[v]
                else:
                    nl = route_link(
                        route_link_table,
                        route_link_offsets,
                        route_offsets,
                        max_lanes,
                        veh_route[v],
                        rpos,
                        lane_index[cur],
                    )
                if nl < 0:
                    break
                nxt = n_lanes + nl
                npos = rpos
                for j in range(out_off[cur], out_off[cur + 1]):
                    dj = n_lanes + out_links[j]
                    cj = ring_count[dj]
                    if cj > 0:
                        u = ring[ring_offset[dj] + wrap(ring_head[dj] + cj - 1, ring_capacity[dj])]
                        g = dist + dis[u] - params[u, V_LENGTH]
                        if leader < 0 or g < gap:
                            leader = u
                            gap = g
                if leader >= 0:
                    break
            else:
                nxt = link_end[cur - n_lanes]
                npos = rpos + 1
                cj = ring_count[nxt]
                if cj > 0:
                    u = ring[ring_offset[nxt] + wrap(ring_head[nxt] + cj - 1, ring_capacity[nxt])]
                    leader = u
                    gap = dist + dis[u] - params[u, V_LENGTH]
                    break
            dist += length[nxt]
            if dist > horizon:
                break
            cur = nxt
            rpos = npos
        leader_of[v] = leader
        if leader >= 0:  # sic CityFlow: without a leader the last gap stays (lane changes read it)
            gap_of[v] = gap


@_jit
def update_leaders(st, dy):
    """Every running vehicle's leader and gap, from the positions after this step's movement.

    As CityFlow's ``updateLeaderAndGap``: the vehicle ahead on the same drivable, or for a
    drivable's front vehicle the first one found along its path (:func:`path_leaders`). Also
    commits the blockers decided this step (a blocker that left the network is dropped).
    """
    length = st.drv_length
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    params = st.veh_params
    dis = dy.veh_dis
    leader_of = dy.veh_leader
    gap_of = dy.veh_gap
    state = dy.veh_state
    blocker = dy.veh_blocker
    next_blocker = dy.veh_next_blocker
    fronts = dy.front_scratch
    n_fronts = 0
    for d in range(length.shape[0]):
        n = ring_count[d]
        if n == 0:
            continue
        base = ring_offset[d]
        cap = ring_capacity[d]
        head = ring_head[d]
        prev = -1
        for k in range(n):
            v = ring[base + wrap(head + k, cap)]
            b = next_blocker[v]
            blocker[v] = b if b < 0 or state[b] == RUNNING else -1
            if prev >= 0:
                leader_of[v] = prev
                gap_of[v] = dis[prev] - params[prev, V_LENGTH] - dis[v]
            else:
                fronts[n_fronts] = v
                n_fronts += 1
            prev = v
    path_leaders(st, dy, fronts, n_fronts)


@_jit
def notify_crosses(st, dy):
    """Register at every junction crossing the vehicle nearest to it on each of its lane links.

    CityFlow's ``notifyCross``. For each lane link, its crosses are taken from the link's end
    backwards and given, in turn, to: the last vehicle of the end lane if it came from this link
    and its tail has not yet cleared the cross (a negative distance: metres past the cross);
    each vehicle on the link, front first, until its tail is past the cross; and, while the link
    is green, the front vehicle of the start lane if it will take the link (distance to the
    cross, however far it is). A cross keeps, per side, one vehicle and its distance.
    """
    n_lanes = st.n_lanes
    length = st.drv_length
    cross_off = st.link_cross_offsets
    link_cross = st.link_cross
    link_slot = st.link_cross_slot
    cross_dist = st.cross_distance
    link_start = st.link_start_lane
    link_end = st.link_end_lane
    link_rl = st.link_roadlink
    params = st.veh_params
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    dis = dy.veh_dis
    prev_drivable = dy.veh_prev_drivable
    next_link_of = dy.veh_next_link
    light = dy.roadlink_light
    notify_veh = dy.cross_notify_veh
    notify_dist = dy.cross_notify_dist
    notify_veh[:] = -1
    if not st.crossing_yield:
        return
    for link in range(link_start.shape[0]):
        lo = cross_off[link]
        r = cross_off[link + 1] - 1
        if r < lo:
            continue
        d = n_lanes + link
        link_len = length[d]
        # the end lane's last vehicle, still partly on this link
        e = link_end[link]
        ce = ring_count[e]
        if ce > 0:
            u = ring[ring_offset[e] + wrap(ring_head[e] + ce - 1, ring_capacity[e])]
            if prev_drivable[u] == d:
                tail = dis[u] - params[u, V_LENGTH]
                while r >= lo:
                    c = link_cross[r]
                    slot = link_slot[r]
                    to_end = link_len - cross_dist[c, slot]
                    if to_end + tail < 0.0:
                        notify_veh[c, slot] = u
                        notify_dist[c, slot] = -(dis[u] + to_end)
                        r -= 1
                    else:
                        break
        # the vehicles on the link, front first
        base = ring_offset[d]
        cap = ring_capacity[d]
        head = ring_head[d]
        for k in range(ring_count[d]):
            u = ring[base + wrap(head + k, cap)]
            at = dis[u]
            while r >= lo:
                c = link_cross[r]
                slot = link_slot[r]
                cd = cross_dist[c, slot]
                if at > cd and at - cd - params[u, V_LENGTH] > 0.0:
                    break  # this vehicle has cleared the cross: the next one may not have
                notify_veh[c, slot] = u
                notify_dist[c, slot] = cd - at
                r -= 1
        # the front vehicle of the start lane, when it will take this link on green
        s = link_start[link]
        if r >= lo and ring_count[s] > 0 and light[link_rl[link]] == GREEN:
            f = ring[ring_offset[s] + ring_head[s]]
            if next_link_of[f] == link:
                to_start = length[s] - dis[f]
                while r >= lo:
                    c = link_cross[r]
                    slot = link_slot[r]
                    notify_veh[c, slot] = f
                    notify_dist[c, slot] = to_start + cross_dist[c, slot]
                    r -= 1


@_jit
def decide_speeds(st, dy):
    """Next speed of every running vehicle, from the state at the start of the step."""
    dt = st.dt
    n_lanes = st.n_lanes
    turn_speed = st.turn_speed
    yield_distance = st.yield_distance
    length = st.drv_length
    drv_max_speed = st.drv_max_speed
    owner_of = st.drv_owner
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    link_end = st.link_end_lane
    link_rl = st.link_roadlink
    link_turn = st.link_is_turn
    prio = st.link_priority
    cross_off = st.link_cross_offsets
    link_cross = st.link_cross
    link_slot = st.link_cross_slot
    cross_dist = st.cross_distance
    cross_link = st.cross_link
    priority = st.veh_priority
    params = st.veh_params
    dis = dy.veh_dis
    speed_of = dy.veh_speed
    next_link_of = dy.veh_next_link
    next_speed = dy.veh_next_speed
    leader_of = dy.veh_leader
    gap_of = dy.veh_gap
    blocker = dy.veh_blocker
    next_blocker = dy.veh_next_blocker
    link_enter = dy.veh_link_enter_step
    notify_veh = dy.cross_notify_veh
    notify_dist = dy.cross_notify_dist
    light = dy.roadlink_light
    lane_change = st.lane_change
    crossing_yield = st.crossing_yield
    n_real = st.n_real
    veh_route = st.veh_route
    route_offsets = st.route_offsets
    route_pos_of = dy.veh_route_pos
    lc_recv = dy.veh_lc_recv
    lc_leader = dy.veh_lc_leader
    lc_follower = dy.veh_lc_follower
    lc_follower_gap = dy.veh_lc_follower_gap
    partner = dy.veh_partner
    ttc_hist = dy.ttc_hist
    sig_ttc = dy.signal_ttc_hist
    sig_iv = dy.signal_interval
    counters = dy.counters
    n_bins = ttc_hist.shape[0] - 1
    inv_bin = 1.0 / st.ttc_bin_width
    veh_approach = st.veh_approach

    for d in range(length.shape[0]):
        n = ring_count[d]
        if n == 0:
            continue
        d_len = length[d]
        owner = owner_of[d]
        is_link = d >= n_lanes
        base = ring_offset[d]
        cap = ring_capacity[d]
        head = ring_head[d]
        for k in range(n):
            v = ring[base + wrap(head + k, cap)]
            speed = speed_of[v]
            vmax = params[v, V_MAX_SPEED]
            vn = min(vmax, speed + params[v, V_MAX_POS_ACC] * dt, drv_max_speed[d])
            next_blocker[v] = -1

            # ---- car following and rear-end TTC
            leader = leader_of[v]
            if leader >= 0:
                gap = gap_of[v]
                lead_speed = speed_of[leader]
                vn = min(
                    vn,
                    car_follow_speed(
                        speed,
                        params[v, V_MAX_NEG_ACC],
                        params[v, V_USUAL_NEG_ACC],
                        params[v, V_MIN_GAP],
                        params[v, V_HEADWAY],
                        lead_speed,
                        params[leader, V_MAX_NEG_ACC],
                        params[leader, V_USUAL_NEG_ACC],
                        gap,
                        dt,
                    ),
                )
                if speed > lead_speed and v < n_real:  # shadows are no vehicles of their own
                    scaled = max(gap, 0.0) / (speed - lead_speed) * inv_bin
                    b = int(scaled) if scaled < n_bins else n_bins
                    ttc_hist[b] += 1
                    counters[C_TTC_SAMPLES] += 1
                    if owner >= 0:
                        sig_ttc[owner, b] += 1

            # ---- lane changing: give way to a changer, brake for the end of a dead-end lane
            if lane_change:
                src = lc_recv[v]
                if src >= 0 and lc_leader[src] != v:  # SimpleLaneChange::yieldSpeed
                    tf = lc_follower[src]
                    safe = 0.0
                    if tf >= 0:
                        safe = 0.5 * speed_of[tf] * speed_of[tf] / params[tf, V_MAX_NEG_ACC]
                    y = no_collision_speed(
                        speed_of[src],
                        params[src, V_MAX_NEG_ACC],
                        speed,
                        params[v, V_MAX_NEG_ACC],
                        lc_follower_gap[src] - safe,
                        dt,
                        0.0,
                    )
                    if y >= 0.0:
                        vn = min(vn, y)
                if not is_link and next_link_of[v] < 0:  # Router::onValidLane
                    r = veh_route[v]
                    if route_pos_of[v] < route_offsets[r + 1] - route_offsets[r] - 1:
                        vn = min(
                            vn,
                            no_collision_speed(
                                0.0,
                                1.0,
                                speed,
                                params[v, V_MAX_NEG_ACC],
                                d_len - dis[v],
                                dt,
                                params[v, V_MIN_GAP],
                            ),
                        )

            # ---- junction: red/yellow, full end lane, turn speed, then the crossings
            if is_link:
                link = d - n_lanes
                to_link_start = dis[v]
            else:
                link = next_link_of[v]
                if link < 0:
                    next_speed[v] = max(vn, speed - params[v, V_MAX_NEG_ACC] * dt)
                    continue
                distance = d_len - dis[v]
                if distance > veh_approach[v]:
                    next_speed[v] = max(vn, speed - params[v, V_MAX_NEG_ACC] * dt)
                    continue
                to_link_start = -distance
                lt = light[link_rl[link]]
                blocked = lt != GREEN
                if not blocked:
                    e = link_end[link]
                    ce = ring_count[e]
                    if ce > 0:
                        t = ring[ring_offset[e] + wrap(ring_head[e] + ce - 1, ring_capacity[e])]
                        can_enter = (
                            dis[t] > params[t, V_LENGTH] + params[v, V_LENGTH] or speed_of[t] >= 2.0
                        )
                        blocked = not can_enter
                if blocked:
                    if speed * speed / (2.0 * params[v, V_MAX_NEG_ACC]) > distance:
                        if lt != GREEN:  # cannot stop any more: it goes on
                            counters[C_DILEMMA] += 1
                            if owner >= 0:
                                sig_iv[owner, I_DILEMMA] += 1.0
                    else:
                        vn = min(
                            vn,
                            stop_before_speed(
                                speed,
                                params[v, V_USUAL_POS_ACC],
                                params[v, V_USUAL_NEG_ACC],
                                params[v, V_MAX_NEG_ACC],
                                distance,
                                dt,
                            ),
                        )
                        next_speed[v] = max(vn, speed - params[v, V_MAX_NEG_ACC] * dt)
                        continue
                if link_turn[link]:
                    vn = min(vn, turn_speed)
            target = turn_speed if link_turn[link] else vmax
            for j in range(cross_off[link], cross_off[link + 1] if crossing_yield else 0):
                c = link_cross[j]
                slot = link_slot[j]
                on_link = cross_dist[c, slot]
                if on_link < to_link_start:
                    continue  # already past it
                foe = notify_veh[c, 1 - slot]
                if foe < 0:
                    continue
                foe_link = cross_link[c, 1 - slot]
                d1 = on_link - to_link_start
                if not must_yield(
                    d1,
                    speed,
                    params[v, V_MAX_NEG_ACC],
                    params[v, V_LENGTH],
                    params[v, V_USUAL_POS_ACC],
                    target,
                    prio[link],
                    link_enter[v],
                    priority[v],
                    notify_dist[c, 1 - slot],
                    speed_of[foe],
                    params[foe, V_MAX_NEG_ACC],
                    params[foe, V_LENGTH],
                    params[foe, V_USUAL_POS_ACC],
                    turn_speed if link_turn[foe_link] else params[foe, V_MAX_SPEED],
                    prio[foe_link],
                    link_enter[foe],
                    priority[foe],
                    dt,
                    yield_distance,
                ):
                    continue
                # a wait that would close a cycle of blockers is a deadlock: it goes instead
                fast = foe
                slow = foe
                deadlock = False
                while fast >= 0 and blocker[fast] >= 0:
                    slow = blocker[slow]
                    fast = blocker[blocker[fast]]
                    if slow == fast:
                        deadlock = True
                        break
                if deadlock:
                    continue
                vn = min(
                    vn,
                    stop_before_speed(
                        speed,
                        params[v, V_USUAL_POS_ACC],
                        params[v, V_USUAL_NEG_ACC],
                        params[v, V_MAX_NEG_ACC],
                        d1 - yield_distance,
                        dt,
                    ),
                )
                next_blocker[v] = foe
                counters[C_YIELDS] += 1
                break

            next_speed[v] = max(vn, speed - params[v, V_MAX_NEG_ACC] * dt)

    if lane_change:  # a changing vehicle and its shadow move together, at the lower speed
        for s in range(n_real, partner.shape[0]):
            v = partner[s]
            if v >= 0:
                both = min(next_speed[v], next_speed[s])
                next_speed[v] = both
                next_speed[s] = both


@_jit
def move_vehicles(st, dy, step, now):
    """Trapezoid position update, per-vehicle statistics and transfers between drivables."""
    dt = st.dt
    n_lanes = st.n_lanes
    max_lanes = st.max_lanes
    harsh_brake = st.harsh_brake
    stop_speed = st.stop_speed
    length = st.drv_length
    owner_of = st.drv_owner
    n_real = st.n_real
    visit_offset = st.veh_visit_offset
    visit_enter = dy.visit_enter
    visit_leave = dy.visit_leave
    was_empty = dy.signal_was_empty
    seen_at = (step + 1) * dt  # LLMLight looks at the lanes after each step
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    lane_index = st.lane_index
    link_end = st.link_end_lane
    link_rl = st.link_roadlink
    rl_signal = st.roadlink_signal
    route_offsets = st.route_offsets
    route_link_offsets = st.route_link_offsets
    route_link_table = st.route_link_table
    veh_route = st.veh_route
    params = st.veh_params
    state = dy.veh_state
    drivable = dy.veh_drivable
    route_pos_of = dy.veh_route_pos
    next_link_of = dy.veh_next_link
    dis = dy.veh_dis
    speed_of = dy.veh_speed
    acc_of = dy.veh_acc
    next_speed = dy.veh_next_speed
    enter_time = dy.veh_enter_time
    finish_time = dy.veh_finish_time
    distance_of = dy.veh_distance
    free_time = dy.veh_free_time
    stops = dy.veh_stops
    wait = dy.veh_wait
    wait_total = dy.veh_wait_total
    flags_of = dy.veh_flags
    light = dy.roadlink_light
    sig_iv = dy.signal_interval
    counters = dy.counters
    totals = dy.totals
    move_vehicle = dy.move_vehicle
    move_key = dy.move_key
    inv_vmax = st.veh_inv_max_speed
    inv_drv = st.drv_inv_max_speed
    prev_drivable = dy.veh_prev_drivable
    link_enter = dy.veh_link_enter_step
    link_wait = dy.veh_link_wait

    n_moves = 0
    speed_sum = 0.0
    speed_sq_sum = 0.0
    distance_sum = 0.0
    for d in range(length.shape[0]):
        n = ring_count[d]
        if n == 0:
            continue
        d_len = length[d]
        owner = owner_of[d]
        inv_drv_max = inv_drv[d]
        base = ring_offset[d]
        cap = ring_capacity[d]
        head = ring_head[d]
        n_leave = 0
        leave_prefix = True  # the leaving vehicles are the first n_leave of the ring
        leader_stays = False
        leader_dis = 0.0
        leader_len = 0.0
        for k in range(n):
            v = ring[base + wrap(head + k, cap)]
            speed = speed_of[v]
            vn = next_speed[v]
            if vn < 0.0:
                delta = 0.5 * speed * speed / params[v, V_MAX_NEG_ACC]
                vn = 0.0
            else:
                delta = (speed + vn) * dt / 2.0
            new_dis = dis[v] + delta
            if k > 0 and leader_stays and new_dis > leader_dis - leader_len:
                # as in CityFlow, nothing stops a vehicle from overlapping its leader; counted
                counters[C_FOLLOW_OVERLAPS] += 1
            # statistics of this vehicle-step
            acc = (vn - speed) / dt
            acc_of[v] = acc
            speed_of[v] = vn
            dis[v] = new_dis
            if v < n_real:  # a lane-change shadow is not a vehicle of its own
                flags = flags_of[v]
                if acc < harsh_brake:
                    if not flags & FLAG_HARSH:
                        counters[C_HARSH] += 1
                        if owner >= 0:
                            sig_iv[owner, I_HARSH] += 1.0
                    flags |= FLAG_HARSH
                else:
                    flags &= ~FLAG_HARSH
                if vn < stop_speed:
                    if flags & FLAG_MOVED and speed >= stop_speed:
                        stops[v] += 1
                    wait[v] += dt
                    wait_total[v] += dt
                    link_wait[v] += dt  # restarted below if the vehicle changes drivable
                else:
                    flags |= FLAG_MOVED
                    wait[v] = 0.0
                    link_wait[v] = 0.0
                flags_of[v] = flags
                # 1 / min(vehicle limit, lane limit)
                inv_free = max(inv_vmax[v], inv_drv_max)
                distance_of[v] += delta
                free_time[v] += delta * inv_free
                speed_sum += vn
                speed_sq_sum += vn * vn
                distance_sum += delta
                if owner >= 0:
                    sig_iv[owner, I_DELAY] += dt - delta * inv_free
                    sig_iv[owner, I_VEHICLE_STEPS] += 1.0
                    sig_iv[owner, I_SPEED_SUM] += vn
            leader_stays = new_dis <= d_len
            leader_dis = new_dis
            leader_len = params[v, V_LENGTH]
            if not leader_stays:
                if n_leave < k:
                    leave_prefix = False
                n_leave += 1
                move_vehicle[n_moves] = v
                n_moves += 1
        if n_leave > 0:
            if leave_prefix:
                ring_head[d] = wrap(head + n_leave, cap)
            else:
                # an overlapping vehicle left past the one ahead of it: keep the rest in order
                kept = 0
                for k in range(n):
                    u = ring[base + wrap(head + k, cap)]
                    if dis[u] <= d_len:
                        ring[base + wrap(head + kept, cap)] = u
                        kept += 1
            ring_count[d] = n - n_leave
    counters[C_VEHICLE_STEPS] += counters[C_RUNNING]
    totals[T_SPEED_SUM] += speed_sum
    totals[T_SPEED_SQ_SUM] += speed_sq_sum
    totals[T_DISTANCE] += distance_sum

    # follow each leaving vehicle along its path; finish it at the end of its route
    n_keep = 0
    for m in range(n_moves):
        v = move_vehicle[m]
        if v >= n_real:  # a shadow past its lane's end: its change is abandoned (settle)
            drivable[v] = -1
            continue
        d = drivable[v]
        x = dis[v]
        rpos = route_pos_of[v]
        finished = False
        while x > length[d]:
            if d < n_lanes:
                if owner_of[d] >= 0 and v < n_real:  # leaves a signal's incoming lane
                    visit_leave[visit_offset[v] + rpos] = seen_at
                nl = route_link(
                    route_link_table,
                    route_link_offsets,
                    route_offsets,
                    max_lanes,
                    veh_route[v],
                    rpos,
                    lane_index[d],
                )
                if nl < 0:
                    finished = True
                    break
                rl = link_rl[nl]
                s = rl_signal[rl]
                if s >= 0:
                    sig_iv[s, I_THROUGHPUT] += 1.0
                    if light[rl] == RED:
                        sig_iv[s, I_RED_RUNS] += 1.0
                        counters[C_RED_RUNS] += 1
                nxt = n_lanes + nl
            else:
                nxt = link_end[d - n_lanes]
                rpos += 1
            x -= length[d]
            d = nxt
        if finished:
            state[v] = FINISHED
            finish_time[v] = now
            counters[C_FINISHED] += 1
            counters[C_RUNNING] -= 1
            totals[T_TRAVEL_TIME_FINISHED] += now - enter_time[v]
            continue
        prev_drivable[v] = drivable[v]
        link_enter[v] = step if d >= n_lanes else NOT_ON_LINK
        if d < n_lanes and owner_of[d] >= 0 and v < n_real:  # seen on an incoming lane
            k = visit_offset[v] + rpos
            visit_enter[k] = seen_at
            if was_empty[owner_of[d]]:  # sic LLMLight: all seen after an empty look "left"
                visit_leave[k] = seen_at
        if speed_of[v] < stop_speed:
            link_wait[v] = dt  # LLMLight restarts a waiting time on a new drivable
        drivable[v] = d
        dis[v] = x
        route_pos_of[v] = rpos
        if d < n_lanes:
            next_link_of[v] = route_link(
                route_link_table,
                route_link_offsets,
                route_offsets,
                max_lanes,
                veh_route[v],
                rpos,
                lane_index[d],
            )
        move_vehicle[n_keep] = v
        # arrivals on the same drivable are queued farthest first
        move_key[n_keep] = d * 1.0e7 - x
        n_keep += 1

    if n_keep == 0:
        return
    order = np.argsort(move_key[:n_keep], kind="mergesort")
    for i in range(n_keep):
        v = move_vehicle[order[i]]
        d = drivable[v]
        n = ring_count[d]
        cap = ring_capacity[d]
        if n > 0:
            # as in CityFlow, an arrival may overlap the drivable's tail (a merge); counted
            tail = ring[ring_offset[d] + wrap(ring_head[d] + n - 1, cap)]
            if dis[v] > dis[tail] - params[tail, V_LENGTH]:
                counters[C_MERGE_OVERLAPS] += 1
        if n >= cap:
            raise RuntimeError("c2t core: a drivable's vehicle queue overflowed")
        ring[ring_offset[d] + wrap(ring_head[d] + n, cap)] = v
        ring_count[d] = n + 1


@_jit
def observe_signals(st, dy):
    """Which signals have no vehicle (shadows included) on their incoming lanes after the step:
    LLMLight marks everyone it sees at such a signal one step later as having left it."""
    owner_of = st.drv_owner
    ring_count = dy.ring_count
    was_empty = dy.signal_was_empty
    was_empty[:] = 1
    for d in range(st.n_lanes):
        if owner_of[d] >= 0 and ring_count[d] > 0:
            was_empty[owner_of[d]] = 0


@_jit
def lane_stop_stats(st, dy, stopped_out, wait_out, front_out):
    """Per lane: vehicles slower than ``stop_speed`` (``int32[n_lanes]``), the sum of their
    current waiting times (``float64[n_lanes]``, s) and the front vehicle (``int32``, -1 if none).
    """
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    speed = dy.veh_speed
    wait = dy.veh_wait
    stop_speed = st.stop_speed
    for d in range(st.n_lanes):
        c = 0
        w = 0.0
        for k in range(ring_count[d]):
            v = ring[ring_offset[d] + wrap(ring_head[d] + k, ring_capacity[d])]
            if speed[v] < stop_speed:
                c += 1
                w += wait[v]
        stopped_out[d] = c
        wait_out[d] = w
        front_out[d] = ring[ring_offset[d] + ring_head[d]] if ring_count[d] > 0 else -1


@_jit
def simulate(st, dy, n_steps):
    """Advance the network by ``n_steps`` steps of ``st.dt`` seconds, in place."""
    counters = dy.counters
    dt = st.dt
    for _ in range(n_steps):
        step = counters[C_STEP]
        now = step * dt
        emit_vehicles(st, dy, step, now)
        enter_vehicles(st, dy, now)
        if st.lane_change:
            plan_lane_changes(st, dy, now)
            update_leaders(st, dy)  # as CityFlow does after planning the changes
        notify_crosses(st, dy)
        decide_speeds(st, dy)
        move_vehicles(st, dy, step, now)
        if st.lane_change:
            settle_lane_changes(st, dy, now)
        observe_signals(st, dy)
        update_leaders(st, dy)
        tick_signals(st, dy)
        counters[C_STEP] = step + 1
    lane_stop_stats(st, dy, dy.lane_stopped, dy.lane_wait, dy.lane_front)


# ----------------------------------------------------------------------------- emission schedule
@_jit
def emission_steps(interval, start_time, end_time, dt, n_steps):
    """CityFlow's flow emission rule, replayed for ``n_steps`` steps.

    For each flow: a vehicle at ``startTime`` and then one every ``interval`` seconds while the
    time is at most ``endTime`` (-1: forever), with CityFlow's floating-point time accumulation.

    Args:
        interval: float64[n_flows] (> 0).
        start_time: float64[n_flows].
        end_time: float64[n_flows], -1 for never ending.
        dt: Step length (s).
        n_steps: Number of steps to lay out.

    Returns:
        ``(flow int32[n], step int64[n])`` of all emissions, ordered by step then flow.
    """
    n_flows = interval.shape[0]
    # The clock every flow reads, accumulated by dt as CityFlow does, once for all flows; each
    # flow's replay starts at its first step with clock >= startTime (before it a flow neither
    # emits nor ends, endTime being >= startTime), so a day of one-vehicle flows costs a binary
    # search each instead of a walk over every step up to its departure.
    clock = np.empty(n_steps, dtype=np.float64)
    current = 0.0
    for s in range(n_steps):
        clock[s] = current
        current += dt
    first = np.searchsorted(clock, start_time)
    total = 0
    for f in range(n_flows):
        acc = interval[f]
        for s in range(first[f], n_steps):
            if end_time[f] != -1.0 and clock[s] > end_time[f]:
                break
            while acc >= interval[f]:
                total += 1
                acc -= interval[f]
            acc += dt
    flows = np.empty(total, dtype=np.int32)
    steps = np.empty(total, dtype=np.int64)
    j = 0
    for f in range(n_flows):
        acc = interval[f]
        for s in range(first[f], n_steps):
            if end_time[f] != -1.0 and clock[s] > end_time[f]:
                break
            while acc >= interval[f]:
                flows[j] = f
                steps[j] = s
                j += 1
                acc -= interval[f]
            acc += dt
    order = np.argsort(steps * max(n_flows, 1) + flows, kind="mergesort")
    return flows[order], steps[order]


# ----------------------------------------------------------------------------- read-outs
@_jit
def histogram_quantiles(hist, quantiles, bin_width, cap, out):
    """Quantiles of histograms ``int64[n, n_bins + 1]`` (last bin = overflow) into
    ``out: float64[n, n_quantiles]``: linear inside a bin, ``cap`` in the overflow bin, NaN for an
    empty histogram."""
    n, width = hist.shape
    n_bins = width - 1
    for r in range(n):
        total = 0
        for b in range(width):
            total += hist[r, b]
        for i in range(quantiles.shape[0]):
            if total == 0:
                out[r, i] = np.nan
                continue
            target = quantiles[i] * total
            cum = 0
            b = 0
            while b < width:
                if cum + hist[r, b] >= target:
                    break
                cum += hist[r, b]
                b += 1
            if b >= n_bins:
                out[r, i] = min(cap, n_bins * bin_width)
            elif hist[r, b] > 0:
                out[r, i] = (b + (target - cum) / hist[r, b]) * bin_width
            else:
                out[r, i] = b * bin_width


@_jit
def gather_vehicles(st, dy, out_vehicle, out_drivable):
    """All running vehicles, drivable by drivable, front first (lane-change shadows left out).
    Returns how many were written."""
    ring = dy.ring
    ring_offset = st.ring_offset
    ring_capacity = st.ring_capacity
    ring_head = dy.ring_head
    ring_count = dy.ring_count
    n_real = st.n_real
    j = 0
    for d in range(ring_count.shape[0]):
        for k in range(ring_count[d]):
            v = ring[ring_offset[d] + wrap(ring_head[d] + k, ring_capacity[d])]
            if v < n_real:
                out_vehicle[j] = v
                out_drivable[j] = d
                j += 1
    return j


# ----------------------------------------------------------------------------- batches
@njit(cache=True, error_model="numpy", nogil=True, parallel=True)
def simulate_batch(statics, dynamics, n_steps):
    """:func:`simulate` on every copy of a batch, the copies spread over the cores.

    Args:
        statics: typed list of ``Static``, one per copy.
        dynamics: typed list of ``Dynamic``, one per copy (advanced in place).
        n_steps: int64[n_copies]: steps to advance each copy by.
    """
    n = len(statics)
    for i in prange(n):
        b = np.int64(i)  # prange counts in uint64; the typed lists index with int64
        simulate(statics[b], dynamics[b], n_steps[b])


@njit(cache=True, error_model="numpy", nogil=True)
def request_phases_batch(statics, dynamics, requested, switched):
    """:func:`request_phases` on every copy: ``requested`` and ``switched`` are
    ``int32[n_copies, n_signals]`` and ``int8[n_copies, n_signals]``."""
    for i in range(len(statics)):
        request_phases(statics[i], dynamics[i], requested[i], switched[i])
