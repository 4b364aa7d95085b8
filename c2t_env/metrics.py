"""Network, safety and signal metrics, and the per-intersection records of a decision interval.

Network metrics (:func:`network_metrics`), each over the episode so far:

* ``att`` (s): average travel time as CityFlow's engine defines it: (sum of finished trips' times
  + sum over every emitted, unfinished vehicle of now - emission time) / (finished + unfinished).
  Vehicles still waiting to enter count.
* ``throughput`` (veh): vehicles that finished their route.
* ``delay`` (s): mean over emitted vehicles of time in the network (waiting to enter included)
  minus the free-flow time of the distance they drove (at min(vehicle, lane) speed limit).
* ``stops_per_vehicle``: mean number of moving-to-stopped (< 0.1 m/s) transitions per emitted
  vehicle.
* ``mean_speed`` (m/s) and ``speed_variance`` (m^2/s^2) over all running vehicle-steps.
* ``ttc_p10``, ``ttc_p25``, ``ttc_p50`` (s): percentiles of rear-end time-to-collision,
  gap / (v_follower - v_leader), over every closing follower-leader pair and step; from a
  histogram with 0.05 s bins (linear inside a bin); values of 50 s and more are reported as 50.
  NaN when no pair was closing.
* ``harsh_brakes_per_km``: onsets of braking harder than -3 m/s^2 per vehicle-kilometre driven.
* ``red_light_violations``: vehicles that entered a junction on red.
* ``oscillation``: phase switches per decision over all signals, in [0, 1].
* LLMLight's metrics (REFERENCE.md section 4, :mod:`c2t_env.protocols`), for comparison with
  published tables: ``llm_att`` (s): per vehicle, its time on the signals' incoming lanes as
  LLMLight measures it (seen there after a step: from the first such time to the first time it is
  not; unfinished vehicles to now), averaged over the vehicles seen there; ``aql`` (veh): mean
  over samples of the number of waiting (< 0.1 m/s) vehicles on the signals' incoming lanes;
  ``awt`` (s): mean over samples of the mean current waiting time of the waiting vehicles (on the
  incoming lanes, seconds since it last moved; or with ``wait_scope="network"``, LLMLight's: every
  waiting running vehicle, a wait restarting on a new drivable). ``aql`` and ``awt`` need an
  :class:`EpisodeRecorder`, sampled at the decision points or, under the ``llmlight`` protocol,
  after every decision interval.

Per-intersection records (:func:`intersection_records`), over the current decision interval
(since the last :meth:`~c2t_env.engine.Engine.begin_interval`), one row per signal with the fields
of the paper's caption schema, dtype :data:`RECORD_DTYPE`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from c2t_env.core.kernels import histogram_quantiles
from c2t_env.core.state import (
    C_FINISHED,
    C_HARSH,
    C_RED_RUNS,
    C_TTC_SAMPLES,
    C_VEHICLE_STEPS,
    FINISHED,
    I_DELAY,
    I_DILEMMA,
    I_HARSH,
    I_RED_RUNS,
    I_STEPS,
    I_THROUGHPUT,
    I_VEHICLE_STEPS,
    RUNNING,
    T_DISTANCE,
    T_SPEED_SQ_SUM,
    T_SPEED_SUM,
)
from c2t_env.engine import TTC_BIN_WIDTH, Engine
from c2t_env.errors import ConfigError
from c2t_env.layout import APPROACH_SIDES, N_APPROACHES, SignalLayout

#: Cap of the TTC histogram (s): percentiles at or above it are reported as this value.
TTC_CAP = 50.0

#: Fields of one intersection record (one signal, one decision interval).
RECORD_DTYPE = np.dtype(
    [
        ("signal", np.int32),  # signal index
        ("time", np.float64),  # simulation time at the end of the interval (s)
        ("phase", np.int32),  # current green phase (index into the signal's green phases)
        ("elapsed", np.float64),  # seconds since the current phase turned green
        ("changing", np.int8),  # 1 while in yellow or all-red
        ("queue", np.float64, (N_APPROACHES,)),  # stopped vehicles per approach (N, E, S, W)
        ("pressure", np.float64, (N_APPROACHES,)),  # movement pressure summed per approach
        ("vehicles", np.float64, (N_APPROACHES,)),  # vehicles per approach
        ("delay", np.float64),  # seconds lost per vehicle present during the interval
        ("throughput", np.float64),  # vehicles that crossed the stop lines in the interval
        ("ttc_p10", np.float64),  # rear-end TTC 10th percentile (s), NaN if none closing
        ("ttc_p50", np.float64),  # rear-end TTC median (s), NaN if none closing
        ("harsh_brakes", np.float64),  # harsh-brake onsets in the interval
        ("red_light_risk", np.int8),  # 1 if a vehicle ran or could not stop for red/yellow
        ("near_speed", np.float64),  # speed of the vehicle nearest a stop line (m/s), NaN if none
        ("near_acc", np.float64),  # its acceleration (m/s^2)
        ("near_distance", np.float64),  # its distance to the stop line (m)
        ("incoming", np.float64),  # vehicles on all incoming lanes now
        ("outgoing", np.float64),  # vehicles on all outgoing lanes now
        ("waiting_time", np.float64),  # sum of current waiting times on incoming lanes now (s)
        ("outgoing_queue", np.float64),  # stopped vehicles on all outgoing lanes now
    ]
)


def ttc_percentiles(hist: np.ndarray, quantiles: tuple[float, ...]) -> np.ndarray:
    """Percentiles of TTC histograms (bins of ``TTC_BIN_WIDTH`` s, last bin = overflow).

    Args:
        hist: ``int64[n_bins + 1]`` counts, or ``int64[n, n_bins + 1]`` for ``n`` histograms.
        quantiles: Quantiles in (0, 1).

    Returns:
        ``float64[len(quantiles)]`` (or ``[n, len(quantiles)]``): NaN where a histogram is empty;
        ``TTC_CAP`` where the quantile falls in the overflow bin; linear inside a bin.
    """
    h = np.ascontiguousarray(np.atleast_2d(hist), dtype=np.int64)
    out = np.empty((h.shape[0], len(quantiles)))
    histogram_quantiles(h, np.asarray(quantiles, dtype=np.float64), TTC_BIN_WIDTH, TTC_CAP, out)
    return out[0] if np.ndim(hist) == 1 else out


class EpisodeRecorder:
    """Samples LLMLight's queue (AQL) and waiting time (AWT) during an episode.

    Pass :meth:`sample` as ``on_decision`` to :func:`c2t_env.controllers.run_controller`, or
    let :func:`c2t_env.protocols.run_protocol` call it where the protocol samples.

    Args:
        engine: The engine.
        layout: Its signal layout (derived from the network if not given).
        wait_scope: ``incoming`` (default): AWT over the waiting vehicles on the signals'
            incoming lanes, each wait counted since the vehicle last moved; ``network``:
            LLMLight's, over every waiting running vehicle, a wait restarting on a new drivable.
    """

    def __init__(
        self, engine: Engine, layout: SignalLayout | None = None, *, wait_scope: str = "incoming"
    ) -> None:
        if wait_scope not in ("incoming", "network"):
            raise ConfigError(f"wait_scope must be 'incoming' or 'network', got {wait_scope!r}")
        self.engine = engine
        self.wait_scope = wait_scope
        layout = layout or SignalLayout.build(engine.network, engine.signal_intersections)
        self._incoming = np.zeros(engine.network.n_lanes, dtype=bool)
        self._incoming[layout.incoming_lanes] = True
        self.queue_samples: list[float] = []
        self.wait_samples: list[float] = []

    def sample(self, engine: Engine | None = None, due: np.ndarray | None = None) -> None:
        """Record the waiting vehicles on the signals' incoming lanes now.

        ``due`` (which signals decided) is accepted so that this method can be passed as
        ``on_decision``; the sample covers the whole network either way.
        """
        engine = engine or self.engine
        stopped, wait = engine.lane_stop_stats()
        n_waiting = int(stopped[self._incoming].sum())
        self.queue_samples.append(float(n_waiting))
        if self.wait_scope == "network":
            dy = engine.state
            waits = dy.veh_link_wait[dy.veh_state == RUNNING]
            waits = waits[waits > 0.0]
            self.wait_samples.append(float(waits.mean()) if len(waits) else 0.0)
        else:
            self.wait_samples.append(
                float(wait[self._incoming].sum()) / n_waiting if n_waiting else 0.0
            )

    @property
    def aql(self) -> float:
        """Mean sampled queue (veh), NaN before the first sample."""
        return float(np.mean(self.queue_samples)) if self.queue_samples else math.nan

    @property
    def awt(self) -> float:
        """Mean sampled current waiting time (s), NaN before the first sample."""
        return float(np.mean(self.wait_samples)) if self.wait_samples else math.nan


def llmlight_travel_time(engine: Engine) -> float:
    """LLMLight's average travel time (s) so far (``llm_att``; ``utils/oneline.py``).

    Per vehicle and signal: from the first time it was seen (after a step) on the signal's
    incoming lanes to the last time it was seen gone from them, or to now if it never was; a
    vehicle that comes back to a signal counts the time in between too, and one seen arriving at
    a signal whose incoming lanes were empty one step before counts as having left at once (until
    it leaves), as LLMLight's bookkeeping does. Summed over signals, averaged over the vehicles
    seen on any signal's incoming lanes; 0 before any was.
    """
    dy, st = engine.state, engine.static
    emitted = int(dy.counters[0])
    offsets = st.veh_visit_offset[: emitted + 1]
    n_visits = int(offsets[-1])
    enter = dy.visit_enter[:n_visits]
    seen = np.flatnonzero(enter >= 0.0)
    if not len(seen):
        return 0.0
    vehicle = np.repeat(np.arange(emitted), np.diff(offsets))[seen]
    position = seen - offsets[vehicle]
    road = st.route_roads[st.route_offsets[st.veh_route[vehicle]] + position]
    key = vehicle * max(engine.n_signals, 1) + engine.road_end_signal[road]
    order = np.argsort(key, kind="stable")
    key, enter_s, leave_s = key[order], enter[seen][order], dy.visit_leave[:n_visits][seen][order]
    starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    first_enter = np.minimum.reduceat(enter_s, starts)
    last_leave = np.maximum.reduceat(leave_s, starts)  # -1 where never seen leaving
    spent = np.where(last_leave >= 0.0, last_leave, engine.time) - first_enter
    per_vehicle = np.bincount(key[starts] // max(engine.n_signals, 1), weights=spent)
    return float(per_vehicle[np.unique(vehicle)].mean())


def network_metrics(engine: Engine, recorder: EpisodeRecorder | None = None) -> dict[str, float]:
    """All network metrics of the episode so far (see the module docstring)."""
    dy = engine.state
    c = dy.counters
    t = dy.totals
    now = engine.time
    emitted = int(dy.counters[0])
    state = dy.veh_state[:emitted]
    enter = dy.veh_enter_time[:emitted]
    finish = dy.veh_finish_time[:emitted]
    in_network = np.where(state == FINISHED, finish, now) - enter
    delay = in_network - dy.veh_free_time[:emitted]
    vehicle_steps = int(c[C_VEHICLE_STEPS])
    mean_speed = t[T_SPEED_SUM] / vehicle_steps if vehicle_steps else math.nan
    speed_var = t[T_SPEED_SQ_SUM] / vehicle_steps - mean_speed**2 if vehicle_steps else math.nan
    p10, p25, p50 = ttc_percentiles(dy.ttc_hist, (0.10, 0.25, 0.50))
    km = t[T_DISTANCE] / 1000.0
    llm_att = llmlight_travel_time(engine)
    counts = engine.counts()
    return {
        "time": now,
        "emitted": emitted,
        "finished": int(c[C_FINISHED]),
        "running": counts["running"],
        "waiting": counts["waiting"],
        "att": float(engine.average_travel_time()),
        "throughput": int(c[C_FINISHED]),
        "delay": float(delay.mean()) if emitted else 0.0,
        "stops_per_vehicle": float(dy.veh_stops[:emitted].mean()) if emitted else 0.0,
        "mean_speed": float(mean_speed),
        "speed_variance": float(max(speed_var, 0.0)) if vehicle_steps else math.nan,
        "ttc_p10": float(p10),
        "ttc_p25": float(p25),
        "ttc_p50": float(p50),
        "ttc_samples": int(c[C_TTC_SAMPLES]),
        "harsh_brakes": int(c[C_HARSH]),
        "harsh_brakes_per_km": float(c[C_HARSH] / km) if km > 0 else 0.0,
        "red_light_violations": int(c[C_RED_RUNS]),
        "oscillation": engine.oscillation_index(),
        "llm_att": llm_att,
        "aql": recorder.aql if recorder is not None else math.nan,
        "awt": recorder.awt if recorder is not None else math.nan,
        "vehicle_steps": vehicle_steps,
    }


def intersection_records(engine: Engine, layout: SignalLayout | None = None) -> np.ndarray:
    """One :data:`RECORD_DTYPE` row per signal for the current decision interval.

    Pass the signals' ``layout`` when calling this often (it is derived from the network).
    """
    return intersection_records_batch([engine], layout)[0]


def intersection_records_batch(
    engines: Sequence[Engine], layout: SignalLayout | None = None
) -> np.ndarray:
    """:func:`intersection_records` of every copy of a batch, ``RECORD_DTYPE[n_copies, n]``.

    ``engines`` are copies of one scenario (a :class:`~c2t_env.batch.BatchedEngine`'s, say);
    the records are computed for all of them at once.
    """
    first = engines[0]
    layout = layout or SignalLayout.build(first.network, first.signal_intersections)
    n_lanes = first.network.n_lanes
    n_sig = first.n_signals
    n_b = len(engines)
    states = [e.state for e in engines]
    rec = np.zeros((n_b, n_sig), dtype=RECORD_DTYPE)
    rec["signal"] = np.arange(n_sig)
    rec["time"] = np.array([e.time for e in engines])[:, None]
    rec["phase"] = np.stack([dy.signal_phase for dy in states])
    rec["elapsed"] = np.stack([dy.signal_elapsed for dy in states])
    rec["changing"] = np.stack([dy.signal_mode for dy in states]) != 0
    counts = np.stack([dy.ring_count[:n_lanes] for dy in states])
    stopped = np.stack([dy.lane_stopped for dy in states])
    wait = np.stack([dy.lane_wait for dy in states])
    rec["vehicles"] = layout.approach_sums(counts)
    rec["queue"] = layout.approach_sums(stopped)
    pressure = layout.movement_pressure(counts)
    rl_signal = first.static.roadlink_signal
    ok = (rl_signal >= 0) & (layout.roadlink_approach >= 0)
    cell = rl_signal[ok] * N_APPROACHES + layout.roadlink_approach[ok]
    per_approach = _per_signal(pressure[:, ok], cell, n_sig * N_APPROACHES)
    rec["pressure"] = per_approach.reshape(n_b, n_sig, N_APPROACHES)
    rec["incoming"] = rec["vehicles"].sum(axis=-1)
    rec["outgoing"] = _per_signal(counts[:, layout.outgoing_lanes], layout.outgoing_signal, n_sig)
    rec["waiting_time"] = _per_signal(wait[:, layout.incoming_lanes], layout.incoming_signal, n_sig)
    rec["outgoing_queue"] = _per_signal(
        stopped[:, layout.outgoing_lanes], layout.outgoing_signal, n_sig
    )
    iv = np.stack([dy.signal_interval for dy in states])
    present = iv[..., I_VEHICLE_STEPS] / np.maximum(iv[..., I_STEPS], 1.0)
    rec["delay"] = np.where(present > 0, iv[..., I_DELAY] / np.maximum(present, 1e-12), 0.0)
    rec["throughput"] = iv[..., I_THROUGHPUT]
    rec["harsh_brakes"] = iv[..., I_HARSH]
    rec["red_light_risk"] = (iv[..., I_RED_RUNS] + iv[..., I_DILEMMA]) > 0
    hist = np.stack([dy.signal_ttc_hist for dy in states]).reshape(n_b * n_sig, -1)
    pct = ttc_percentiles(hist, (0.1, 0.5)).reshape(n_b, n_sig, 2)
    rec["ttc_p10"] = pct[..., 0]
    rec["ttc_p50"] = pct[..., 1]
    # the vehicle nearest a stop line, over each signal's approach lanes
    lane_length = first.network.lane_length[layout.signal_lanes]
    front = np.stack([dy.lane_front for dy in states])[:, layout.signal_lanes]
    has = layout.signal_lanes_mask & (front >= 0)
    safe = np.where(has, front, 0)
    dis = np.stack([dy.veh_dis[safe[b]] for b, dy in enumerate(states)])
    dist = np.where(has, lane_length - dis, np.inf)
    j = np.argmin(dist, axis=-1)[..., None]
    v = np.take_along_axis(safe, j, -1)[..., 0]
    found = np.take_along_axis(has, j, -1)[..., 0]
    speed = np.stack([dy.veh_speed[v[b]] for b, dy in enumerate(states)])
    acc = np.stack([dy.veh_acc[v[b]] for b, dy in enumerate(states)])
    rec["near_speed"] = np.where(found, speed, np.nan)
    rec["near_acc"] = np.where(found, acc, np.nan)
    rec["near_distance"] = np.where(found, np.take_along_axis(dist, j, -1)[..., 0], np.nan)
    return rec


def _per_signal(values: np.ndarray, signal: np.ndarray, n_sig: int) -> np.ndarray:
    """Sums of ``values[:, k]`` by ``signal[k]``, ``float64[n_copies, n_sig]`` (one
    ``bincount``: each sum is accumulated in ``k`` order, as ``np.add.at`` does)."""
    n_b = values.shape[0]
    cells = (np.arange(n_b)[:, None] * n_sig + signal[None, :]).ravel()
    weights = np.asarray(values, dtype=np.float64).ravel()
    return np.bincount(cells, weights=weights, minlength=n_b * n_sig).reshape(n_b, n_sig)


__all__ = [
    "APPROACH_SIDES",
    "RECORD_DTYPE",
    "TTC_CAP",
    "EpisodeRecorder",
    "intersection_records",
    "intersection_records_batch",
    "llmlight_travel_time",
    "network_metrics",
    "ttc_percentiles",
]
