"""CityFlow's scalar vehicle rules, as inlined numba functions shared by the step kernels.

Each takes and returns scalars (per-vehicle helpers that took arrays made numba reference-count
every array on each call, which was measured to cost more than the rule itself). The names and
the order of operations follow CityFlow's ``Vehicle`` and ``Cross`` methods so that the floating
point results are CityFlow's.
"""

from __future__ import annotations

import math

from numba import njit

EPS = 1e-8  # CityFlow's epsilon in the stop-before rule
NOT_ON_LINK = 2147483647  # veh_link_enter_step off lane links: CityFlow's numeric_limits<int>::max

_inline = njit(cache=True, error_model="numpy", nogil=True, inline="always")


@_inline
def wrap(slot, cap):
    """``slot % cap`` for ``0 <= slot < 2 * cap`` without an integer division."""
    return slot - cap if slot >= cap else slot


@_inline
def no_collision_speed(v_lead, dec_lead, v_follow, dec_follow, gap, dt, target_gap):
    """Largest next speed that keeps ``target_gap`` if both brake at the given decelerations.

    CityFlow's rule: the follower moves ``(v + v') dt / 2`` this step and then brakes from ``v'``
    at ``dec_follow``; the leader brakes from ``v_lead`` at ``dec_lead``.
    """
    c = v_follow * dt / 2.0 + target_gap - 0.5 * v_lead * v_lead / dec_lead - gap
    a = 0.5 / dec_follow
    b = 0.5 * dt
    if b * b < 4.0 * a * c:
        return -100.0
    v1 = 0.5 / a * (math.sqrt(b * b - 4.0 * a * c) - b)
    v2 = 2.0 * v_lead - dec_lead * dt + 2.0 * (gap - target_gap) / dt
    return min(v1, v2)


@_inline
def car_follow_speed(
    speed, max_neg, usual_neg, min_gap, headway, lead_speed, lead_max_neg, lead_usual_neg, gap, dt
):
    """CityFlow's car-following speed behind a leader ``gap`` metres ahead."""
    vn = no_collision_speed(lead_speed, lead_max_neg, speed, max_neg, gap, dt, 0.0)
    vn = min(vn, no_collision_speed(lead_speed, lead_usual_neg, speed, usual_neg, gap, dt, min_gap))
    assumed_decel = speed - lead_speed if speed > lead_speed else 0.0
    headway_speed = (gap + (lead_speed + assumed_decel / 2.0) * dt - speed * dt / 2.0) / (
        headway + dt / 2.0
    )
    return min(vn, headway_speed)


@_inline
def stop_before_speed(speed, usual_pos, usual_neg, max_neg, distance, dt):
    """CityFlow's speed for stopping before a line ``distance`` metres ahead."""
    nxt = speed + usual_pos * dt
    brake_after_accel = (speed + nxt) * dt / 2.0 + nxt * nxt / usual_neg / 2.0
    if brake_after_accel < distance:
        return nxt  # far enough: may still accelerate (also from standstill)
    if speed <= 0.0:
        return 0.0
    take = 2.0 * distance / (speed + EPS) / dt
    if take >= 1.0:
        return speed - speed / int(take)
    if take <= 0.0:
        return -speed / dt - max_neg  # below any floor: stop as hard as allowed
    return speed - speed / take


@_inline
def route_link(route_link_table, route_link_offsets, route_offsets, max_lanes, r, pos, lane_idx):
    """Lane link taken from lane index ``lane_idx`` of road ``pos`` of route ``r``, or -1 when that
    road is the route's last (or no lane link leads on)."""
    if pos >= route_offsets[r + 1] - route_offsets[r] - 1:
        return -1
    return route_link_table[route_link_offsets[r] + pos * max_lanes + lane_idx]


@_inline
def distance_until_speed(speed, target, acc, dt):
    """CityFlow's ``getDistanceUntilSpeed`` (sic: its first stage divides ``acc`` by ``dt``)."""
    if target <= speed:
        return 0.0
    steps = math.floor((target - speed) / acc / dt)
    reached = speed + steps * acc / dt
    distance = (speed + reached) * (steps * dt) / 2.0
    if reached < target:
        distance += (reached + target) * dt / 2.0
    return distance


@_inline
def reach_steps(speed, distance, target, acc, dt):
    """CityFlow's ``getReachSteps``: steps to cover ``distance`` accelerating at ``acc`` up to
    ``target`` (sic: ``ceil(distance / speed)`` when already faster, whatever ``dt`` is)."""
    if distance <= 0.0:
        return 0
    if speed > target:
        return math.ceil(distance / speed)
    until = distance_until_speed(speed, target, acc, dt)
    if until > distance:
        return math.ceil((math.sqrt(speed * speed + 2.0 * acc * distance) - speed) / acc / dt)
    return math.ceil((target - speed) / acc / dt) + math.ceil((distance - until) / target / dt)


@_inline
def can_yield(distance, speed, max_neg, length, yield_distance):
    """CityFlow's ``Vehicle::canYield``: can stop ``yield_distance`` before a point ``distance``
    ahead, or is wholly past it (``distance < -length``)."""
    if distance > 0.0:
        return 0.5 * speed * speed / max_neg < distance - yield_distance
    return distance < 0.0 and distance + length < 0.0


@_inline
def must_yield(
    d1,
    speed,
    max_neg,
    length,
    usual_pos,
    target,
    prio,
    enter_step,
    priority,
    d2,
    foe_speed,
    foe_max_neg,
    foe_length,
    foe_usual_pos,
    foe_target,
    foe_prio,
    foe_enter_step,
    foe_priority,
    dt,
    yield_distance,
):
    """True where a vehicle ``d1`` m before a cross must give way to the foe notified ``d2`` m
    before it (negative: past it): CityFlow's ``Cross::canPass``, negated, before its deadlock
    check (done by the caller, which holds the blockers).

    The one that cannot stop any more goes; otherwise the higher link type (``prio`` 0 straight,
    1 left, 2 right: lower goes first) goes, unless the lower one would arrive first; between
    equal types the earlier arrival in steps, then the earlier entry into the junction, then the
    nearer one, then the higher random priority. ``target`` is the speed each reaches the cross
    at (the turn speed on a turning link, else its maximum speed), ``enter_step`` the step it
    entered its lane link (``NOT_ON_LINK`` while on a lane).
    """
    if not can_yield(d1, speed, max_neg, length, yield_distance):
        return False
    if not can_yield(d2, foe_speed, foe_max_neg, foe_length, yield_distance):
        return True
    if prio < foe_prio:
        return False
    if d2 <= 0.0:
        return not d2 + foe_length < 0.0
    foe_steps = reach_steps(foe_speed, d2, foe_target, foe_usual_pos, dt)
    my_steps = reach_steps(speed, d1, target, usual_pos, dt)
    if foe_steps > my_steps:
        return False
    if prio > foe_prio or foe_steps < my_steps:
        return True
    if enter_step != foe_enter_step:
        return not enter_step < foe_enter_step
    if d1 != d2:
        return not d1 < d2
    return not priority > foe_priority
