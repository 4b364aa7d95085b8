"""Record an episode of the traffic MDP to a ``.c2treplay`` file (:mod:`c2t_env.replay.format`).

The episode runs through :class:`~c2t_env.vector.VectorTrafficEnv` with one copy, the path that
``recipes`` evaluate policies and controllers on (:meth:`~c2t_env.vector.VectorTrafficEnv.
run_episodes` / ``run_controllers``), so a recording is the episode that was scored. The env
steps from one decision point to the next in one kernel call; :class:`_SteppedBatch` runs those
steps one at a time instead (the same kernel, the same states) and hands each to a
:class:`StepCapture`, which writes the state after it: vehicles, signals, queues and the step's
events (harsh-brake onsets, red-light entries, follower-leader pairs under the TTC threshold).
At each decision the acting signals' records (the same rows the env rewards) go to the file,
with what an ``annotate`` callback adds (the recipes add captions and the C2T reward's streams,
which this package cannot compute: nothing in ``c2t_env`` imports ``c2t_reward``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from c2t_env.core.kernels import FLAG_HARSH
from c2t_env.core.state import C_FINISHED, C_HARSH, C_RED_RUNS, C_RUNNING, C_WAITING, RED
from c2t_env.engine import Engine
from c2t_env.metrics import RECORD_DTYPE
from c2t_env.replay.format import SUFFIX, ReplayError, ReplayWriter, json_safe
from c2t_env.replay.geometry import DrivableGeometry
from c2t_env.scenarios import BUILTIN_SCENARIOS
from c2t_env.scenarios.network import Scenario
from c2t_env.scenarios.registry import builtin_roadnet

#: Rear-end time-to-collision below which a follower-leader pair is marked (s): the reward
#: layer's safety-mask threshold (``SafetyMask.ttc_min``).
TTC_THRESHOLD = 1.5
#: Highest speed the file holds (cm/s in a uint16).
_MAX_SPEED_CMS = np.iinfo(np.uint16).max

#: ``annotate(signals, records, r_ext) -> list[dict]``: extra keys for each decision's record.
Annotate = Callable[[np.ndarray, np.ndarray, np.ndarray], list[dict[str, Any]]]


def _intersection_roads(scenario: Scenario) -> list[list[int]]:
    """The roads of each intersection in its roadnet ``roads`` list's order (CityFlow draws its
    outline from them in that order), read again from the roadnet; where there is none, the
    roads that start or end there in road order."""
    net = scenario.network
    roadnet = None
    try:
        if scenario.roadnet_file:
            roadnet = json.loads(Path(scenario.roadnet_file).read_text(encoding="utf-8"))
        elif scenario.name in BUILTIN_SCENARIOS:
            roadnet = builtin_roadnet(scenario.name)
    except (OSError, ValueError):  # the engine has the network already; the order is cosmetic
        roadnet = None
    if roadnet is not None:
        index = {rid: r for r, rid in enumerate(net.road_ids)}
        try:
            return [
                [index[name] for name in inter.get("roads", [])]
                for inter in roadnet["intersections"]
            ]
        except (KeyError, TypeError):
            pass
    out: list[list[int]] = [[] for _ in range(net.n_intersections)]
    for r in range(net.n_roads):
        out[int(net.road_start[r])].append(r)
        if net.road_end[r] != net.road_start[r]:
            out[int(net.road_end[r])].append(r)
    return out


def network_header(engine: Engine) -> dict[str, Any]:
    """The header's ``network``: what the viewer draws and the CityFlow export writes."""
    net = engine.network
    geometry = DrivableGeometry.build(net)
    inter_roads = _intersection_roads(engine.scenario)
    roads = []
    for r in range(net.n_roads):
        pts = net.road_points[net.road_point_offsets[r] : net.road_point_offsets[r + 1]]
        lo, hi = int(net.road_lane_offsets[r]), int(net.road_lane_offsets[r + 1])
        roads.append(
            {
                "id": net.road_ids[r],
                "start": int(net.road_start[r]),
                "end": int(net.road_end[r]),
                "points": pts.tolist(),
                "lanes": [lo, hi],
            }
        )
    intersections = [
        {
            "id": net.intersection_ids[i],
            "point": net.intersection_xy[i].tolist(),
            "width": float(net.intersection_width[i]),
            "virtual": bool(net.intersection_virtual[i]),
            "roads": inter_roads[i],
            "n_phases": int(
                net.intersection_phase_offsets[i + 1] - net.intersection_phase_offsets[i]
            ),
        }
        for i in range(net.n_intersections)
    ]
    return {
        "n_lanes": int(net.n_lanes),
        "drivable_point_offsets": geometry.point_offsets.tolist(),
        "drivable_points": np.round(geometry.points, 3).tolist(),
        "lane_road": net.lane_road.tolist(),
        "lane_index": net.lane_index.tolist(),
        "lane_width": net.lane_width.tolist(),
        "lane_length": net.lane_length.tolist(),
        "roads": roads,
        "intersections": intersections,
        "signals": engine.signal_intersections.tolist(),
        "signal_ids": [net.intersection_ids[i] for i in engine.signal_intersections],
        "green_phases": [engine.green_phase_ids(s).tolist() for s in range(engine.n_signals)],
        "roadlink_intersection": net.roadlink_intersection.tolist(),
        "roadlink_start_road": net.roadlink_start_road.tolist(),
        "roadlink_end_road": net.roadlink_end_road.tolist(),
        "roadlink_signal": engine.static.roadlink_signal.tolist(),
        "lanelink_roadlink": net.lanelink_roadlink.tolist(),
        "lanelink_start_lane": net.lanelink_start_lane.tolist(),
        "lanelink_end_lane": net.lanelink_end_lane.tolist(),
    }


def vehicle_table(engine: Engine) -> dict[str, np.ndarray]:
    """The vehicles block: flow, index within the flow (CityFlow's ``flow_<f>_<k>``), length and
    width of every vehicle of the schedule, in emission order."""
    flow = np.asarray(engine.vehicle_flow, dtype=np.int32)
    index = np.zeros(len(flow), dtype=np.int32)
    seen: dict[int, int] = {}
    for v, f in enumerate(flow.tolist()):
        index[v] = seen.get(f, 0)
        seen[f] = index[v] + 1
    params = engine.static.veh_params[: len(flow)]
    return {
        "flow": flow,
        "index_in_flow": index,
        "length": params[:, 0].astype(np.float32),
        "width": params[:, 1].astype(np.float32),
    }


class StepCapture:
    """Writes the engine's state after each step to a :class:`ReplayWriter`.

    Args:
        engine: The engine being stepped.
        writer: Where the steps go.
        ttc_threshold: Pairs whose rear-end TTC is below this (s) are marked.
    """

    def __init__(self, engine: Engine, writer: ReplayWriter, ttc_threshold: float) -> None:
        self.engine = engine
        self.writer = writer
        self.ttc_threshold = float(ttc_threshold)
        self.n_real = int(engine.static.n_real)
        self.n_lanes = int(engine.network.n_lanes)
        self.link_roadlink = engine.static.link_roadlink
        self._harsh = np.zeros(self.n_real, dtype=bool)
        self._drivable = np.full(self.n_real, -1, dtype=np.int32)
        self._light = engine.state.roadlink_light.copy()
        #: Events found and events the engine counted, to check the former against the latter.
        self.found = {"harsh": 0, "red": 0}
        self._counted0 = self._counted()
        #: Wall-clock seconds spent capturing and writing steps.
        self.seconds = 0.0

    def _counted(self) -> dict[str, int]:
        c = self.engine.state.counters
        return {"harsh": int(c[C_HARSH]), "red": int(c[C_RED_RUNS])}

    @property
    def counted(self) -> dict[str, int]:
        """Harsh-brake onsets and red-light entries the engine counted since the first step."""
        now = self._counted()
        return {k: now[k] - self._counted0[k] for k in now}

    def before_step(self) -> None:
        """Note the lights the next step moves under (after this decision's phase requests)."""
        self._light[:] = self.engine.state.roadlink_light

    def capture(self) -> None:
        """Write the current state as one step."""
        start = time.perf_counter()
        self._capture()
        self.seconds += time.perf_counter() - start

    def _capture(self) -> None:
        engine = self.engine
        dy = engine.state
        veh, drv = engine.running_vehicles()
        keep = veh < self.n_real  # lane-change shadows are no vehicles of their own
        veh, drv = veh[keep], drv[keep]
        order = np.argsort(veh, kind="stable")
        veh, drv = veh[order], drv[order]
        speed = dy.veh_speed[veh]
        harsh_now = (dy.veh_flags[: self.n_real] & FLAG_HARSH) != 0
        harsh = np.flatnonzero(harsh_now & ~self._harsh).astype(np.int32)
        self._harsh = harsh_now
        # entered a lane link this step from elsewhere, while its road link showed red
        on_link = drv >= self.n_lanes
        entered = on_link & (self._drivable[veh] != drv)
        rl = self.link_roadlink[drv[entered] - self.n_lanes]
        red = veh[entered][self._light[rl] == RED].astype(np.int32)
        self._drivable[:] = -1
        self._drivable[veh] = drv
        self.found["harsh"] += len(harsh)
        self.found["red"] += len(red)
        # rear-end TTC of the follower-leader pairs now (the kernel's definition)
        leader = dy.veh_leader[veh]
        has = (leader >= 0) & (leader < self.n_real)
        f, lead = veh[has], leader[has]
        closing = dy.veh_speed[f] - dy.veh_speed[lead]
        with np.errstate(divide="ignore", invalid="ignore"):
            ttc = np.where(closing > 0, np.maximum(dy.veh_gap[f], 0.0) / closing, np.inf)
        low = ttc < self.ttc_threshold
        columns = {
            "n_vehicles": len(veh),
            "vehicle": veh,
            "drivable": drv,
            "dis_cm": np.round(dy.veh_dis[veh] * 100.0),
            "speed_cms": np.clip(np.round(speed * 100.0), 0, _MAX_SPEED_CMS),
            "phase": dy.signal_phase,
            "mode": dy.signal_mode,
            "light": dy.roadlink_light,
            "stopped": np.minimum(dy.lane_stopped, np.iinfo(np.int16).max),
            "stats": [
                engine.time,
                dy.counters[C_RUNNING],
                dy.counters[C_WAITING],
                dy.counters[C_FINISHED],
                engine.average_travel_time(),
            ],
            "harsh_count": len(harsh),
            "harsh": harsh,
            "red_count": len(red),
            "red": red,
            "ttc_count": int(low.sum()),
            "ttc_follower": f[low],
            "ttc_leader": lead[low],
            "ttc_ms": np.round(ttc[low] * 1000.0),
        }
        self.writer.add_step(engine.steps, columns)


class _SteppedBatch:
    """A :class:`~c2t_env.batch.BatchedEngine` of one copy whose ``run_steps`` runs one step
    per kernel call and captures each; everything else is the batch's own."""

    def __init__(self, batch, capture: StepCapture) -> None:
        self._batch = batch
        self._capture = capture
        self._started = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._batch, name)

    def run_steps(self, n_steps) -> None:
        if not self._started:  # the state after reset, before the first step
            self._capture.capture()
            self._started = True
        n = int(np.broadcast_to(np.asarray(n_steps, dtype=np.int64), (1,))[0])
        engine = self._capture.engine
        # The engine's own kernel call: the batch's costs ~10 ms a call (it hands the kernel
        # every copy's state), the engine's ~0.1 ms; both advance the same state arrays. Lay the
        # demand out first, as the batch would, and let the batch take the new arrays if it grew.
        if engine.ensure_horizon(n):
            self._batch._take_state()
        for _ in range(n):
            self._capture.before_step()
            engine.run_steps(1)
            self._capture.capture()


@dataclass(frozen=True)
class RecordResult:
    """What :func:`record_episode` wrote.

    Attributes:
        path: The replay file.
        steps: Steps recorded (the state after reset included).
        decisions: Records written.
        metrics: The episode's network metrics.
        wall_s: Wall-clock seconds of the run, recording included.
        bytes: Size of the file.
    """

    path: Path
    steps: int
    decisions: int
    metrics: dict[str, Any]
    wall_s: float
    bytes: int


def _record_dict(row: np.void) -> dict[str, Any]:
    return {name: json_safe(np.asarray(row[name]).tolist()) for name in RECORD_DTYPE.names}


def record_episode(
    vec,
    out: str | Path,
    *,
    act: Callable[[np.ndarray], np.ndarray] | None = None,
    controller: Any = None,
    run: dict[str, Any] | None = None,
    annotate: Annotate | None = None,
    ttc_threshold: float = TTC_THRESHOLD,
    chunk_steps: int | None = None,
) -> RecordResult:
    """Run one episode of ``vec`` (one copy) under a policy or a controller and record it.

    Args:
        vec: A :class:`~c2t_env.vector.VectorTrafficEnv` with ``num_envs=1`` (reset here).
        out: The ``.c2treplay`` file to write.
        act: ``act(observation float32[1, n, dim]) -> int[1, n]`` (a policy), or
        controller: a signal controller (:mod:`c2t_env.controllers`); exactly one of the two.
        run: What ran, for the header (scenario, controller or policy, seed, ...).
        annotate: Extra keys for each decision's record (see :data:`Annotate`).
        ttc_threshold: TTC (s) below which a pair is marked.
        chunk_steps: Steps per chunk (default :data:`~c2t_env.replay.format.CHUNK_STEPS`).

    Returns:
        A :class:`RecordResult`.

    Raises:
        ReplayError: More than one copy, neither or both of ``act`` and ``controller``, a bad
            ``out`` name, or a file that cannot be written.
    """
    if vec.num_envs != 1:
        raise ReplayError(f"a replay records one env copy, got num_envs={vec.num_envs}")
    if (act is None) == (controller is None):
        raise ReplayError("record_episode needs either act= (a policy) or controller=")
    if not ttc_threshold > 0:
        raise ReplayError(f"ttc_threshold must be > 0 s, got {ttc_threshold}")
    out = Path(out)
    if out.suffix != SUFFIX:
        raise ReplayError(f"the replay file must end in {SUFFIX}, got {str(out)!r}")
    engine = vec.engines[0]
    header = {
        "run": {
            **(run or {}),
            "scenario": vec.scenario.name,
            "dt": engine.dt,
            "seconds": vec.horizon,
            "timing": {
                "green": vec.timing.green,
                "yellow": vec.timing.yellow,
                "all_red": vec.timing.all_red,
            },
            "decision": vec.decision,
            "lane_change": bool(engine.lane_change),
            "ttc_threshold": float(ttc_threshold),
            "harsh_brake": engine.harsh_brake,
        },
        "network": network_header(engine),
    }
    from c2t_env import __version__

    header["c2t_version"] = __version__
    kwargs = {} if chunk_steps is None else {"chunk_steps": chunk_steps}
    if out.parent != Path():
        out.parent.mkdir(parents=True, exist_ok=True)
    writer = ReplayWriter(out, header, vehicle_table(engine), **kwargs)
    start = time.perf_counter()
    decisions = 0
    try:
        vec.reset()
        capture = StepCapture(engine, writer, ttc_threshold)
        stepped = _SteppedBatch(vec.batch, capture)
        vec.batch = stepped

        def on_step(step, _live) -> None:
            nonlocal decisions
            acting = np.flatnonzero(step.acting[0])
            if not len(acting):
                return
            records = vec.records()[0][acting]
            extra = annotate(acting, records, step.reward[0][acting]) if annotate else None
            for k, s in enumerate(acting.tolist()):
                entry = {"step": engine.steps, "signal": s, "record": _record_dict(records[k])}
                if extra is not None:
                    entry.update(extra[k])
                writer.add_record(entry)
            decisions += len(acting)

        try:
            if controller is not None:
                vec.run_controllers([controller], on_step)
            else:
                vec.run_episodes(act, on_step)
        finally:
            vec.batch = stepped._batch
        metrics = vec.episode_metrics(0)
        wall = time.perf_counter() - start
        summary = {
            "metrics": metrics,
            "wall_s": wall,
            "capture_s": capture.seconds,
            "events_found": capture.found,
            "events_counted": capture.counted,
        }
        writer.close(summary)
    except BaseException:
        writer.abort()
        raise
    return RecordResult(
        out, writer.steps_written, decisions, json_safe(metrics), wall, out.stat().st_size
    )
