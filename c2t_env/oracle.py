"""CityFlow as a reference: the same scenario, signal timing and controller on CityFlow's engine.

C2T's simulator follows CityFlow's vehicle semantics; this module is how that claim is checked.
:class:`CityFlowEngine` wraps a ``cityflow.Engine`` behind the part of :class:`~c2t_env.engine.
Engine`'s interface that controllers and :class:`~c2t_env.controllers.ControllerLoop` use, so the
very same controller code (the same MaxPressure rule, the same decision times) drives both
engines. A phase change runs the intersection's transition phase (the datasets' phase 0, right
turns only) for the yellow time, as LLMLight and Advanced-CoLight drive CityFlow.

CityFlow is not on PyPI. :func:`install_cityflow` builds it from a source folder (the project's
copy lives in ``../shared/oracles/cityflow``) into the running interpreter's environment, once.

CityFlow's engine destructor can deadlock (its worker threads may have left their loop before it
waits on them), so engines made here are never destroyed: they live until the process ends.

Example:
    >>> from c2t_env.controllers import ControllerLoop, make_controller
    >>> from c2t_env.engine import Engine, SignalTiming
    >>> ours = Engine(get_scenario("jinan_1"), timing=SignalTiming(30, 3, 0))
    >>> theirs = CityFlowEngine(ours)
    >>> for e in (ours, theirs):
    ...     ControllerLoop(e, make_controller("maxpressure")).advance(3600)
    >>> ours.average_travel_time(), theirs.average_travel_time()
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from c2t_env.engine import Engine
from c2t_env.errors import C2TError, ConfigError
from c2t_env.scenarios.registry import BUILTIN_SCENARIOS, write_scenario

#: Environment variable naming CityFlow's source folder for :func:`install_cityflow`.
SOURCE_ENV = "C2T_CITYFLOW_SRC"


class OracleUnavailableError(C2TError):
    """CityFlow cannot be imported (and was not, or could not be, built)."""


def default_source() -> Path:
    """CityFlow's source folder: ``$C2T_CITYFLOW_SRC``, else ``../shared/oracles/cityflow`` next
    to the repository this package was installed from."""
    env = os.environ.get(SOURCE_ENV)
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "oracles" / "cityflow"


def import_cityflow():
    """The ``cityflow`` module.

    Raises:
        OracleUnavailableError: If it is not installed, saying how to build it.
    """
    try:
        import cityflow
    except ImportError as exc:
        raise OracleUnavailableError(
            "CityFlow is not installed in this environment. Build it from its source with "
            "`python -c 'import c2t_env.oracle as o; o.install_cityflow()'` (source folder: "
            f"${SOURCE_ENV}, default {default_source()}; about a minute, needs a C++ compiler)"
        ) from exc
    return cityflow


def install_cityflow(source: str | os.PathLike | None = None, *, quiet: bool = True):
    """Import CityFlow, first building it from ``source`` into this environment if needed.

    The source folder is copied to a temporary folder (it may be read-only) and ``pip install``-ed
    with this interpreter, so an environment builds it once.

    Args:
        source: CityFlow's source folder (default :func:`default_source`).
        quiet: Pass ``--quiet`` to pip.

    Returns:
        The ``cityflow`` module.

    Raises:
        OracleUnavailableError: If the source folder is missing or the build fails (with pip's
            last lines of output).
    """
    try:
        return import_cityflow()
    except OracleUnavailableError:
        pass
    src = Path(source) if source is not None else default_source()
    if not (src / "setup.py").is_file():
        raise OracleUnavailableError(
            f"CityFlow's source folder {src} does not exist or has no setup.py; set "
            f"${SOURCE_ENV} to a CityFlow checkout"
        )
    with tempfile.TemporaryDirectory(prefix="c2t-cityflow-") as tmp:
        copy = Path(tmp) / "cityflow"
        shutil.copytree(src, copy)
        cmd = [sys.executable, "-m", "pip", "install", *(["--quiet"] if quiet else []), str(copy)]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).splitlines()[-20:])
        raise OracleUnavailableError(f"building CityFlow from {src} failed:\n{tail}")
    import importlib

    importlib.invalidate_caches()
    return import_cityflow()


def scenario_files(engine: Engine, out_dir: str | os.PathLike) -> tuple[Path, Path]:
    """Roadnet and flow JSON files of ``engine``'s scenario (a built-in one is written out)."""
    sc = engine.scenario
    if sc.roadnet_file and sc.flow_file:
        return Path(sc.roadnet_file).resolve(), Path(sc.flow_file).resolve()
    if sc.name in BUILTIN_SCENARIOS:
        roadnet, flow = write_scenario(sc.name, out_dir)
        return roadnet.resolve(), flow.resolve()
    raise ConfigError(
        f"scenario {sc.name!r} has no files on disk; CityFlow reads only roadnet and flow files"
    )


def _transition_phase(engine: Engine, signal: int) -> int:
    """The file phase index CityFlow runs during a change: the intersection's first transition
    phase (the datasets' phase 0, right turns only; see :func:`c2t_env.engine.classify_phases`)."""
    transitions = engine.signal_transition_phases[signal]
    if not transitions:
        raise ConfigError(
            f"intersection {engine.signal_ids[signal]} has no transition phase (all-red or right "
            "turns only) for CityFlow to run as the yellow; use yellow=0"
        )
    return transitions[0]


class CityFlowEngine:
    """CityFlow on ``engine``'s scenario, behind the interface controllers use.

    Args:
        engine: A C2T engine whose scenario, signal timing and phase set to mirror.
        lane_change: CityFlow's ``laneChange``.
        seed: CityFlow's ``seed`` (its random first-lane choice and lane-change priorities).
        thread_num: CityFlow's worker threads (1 is fastest on 2 cores).

    Raises:
        OracleUnavailableError: If CityFlow is not installed.
        ConfigError: If the timing has an all-red (CityFlow has no all-red state) or a signal
            has no transition phase to play the yellow.
    """

    def __init__(
        self, engine: Engine, *, lane_change: bool = False, seed: int = 0, thread_num: int = 1
    ) -> None:
        cityflow = import_cityflow()
        if engine.timing.all_red != 0:
            raise ConfigError(
                "CityFlow has no all-red state: mirror an engine whose timing has all_red=0"
            )
        self.network = engine.network
        self.scenario = engine.scenario
        self.timing = engine.timing
        self.dt = engine.dt
        self.signal_intersections = engine.signal_intersections
        self.signal_ids = engine.signal_ids
        self.signal_green_offsets = engine.signal_green_offsets
        self.signal_green_phases = engine.signal_green_phases
        self.n_green_phases = engine.n_green_phases
        self.lane_change = bool(lane_change)
        self.seed = int(seed)
        net = self.network
        # file (local) phase index of every green phase, per signal
        self._file_phase = [
            (engine.signal_green_phases[lo:hi] - net.intersection_phase_offsets[inter]).tolist()
            for lo, hi, inter in zip(
                engine.signal_green_offsets[:-1],
                engine.signal_green_offsets[1:],
                engine.signal_intersections,
                strict=True,
            )
        ]
        self._yellow_steps = round(self.timing.yellow / self.dt)
        self._yellow_phase = [
            _transition_phase(engine, s) if self._yellow_steps else -1
            for s in range(self.n_signals)
        ]
        self._emit_steps = np.asarray(engine.static.veh_emit_step)
        self._lane_ids = [net.lane_id(lane) for lane in range(net.n_lanes)]
        work = tempfile.mkdtemp(prefix="c2t-oracle-")
        roadnet, flow = scenario_files(engine, work)
        config = {
            "interval": self.dt,
            "seed": self.seed,
            "dir": "",
            "roadnetFile": str(roadnet),
            "flowFile": str(flow),
            "rlTrafficLight": True,
            "laneChange": self.lane_change,
            "saveReplay": False,
        }
        config_path = Path(work) / "config.json"
        config_path.write_text(json.dumps(config))
        self._eng = cityflow.Engine(str(config_path), thread_num=int(thread_num))
        shutil.rmtree(work, ignore_errors=True)  # read once: reset() does not read them again
        # never destroyed: CityFlow's destructor may deadlock (see the module docstring)
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(self._eng))
        self.reset()

    # ------------------------------------------------------------------ episode control
    def reset(self) -> None:
        """Start over at time 0 with CityFlow's random generator reseeded."""
        self._eng.reset(True)
        n = self.n_signals
        self._steps = 0
        self._phase = np.zeros(n, dtype=np.int64)
        self._target = np.zeros(n, dtype=np.int64)
        self._timer = np.zeros(n, dtype=np.int64)
        self.decisions = np.zeros(n, dtype=np.int64)
        self.switches = np.zeros(n, dtype=np.int64)
        for s in range(n):  # as C2T: every signal starts in its first green phase
            self._eng.set_tl_phase(self.signal_ids[s], self._file_phase[s][0])

    @property
    def n_signals(self) -> int:
        """Number of signalised intersections."""
        return len(self.signal_intersections)

    @property
    def steps(self) -> int:
        """Steps simulated since the last reset."""
        return self._steps

    @property
    def time(self) -> float:
        """Simulated seconds since the last reset."""
        return self._steps * self.dt

    def set_phases(self, phases: np.ndarray | list[int]) -> np.ndarray:
        """Request a green phase per signal (-1: none), as :meth:`Engine.set_phases` does: a
        change runs the transition phase for the yellow time, at time 0 it is immediate."""
        req = np.asarray(phases, dtype=np.int64)
        if req.shape != (self.n_signals,):
            raise ConfigError(f"set_phases needs {self.n_signals} phase indices, got {req.shape}")
        switched = np.zeros(self.n_signals, dtype=bool)
        for s in np.flatnonzero(req >= 0).tolist():
            k = int(req[s])
            self.decisions[s] += 1
            if self._timer[s] > 0:  # during a change: redirect it
                if k != self._target[s]:
                    self._target[s] = k
                    switched[s] = True
                continue
            if k == self._phase[s]:
                continue
            switched[s] = True
            self._target[s] = k
            if self._steps == 0 or self._yellow_steps == 0:
                self._phase[s] = k
                self._eng.set_tl_phase(self.signal_ids[s], self._file_phase[s][k])
            else:
                self._timer[s] = self._yellow_steps
                self._eng.set_tl_phase(self.signal_ids[s], self._yellow_phase[s])
        self.switches += switched
        return switched

    def run_steps(self, n_steps: int) -> None:
        """Advance CityFlow by ``n_steps`` steps, ending yellows when due."""
        eng = self._eng
        for _ in range(int(n_steps)):
            eng.next_step()
            self._steps += 1
            changing = np.flatnonzero(self._timer > 0)
            for s in changing.tolist():
                self._timer[s] -= 1
                if self._timer[s] == 0:
                    self._phase[s] = self._target[s]
                    eng.set_tl_phase(self.signal_ids[s], self._file_phase[s][self._target[s]])

    def step(self, seconds: float) -> None:
        """Advance by ``seconds`` (a whole number of steps)."""
        self.run_steps(round(seconds / self.dt))

    @property
    def target_phases(self) -> np.ndarray:
        """Phase each signal is changing to (its current phase when settled)."""
        return self._target.copy()

    @property
    def current_phases(self) -> np.ndarray:
        """Each signal's current green phase index."""
        return self._phase.copy()

    # ------------------------------------------------------------------ read-outs
    def _per_lane(self, counts: dict[str, int]) -> np.ndarray:
        return np.fromiter((counts[i] for i in self._lane_ids), dtype=np.int32)

    def lane_vehicle_counts(self) -> np.ndarray:
        """Vehicles on each lane (shadows of lane-changing vehicles included, as CityFlow counts
        them), ``int32[n_lanes]`` in C2T's lane order."""
        return self._per_lane(self._eng.get_lane_vehicle_count())

    def lane_waiting_counts(self) -> np.ndarray:
        """Vehicles slower than 0.1 m/s on each lane, ``int32[n_lanes]``."""
        return self._per_lane(self._eng.get_lane_waiting_vehicle_count())

    def counts(self) -> dict[str, int]:
        """Vehicles emitted, waiting to enter, running and finished so far."""
        emitted = int(np.searchsorted(self._emit_steps, self._steps, side="left"))
        in_network = len(self._eng.get_vehicles(include_waiting=True))
        running = len(self._eng.get_vehicles(include_waiting=False))
        return {
            "emitted": emitted,
            "waiting": in_network - running,
            "running": running,
            "finished": emitted - in_network,
        }

    def average_travel_time(self) -> float:
        """CityFlow's own ``get_average_travel_time``."""
        return float(self._eng.get_average_travel_time())

    @property
    def cityflow(self):
        """The wrapped ``cityflow.Engine``."""
        return self._eng


@dataclass(frozen=True)
class RunResult:
    """One engine's run in :func:`compare`.

    Attributes:
        att: Average travel time (s), the engine's own definition (CityFlow's).
        counts: Vehicles emitted, waiting, running and finished at the end.
        lane_counts: Vehicles per lane at each snapshot time, ``{time: int32[n_lanes]}``.
        wall_s: Wall-clock seconds of the run (controller included).
        cpu_s: CPU seconds of this process during the run.
    """

    att: float
    counts: dict[str, int]
    lane_counts: dict[float, np.ndarray]
    wall_s: float
    cpu_s: float


@dataclass(frozen=True)
class Comparison:
    """C2T against CityFlow on one scenario and controller (:func:`compare`)."""

    scenario: str
    controller: str
    lane_change: bool
    ours: RunResult
    cityflow: RunResult

    @property
    def att_diff(self) -> float:
        """Relative ATT difference, ours / CityFlow's - 1."""
        return self.ours.att / self.cityflow.att - 1.0

    @property
    def finished_diff(self) -> float:
        """Relative difference of finished vehicles, ours / CityFlow's - 1."""
        return self.ours.counts["finished"] / max(self.cityflow.counts["finished"], 1) - 1.0

    def lane_count_diff(self, time: float) -> int:
        """Sum over lanes of the absolute difference in vehicles at snapshot ``time``."""
        return int(np.abs(self.ours.lane_counts[time] - self.cityflow.lane_counts[time]).sum())


def _run(engine, controller_name: str, seconds: float, times: tuple[float, ...]) -> RunResult:
    from c2t_env.controllers import ControllerLoop, make_controller

    loop = ControllerLoop(engine, make_controller(controller_name))
    lanes: dict[float, np.ndarray] = {}
    wall, cpu = time.perf_counter(), time.process_time()
    for t in sorted({*times, seconds}):
        loop.advance(t - engine.time)
        lanes[t] = engine.lane_vehicle_counts().copy()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return RunResult(engine.average_travel_time(), engine.counts(), lanes, wall, cpu)


def _compare_engines(
    scenario: str, seconds: float, green: float, yellow: float, lane_change: bool, seed: int
) -> Engine:
    from c2t_env.engine import SignalTiming
    from c2t_env.scenarios import get_scenario

    return Engine(
        get_scenario(scenario),
        timing=SignalTiming(green, yellow, 0.0),
        seed=seed,
        horizon=seconds,
        lane_change=lane_change,
    )


def _cityflow_in_child() -> None:
    """Child side of :func:`compare`'s ``fresh_process``: arguments as JSON on stdin, the
    CityFlow run's :class:`RunResult` as JSON on stdout."""
    a = json.loads(sys.stdin.read())
    ours = _compare_engines(
        a["scenario"], a["seconds"], a["green"], a["yellow"], a["lane_change"], a["seed"]
    )
    theirs = CityFlowEngine(ours, lane_change=a["lane_change"], seed=a["seed"])
    r = _run(theirs, a["controller"], a["seconds"], tuple(a["snapshot_times"]))
    lanes = [[t, v.tolist()] for t, v in r.lane_counts.items()]
    out = {"att": r.att, "counts": r.counts, "lanes": lanes, "wall_s": r.wall_s, "cpu_s": r.cpu_s}
    sys.stdout.write(json.dumps(out))


def _cityflow_fresh_process(args: dict) -> RunResult:
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    code = "from c2t_env.oracle import _cityflow_in_child; _cityflow_in_child()"
    done = subprocess.run(
        [sys.executable, "-c", code],
        input=json.dumps(args),
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if done.returncode != 0:
        tail = "\n".join(done.stderr.splitlines()[-20:])
        raise C2TError(f"CityFlow's run in a fresh process failed:\n{tail}")
    r = json.loads(done.stdout)
    lanes = {float(t): np.asarray(v, dtype=np.int32) for t, v in r["lanes"]}
    return RunResult(r["att"], r["counts"], lanes, r["wall_s"], r["cpu_s"])


def compare(
    scenario: str,
    controller: str,
    *,
    seconds: float = 3600.0,
    green: float = 30.0,
    yellow: float = 3.0,
    lane_change: bool = False,
    seed: int = 0,
    snapshot_times: tuple[float, ...] = (300.0, 1800.0),
    fresh_process: bool = False,
) -> Comparison:
    """Run ``controller`` on ``scenario`` in C2T and in CityFlow and collect both results.

    The protocol of ``REFERENCE.md`` section 3: ``green`` s per decision, a ``yellow`` s change
    through the transition phase (phase 0), no all-red, dt 1 s. With ``lane_change`` both engines
    change lanes (CityFlow's ``laneChange``).

    With ``fresh_process`` CityFlow runs in a new interpreter (hash seed 0) rather than in this
    one. CityFlow breaks ties between a step's lane changes by its vehicles' memory addresses
    (an unstable sort over a pointer-ordered set), so under lane changing its run depends on the
    heap it allocates from: in a long-lived process (a test session) on whatever ran before. A
    fresh process does not make it deterministic (address-space randomisation remains; measured:
    its ATT varies in the fifth digit) but draws from the heap a standalone run has.

    Raises:
        OracleUnavailableError: If CityFlow is not installed.
        C2TError: If the fresh process fails (with its last lines of error output).
    """
    ours = _compare_engines(scenario, seconds, green, yellow, lane_change, seed)
    if fresh_process:
        theirs = _cityflow_fresh_process(
            {
                "scenario": scenario,
                "controller": controller,
                "seconds": seconds,
                "green": green,
                "yellow": yellow,
                "lane_change": lane_change,
                "seed": seed,
                "snapshot_times": list(snapshot_times),
            }
        )
    else:
        theirs = _run(
            CityFlowEngine(ours, lane_change=lane_change, seed=seed),
            controller,
            seconds,
            snapshot_times,
        )
    return Comparison(
        scenario, controller, lane_change, _run(ours, controller, seconds, snapshot_times), theirs
    )


#: LLMLight Table 2 (arXiv 2312.16044 v5), ATT s / AQL veh / AWT s (``REFERENCE.md`` section 4).
LLMLIGHT_TABLE2: dict[tuple[str, str], tuple[float, float, float]] = {
    ("jinan_1", "fixedtime"): (481.79, 491.03, 70.99),
    ("jinan_2", "fixedtime"): (441.19, 294.14, 66.72),
    ("hangzhou_1", "fixedtime"): (616.02, 301.33, 73.99),
    ("hangzhou_2", "fixedtime"): (486.72, 425.15, 72.80),
    ("jinan_1", "maxpressure"): (281.58, 170.71, 44.53),
    ("jinan_2", "maxpressure"): (273.20, 106.58, 38.25),
    ("hangzhou_1", "maxpressure"): (325.33, 68.99, 49.60),
    ("hangzhou_2", "maxpressure"): (347.74, 215.53, 70.58),
    # the RL baselines (trained by LLMTSCS, 100 rounds; benchmarks/baselines_llmlight.py)
    ("jinan_1", "mplight"): (307.82, 215.93, 97.88),
    ("jinan_2", "mplight"): (304.51, 142.25, 90.91),
    ("hangzhou_1", "mplight"): (345.60, 84.70, 81.97),
    ("hangzhou_2", "mplight"): (358.56, 237.17, 100.16),
    ("jinan_1", "colight"): (279.60, 168.53, 58.87),
    ("jinan_2", "colight"): (274.77, 108.28, 54.14),
    ("hangzhou_1", "colight"): (322.85, 66.94, 61.82),
    ("hangzhou_2", "colight"): (342.90, 212.09, 99.74),
    ("jinan_1", "advanced_colight"): (274.67, 160.85, 49.30),
    ("jinan_2", "advanced_colight"): (268.25, 102.12, 41.11),
    ("hangzhou_1", "advanced_colight"): (304.47, 52.94, 41.75),
    ("hangzhou_2", "advanced_colight"): (329.16, 186.34, 76.59),
}


def llmlight_cityflow(
    scenario: str,
    controller: str,
    *,
    seed: int = 0,
    lane_change: bool = True,
    seconds: float = 3600.0,
) -> dict[str, float]:
    """LLMLight's evaluation replayed on CityFlow: its env loop, agents and metric code.

    A plain transcription of what usail-hkust/LLMTSCS does (``utils/cityflow_env.py``:
    ``CityFlowEnv.step``, ``_inner_step``, ``Intersection.set_signal`` and
    ``update_current_measurements``; ``models/fixedtime_agent.py``, ``models/maxpressure_agent.py``;
    the metrics of ``utils/oneline.py``), driving a ``cityflow.Engine`` from Python, for the
    datasets' layout (phase 0 the yellow, phases 1-4 the greens). It is the reference that
    :mod:`c2t_env.protocols`' ``llmlight`` protocol is tested against.

    Args:
        scenario: A dataset (or built-in) name.
        controller: ``fixedtime`` or ``maxpressure``.
        seed: CityFlow's seed (LLMLight draws one in 0..99 per run).
        lane_change: CityFlow's ``laneChange`` (LLMLight: on).
        seconds: Simulated seconds, a multiple of 30.

    Returns:
        ``{"llm_att", "aql", "awt"}``.

    Raises:
        OracleUnavailableError: If CityFlow is not installed.
        ConfigError: For another controller or a layout without phases 0-4.
    """
    from c2t_env.layout import SignalLayout
    from c2t_env.scenarios import get_scenario

    cityflow = import_cityflow()
    if controller not in ("fixedtime", "maxpressure"):
        raise ConfigError(f"llmlight_cityflow replays fixedtime or maxpressure, not {controller!r}")
    ours = Engine(get_scenario(scenario), phase_set="4", horizon=seconds)
    net = ours.network
    layout = SignalLayout.build(net, ours.signal_intersections)
    lane_ids = [net.lane_id(lane) for lane in range(net.n_lanes)]
    signals = list(ours.signal_ids)
    n = len(signals)
    entering = []
    moves = []  # per signal, per phase 1-4: its movements beside phase 0's (the right turns)
    for s in range(n):
        lo = layout.approach_lane_offsets[4 * s]
        hi = layout.approach_lane_offsets[4 * s + 4]
        entering.append([lane_ids[x] for x in layout.approach_lanes[lo:hi]])
        first = net.intersection_phase_offsets[ours.signal_intersections[s]]

        def links(p, first=first):
            a, b = net.phase_roadlink_offsets[first + p], net.phase_roadlink_offsets[first + p + 1]
            return set(net.phase_roadlinks[a:b].tolist())

        moves.append([sorted(links(p) - links(0)) for p in (1, 2, 3, 4)])
    lanes_in = {
        rl: [lane_ids[x] for x in layout.roadlink_in_lanes[a:b]]
        for rl, (a, b) in enumerate(
            zip(layout.roadlink_in_offsets[:-1], layout.roadlink_in_offsets[1:], strict=True)
        )
    }
    lanes_out = {
        rl: [lane_ids[x] for x in layout.roadlink_out_lanes[a:b]]
        for rl, (a, b) in enumerate(
            zip(layout.roadlink_out_offsets[:-1], layout.roadlink_out_offsets[1:], strict=True)
        )
    }
    work = tempfile.mkdtemp(prefix="c2t-llmlight-")
    roadnet, flow = scenario_files(ours, work)
    config = {
        "interval": 1.0,
        "seed": int(seed),
        "laneChange": bool(lane_change),
        "dir": "",
        "roadnetFile": str(roadnet),
        "flowFile": str(flow),
        "rlTrafficLight": True,
        "saveReplay": False,
    }
    Path(work, "config.json").write_text(json.dumps(config))
    eng = cityflow.Engine(str(Path(work, "config.json")), thread_num=1)
    shutil.rmtree(work, ignore_errors=True)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(eng))

    phase = [1] * n  # Intersection.current_phase_index (-1 during the yellow)
    previous = [1] * n
    duration = [-1] * n
    in_yellow = [False] * n
    next_phase = [1] * n
    for sig in signals:
        eng.set_tl_phase(sig, 1)
    arrive_leave: list[dict[str, list[float]]] = [{} for _ in range(n)]
    present: list[set[str]] = [set() for _ in range(n)]
    waiting: dict[str, list] = {}

    def measure() -> None:  # Intersection.update_current_measurements
        lane_vehicles = eng.get_lane_vehicles()
        now = eng.get_current_time()
        for s in range(n):
            duration[s] = duration[s] + 1 if phase[s] == previous[s] else 1
            now_in = {v for lane in entering[s] for v in lane_vehicles[lane]}
            arrived = now_in - present[s]
            left = arrived if not present[s] else present[s] - now_in
            for v in arrived:
                arrive_leave[s].setdefault(v, [now, math.nan])
            for v in left:
                arrive_leave[s][v][1] = now
            present[s] = now_in

    measure()
    action = [0] * n
    queues, waits = [], []
    for _ in range(round(seconds / 30)):
        counts = eng.get_lane_waiting_vehicle_count()
        for s in range(n):
            if phase[s] == -1:
                continue  # an agent in the yellow repeats its action
            if controller == "fixedtime":
                current = phase[s] - 1
                action[s] = (current + 1) % 4 if duration[s] >= 30 else current
            else:
                pressure = [
                    sum(
                        sum(counts[x] for x in lanes_in[rl])
                        - len(lanes_in[rl]) * sum(counts[x] for x in lanes_out[rl])
                        for rl in phase_moves
                    )
                    for phase_moves in moves[s]
                ]
                action[s] = int(np.argmax(pressure))
        for _ in range(30):
            previous[:] = phase
            for s in range(n):
                if in_yellow[s]:
                    if duration[s] >= 5:
                        phase[s] = next_phase[s]
                        eng.set_tl_phase(signals[s], phase[s])
                        in_yellow[s] = False
                else:
                    next_phase[s] = action[s] + 1
                    if phase[s] != next_phase[s]:
                        eng.set_tl_phase(signals[s], 0)
                        phase[s] = -1
                        in_yellow[s] = True
            eng.next_step()
            speeds = eng.get_vehicle_speed()
            on_lane = {v: lane for lane, vs in eng.get_lane_vehicles().items() for v in vs}
            for v in eng.get_vehicles(include_waiting=False):
                where = on_lane.get(v, "lane link")  # a waiting vehicle cannot skip a drivable
                if speeds[v] < 0.1:
                    if v not in waiting or waiting[v][1] != where:
                        waiting[v] = [1.0, where]
                    else:
                        waiting[v][0] += 1.0
                else:
                    waiting.pop(v, None)
            measure()
        counts = eng.get_lane_waiting_vehicle_count()
        queues.append(sum(counts[x] for lanes in entering for x in lanes))
        waits.append(float(np.mean([w[0] for w in waiting.values()])) if waiting else 0.0)
    travel: dict[str, float] = {}
    for visits in arrive_leave:
        for v, (enter, leave) in visits.items():
            if "shadow" in v:
                continue
            travel[v] = travel.get(v, 0.0) + (seconds if math.isnan(leave) else leave) - enter
    return {
        "llm_att": float(np.mean(list(travel.values()))) if travel else 0.0,
        "aql": float(np.mean(queues)),
        "awt": float(np.mean(waits)),
    }
