"""The struct-of-arrays layout shared by the Python face (``engine.py``) and the numba kernels.

Two named tuples are handed to every kernel:

* ``Static`` holds what does not change during an episode (geometry, routes, signal layout, the
  vehicles' parameters and emission schedule);
* ``Dynamic`` holds the state the kernels read and write in place (vehicles, per-drivable queues,
  signals, statistics).

Drivables: lanes and lane links share one index space ``d``. Lanes come first
(``0 <= d < n_lanes``, the network's global lane index), lane links follow
(``d = n_lanes + l`` for lane link ``l``).

Each drivable holds its vehicles in a ring buffer, front (closest to the drivable's end) first:
the ``k``-th vehicle of drivable ``d`` is
``ring[ring_offset[d] + (ring_head[d] + k) % ring_capacity[d]]``. There is no overtaking on a
drivable, so a queue is all that is needed.

Crosses: the points where two lane links of one intersection meet (crossings, merges into one
lane, diverges out of one lane), found at load by :func:`c2t_env.core.geometry.find_crosses`.
Each has two sides, one per lane link; ``link_cross`` lists a link's crosses in CityFlow's order.
"""

from __future__ import annotations

from collections import namedtuple

# Vehicle states (Dynamic.veh_state).
PENDING, WAITING, RUNNING, FINISHED = 0, 1, 2, 3

# Light states of a road link (Dynamic.roadlink_light).
RED, GREEN, YELLOW = 0, 1, 2

# Signal modes (Dynamic.signal_mode).
MODE_GREEN, MODE_YELLOW, MODE_ALL_RED = 0, 1, 2

# Indices into Dynamic.counters (int64).
C_EMITTED = 0  # vehicles emitted so far (waiting + running + finished)
C_WAITING = 1  # vehicles in entry buffers
C_RUNNING = 2  # vehicles on a lane or lane link
C_FINISHED = 3  # vehicles that completed their route
C_NEXT_EMIT = 4  # index of the next vehicle to emit in emission order
C_STEP = 5  # steps simulated since reset
C_HARSH = 6  # harsh-brake onsets (acceleration falls below the harsh threshold)
C_RED_RUNS = 7  # vehicles that entered a junction on red
C_FOLLOW_OVERLAPS = 8  # vehicle-steps ending in an overlap with the vehicle ahead (as CityFlow)
C_VEHICLE_STEPS = 9  # sum over steps of running vehicles
C_DILEMMA = 10  # vehicle-steps in which a vehicle could not stop for a red or yellow light
C_TTC_SAMPLES = 11  # closing follower-leader pairs counted into the TTC histogram
C_MERGE_OVERLAPS = 12  # arrivals on a drivable that overlap its tail (merges, as CityFlow)
C_YIELDS = 13  # vehicle-steps in which a vehicle gave way at a junction crossing
C_LANE_CHANGES = 14  # lane changes completed
C_SHADOWS = 15  # lane-change shadows on the lanes now
C_LC_ABORTS = 16  # lane changes abandoned (the vehicle or its shadow left its lane first)
C_SHADOWS_MADE = 17  # shadows made so far (numbers the shadows' random priorities)
C_LC_NO_SLOT = 18  # lane changes not started because the shadow pool was full
N_COUNTERS = 20

# Indices into Dynamic.totals (float64).
T_TRAVEL_TIME_FINISHED = 0  # sum of finished trips' travel times (s)
T_SPEED_SUM = 1  # sum over running vehicle-steps of speed (m/s)
T_SPEED_SQ_SUM = 2  # sum over running vehicle-steps of speed squared
T_DISTANCE = 3  # distance driven by all vehicles (m)
N_TOTALS = 8

# Columns of Dynamic.signal_interval (float64[n_signals, N_INTERVAL]): per-signal statistics of the
# current decision interval, reset by the engine.
I_DELAY = 0  # vehicle-seconds lost on the signal's incoming lanes and lane links
I_VEHICLE_STEPS = 1  # vehicle-steps on the signal's incoming lanes and lane links
I_THROUGHPUT = 2  # vehicles that crossed the signal's stop lines
I_HARSH = 3  # harsh-brake onsets on the signal's drivables
I_RED_RUNS = 4  # red-light violations at the signal
I_DILEMMA = 5  # vehicle-steps that could not stop for a red or yellow light
I_STEPS = 6  # steps in the interval
I_SPEED_SUM = 7  # sum of speeds over the vehicle-steps
N_INTERVAL = 8

Static = namedtuple(
    "Static",
    [
        # scalars
        "dt",  # float64: step length (s)
        "n_lanes",  # int: number of lanes (drivables below this index are lanes)
        "max_lanes",  # int: most lanes on one road (stride of the route lane-link table)
        "yield_steps_yellow",  # int: steps of yellow on a phase change
        "yield_steps_all_red",  # int: steps of all-red after the yellow
        "turn_speed",  # float64: speed cap on turning lane links (m/s)
        "yield_distance",  # float64: a yielding vehicle stops this far before the crossing (m)
        "crossing_yield",  # bool: vehicles give way at junction crossings (CityFlow's Cross)
        "lane_change",  # bool: vehicles change lanes (CityFlow's laneChange), core/lanechange.py
        "lc_seed",  # int64: seed of the lane-change shadows' random priorities
        "harsh_brake",  # float64: harsh-brake threshold (m/s^2, negative)
        "stop_speed",  # float64: a vehicle slower than this is stopped/waiting (m/s)
        "ttc_bin_width",  # float64: width of a TTC histogram bin (s)
        # drivables (lanes then lane links): float64/int32[n_drivables]
        "drv_length",
        "drv_max_speed",
        "drv_inv_max_speed",  # 1 / speed limit
        "drv_owner",  # signal index whose statistics this drivable feeds, or -1
        "drv_incoming",  # 1 if a lane of a road that ends at a signal (or a lane link of a signal)
        "ring_offset",
        "ring_capacity",
        # lanes: int32[n_lanes]
        "lane_index",
        "lane_road_lanes",  # lanes on the lane's road
        "lane_width",  # float64 (m)
        "lane_out_offsets",  # CSR: lane links starting on the lane (global lane link ids)
        "lane_out_links",
        # lane links: int32/bool[n_lanelinks]
        "link_start_lane",
        "link_end_lane",
        "link_roadlink",
        "link_is_turn",
        "link_priority",  # 0 straight, 1 left, 2 right: lower goes first at a crossing
        "link_cross_offsets",  # CSR over lane links: their crossings, nearest the start first
        "link_cross",  # int32: cross ids
        "link_cross_slot",  # int8: side (0 or 1) of the lane link in that cross
        # junction crossings of two lane links: [n_crosses, 2]
        "cross_link",  # int32: the two lane links (CityFlow's laneLinks[0], laneLinks[1])
        "cross_distance",  # float64: distance of the cross from each link's start (m)
        # road links: int32[n_roadlinks]
        "roadlink_signal",  # signal index of the road link's intersection, or -1 if uncontrolled
        # signals
        "signal_green_offsets",  # CSR over signals: the green phases (global phase ids)
        "signal_green_phases",
        "signal_roadlink_offsets",  # CSR over signals: their road links (global ids)
        "signal_roadlinks",
        "phase_roadlink_offsets",  # CSR over global phases: available road links
        "phase_roadlinks",
        # routes (unique routes; vehicles point to one)
        "route_offsets",  # CSR: road indices
        "route_roads",
        "route_link_offsets",  # start of each route's lane-link table
        "route_link_table",  # int32: lane link chosen from (route position, lane index) or -1
        # vehicles, in emission order: [n_vehicles]
        "veh_route",
        "veh_first_lane",
        "veh_emit_step",  # int64, non-decreasing
        "veh_params",  # float64[n_vehicles, 9], columns network.VEHICLE_FIELDS
        "veh_approach",  # float64: junction-approach / leader-search distance (m), see kernels
        "veh_inv_max_speed",  # float64: 1 / maxSpeed
        "veh_priority",  # int64: distinct random priority, the last tie-break at a crossing
        "veh_visit_offset",  # int64[n_vehicles + 1]: CSR of each vehicle's route positions
        "n_real",  # int: vehicles of the schedule; rows past it are the lane-change shadow
        # pool, each written (from its vehicle's row) when a shadow is made
    ],
)

Dynamic = namedtuple(
    "Dynamic",
    [
        # vehicles: [n_vehicles]
        "veh_state",  # int8: PENDING/WAITING/RUNNING/FINISHED
        "veh_drivable",  # int32
        "veh_route_pos",  # int32: position in the route of the current (or last) road
        "veh_next_link",  # int32: on a lane, the lane link the vehicle takes next (-1: route ends)
        "veh_dis",  # float64: distance of the front bumper from the drivable's start (m)
        "veh_speed",  # float64 (m/s)
        "veh_acc",  # float64: acceleration of the last step (m/s^2)
        "veh_next_speed",  # float64: scratch for the synchronous speed update
        "veh_enter_time",  # float64: emission time (s)
        "veh_finish_time",  # float64: finish time (s), -1 while unfinished
        "veh_distance",  # float64: metres driven
        "veh_free_time",  # float64: free-flow time of the metres driven (s)
        "veh_stops",  # int32: number of moving -> stopped transitions
        "veh_wait",  # float64: current uninterrupted time below stop_speed (s)
        "veh_wait_total",  # float64: total time below stop_speed while running (s)
        "veh_link_wait",  # float64: current waiting time (< stop_speed) on this drivable (s)
        "veh_flags",  # int8: bit 0 moved once, bit 1 braking harshly
        "veh_wait_next",  # int32: next vehicle in the same entry buffer, or -1
        # drivables
        "ring",  # int32[sum of capacities]
        "ring_head",  # int32[n_drivables]
        "ring_count",  # int32[n_drivables]
        # entry buffers (lanes)
        "wait_head",  # int32[n_lanes], -1 when empty
        "wait_tail",  # int32[n_lanes]
        "wait_count",  # int32[n_lanes]
        # signals
        "signal_phase",  # int32: index into the signal's green phases of the current phase
        "signal_target",  # int32: phase being switched to (== signal_phase when settled)
        "signal_mode",  # int8: MODE_GREEN/MODE_YELLOW/MODE_ALL_RED
        "signal_timer",  # int32: steps left in yellow or all-red
        "signal_elapsed",  # float64: seconds since the current phase turned green
        "roadlink_light",  # int8[n_roadlinks]: RED/GREEN/YELLOW
        # statistics
        "counters",  # int64[N_COUNTERS]
        "totals",  # float64[N_TOTALS]
        "ttc_hist",  # int64[n_bins + 1]: network TTC histogram (last bin: overflow)
        "signal_ttc_hist",  # int64[n_signals, n_bins + 1]: current interval, per signal
        "signal_interval",  # float64[n_signals, N_INTERVAL]
        # leaders and junction state of the vehicles: [n_vehicles]
        "veh_leader",  # int32: vehicle ahead (found at the end of the last step), or -1
        "veh_gap",  # float64: bumper-to-bumper gap to it (m)
        "veh_prev_drivable",  # int32: drivable before the current one, -1 after entry
        "veh_link_enter_step",  # int64: step of entering the current lane link (else NOT_ON_LINK)
        "veh_blocker",  # int32: vehicle it yielded to in the last step, or -1
        "veh_next_blocker",  # int32: scratch, the one it yields to in this step
        # lane changing (core/lanechange.py): [n_vehicles + n_shadow_slots]
        "veh_partner",  # int32: a changing vehicle's shadow, a shadow's vehicle, or -1
        "veh_lc_target",  # int32: target lane of this step's signal or of the change, or -1
        "veh_lc_from",  # int32: the lane a change started from
        "veh_lc_dir",  # int8: +1 to the outer lane, -1 to the inner
        "veh_lc_offset",  # float64: lateral offset of a change under way (m)
        "veh_lc_signal",  # int8: made a lane-change signal this step
        "veh_lc_recv",  # int32: the vehicle whose signal it received this step, or -1
        "veh_lc_leader",  # int32: a signalling vehicle's target leader, or -1
        "veh_lc_follower",  # int32: its target follower, or -1
        "veh_lc_leader_gap",  # float64 (m)
        "veh_lc_follower_gap",  # float64 (m)
        "veh_lc_last_change",  # float64: time of its last completed change (s)
        "shadow_free",  # int32[n_shadow_slots]: free shadow slots, a stack
        "lc_buffer",  # int32[n_vehicles + n_shadow_slots]: scratch
        # LLMLight's view of each route position p of vehicle v, at visit_offset[v] + p: the time
        # it was last seen arriving on that road's lanes, if the road ends at a signal, and the
        # time it was seen gone (-1: not yet)
        "visit_enter",  # float64[sum of route lengths]
        "visit_leave",  # float64[sum of route lengths]
        "signal_was_empty",  # int8[n_signals]: no vehicle on its incoming lanes after last step
        # junction crossings, rebuilt every step: [n_crosses, 2]
        "cross_notify_veh",  # int32: per side, the vehicle nearest the cross, or -1
        "cross_notify_dist",  # float64: its distance before the cross (negative: past it) (m)
        # per-lane read-outs refreshed at the end of every simulate() call: [n_lanes]
        "lane_stopped",  # int32: vehicles slower than stop_speed
        "lane_wait",  # float64: sum of their current waiting times (s)
        "lane_front",  # int32: the vehicle nearest the lane's end, -1 if none
        # scratch for moves between drivables: [n_vehicles]
        "move_vehicle",
        "move_key",
        "front_scratch",  # int32[n_drivables]: scratch for the front vehicles' leader search
    ],
)
