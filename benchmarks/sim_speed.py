"""Simulation speed of C2T's engine against CityFlow's, measured in the same process.

For each scenario: load it, build the Engine, time the first 1-step run of this process
(``compile_s``: numba compiles the kernels, or loads them from its disk cache, on that call), then
run 3600 simulated seconds of FixedTime and of MaxPressure ``--repeats`` times, each on a fresh
``engine.reset()``, and report the best and median wall and CPU time, vehicle-steps per second (a
vehicle-step is one running vehicle advanced by one simulated step), ATT and finished counts.

CityFlow (the oracle build, ``c2t_env.oracle``; skipped with a note where it is not installed)
runs the same scenario under the same controller code, its runs interleaved with C2T's (C2T,
CityFlow, C2T, ...) so that a busy machine slows both alike. Its engine is stepped by the same
decision loop (``ControllerLoop`` over ``CityFlowEngine``: one ``next_step`` per second, the
phase requests, and for MaxPressure its lane counts), which is how a user drives it from Python.
The speed-up is CityFlow's time over C2T's, best against best and median against median, for
wall time and for CPU time (CPU time of this process, CityFlow's worker thread included).

The signal timing is CityFlow's benchmark protocol of REFERENCE.md section 3 (30 s green, 3 s
yellow through phase 0, no all-red) unless ``--timing paper`` asks for the paper's 30/3/2 (then
CityFlow, which has no all-red, is not run).

A cold compile (an empty numba cache, in a subprocess) and a warm start (the project's disk cache,
in a subprocess) are measured once, on grid_3x4, unless ``--quick``.

Writes ``benchmarks/results/sim_speed.json`` and appends a dated block to
``benchmarks/RESULTS.md`` (not with ``--quick`` or ``--no-save``).

Usage:
    python benchmarks/sim_speed.py                      # the full run (about 4 minutes here)
    python benchmarks/sim_speed.py --quick              # 2 repeats, grid_3x4 and jinan_1, no save
    python benchmarks/sim_speed.py --scenarios jinan_1,hangzhou_1 --repeats 8
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS_JSON = REPO / "benchmarks" / "results" / "sim_speed.json"
RESULTS_MD = REPO / "benchmarks" / "RESULTS.md"

DEFAULT_SCENARIOS = ("grid_3x4", "jinan_1", "hangzhou_2", "newyork_16x3", "grid_28x7")
CONTROLLERS = ("fixedtime", "maxpressure")
SIM_SECONDS = 3600.0

# Run in a fresh interpreter: the time to compile (or load from the disk cache) every kernel a
# controller run with metrics needs, on grid_3x4.
_COMPILE_PROBE = """
import json, time
t0 = time.perf_counter()
from c2t_env.controllers import make_controller, run_controller
from c2t_env.engine import Engine
from c2t_env.metrics import EpisodeRecorder, network_metrics
from c2t_env.scenarios import get_scenario
t1 = time.perf_counter()
scenario = get_scenario("grid_3x4")
t2 = time.perf_counter()
engine = Engine(scenario)
engine.run_steps(1)
engine.reset()
recorder = EpisodeRecorder(engine)
run_controller(engine, make_controller("maxpressure"), 60, on_decision=recorder.sample)
network_metrics(engine, recorder)
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "kernels_s": t3 - t2}))
"""


def _git(*args: str) -> str:
    try:
        done = subprocess.run(
            ["git", *args], cwd=REPO, capture_output=True, text=True, timeout=30, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    return done.stdout.strip()


def machine_info() -> dict[str, object]:
    """The machine, the software versions and the code version measured."""
    import numba
    import numpy

    cpu_model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    # tracked files only: an untracked new module does not change what is measured
    dirty = _git("status", "--porcelain", "--untracked-files=no", "--", "c2t_env")
    return {
        "processor": platform.processor(),
        "machine": platform.machine(),
        "cpu_model": cpu_model,
        "cpu_count": os.cpu_count(),
        "system": platform.system(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "numba": numba.__version__,
        "git_commit": _git("rev-parse", "--short", "HEAD") or "unknown",
        "c2t_env_modified": bool(dirty),  # uncommitted changes to the measured code
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        # other work on the machine slows every figure; this says how busy it was at the end
        "load_average_1_5_15_min": [round(x, 2) for x in os.getloadavg()],
    }


def compile_probe(cold: bool) -> dict[str, float] | None:
    """Kernel compile (``cold``: an empty numba cache) or cache-load time in a fresh process."""
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="c2t-numba-cache-") as cache:
        if cold:
            env["NUMBA_CACHE_DIR"] = cache
        try:
            done = subprocess.run(
                [sys.executable, "-c", _COMPILE_PROBE],
                cwd=REPO,
                env=env,
                capture_output=True,
                text=True,
                timeout=600,
                check=True,
            )
        except (OSError, subprocess.SubprocessError) as exc:
            print(f"compile probe failed: {exc}", file=sys.stderr)
            return None
    return json.loads(done.stdout.strip().splitlines()[-1])


def _timed(engine, controller_name: str, seconds: float) -> tuple[float, float]:
    """Wall and CPU seconds of one controller run from a fresh reset."""
    from c2t_env.controllers import ControllerLoop, make_controller

    engine.reset()
    loop = ControllerLoop(engine, make_controller(controller_name))
    start, cpu_start = time.perf_counter(), time.process_time()
    loop.advance(seconds)
    return time.perf_counter() - start, time.process_time() - cpu_start


def _summary(walls: list[float], cpus: list[float]) -> dict[str, object]:
    return {
        "wall_s": walls,
        "wall_min_s": min(walls),
        "wall_median_s": statistics.median(walls),
        # CPU time of this process: what the wall time would be on an idle machine, nearly
        # (other work on a 2-core machine stretches wall time, not CPU time)
        "cpu_s": cpus,
        "cpu_min_s": min(cpus),
        "cpu_median_s": statistics.median(cpus),
    }


def bench_scenario(
    name: str, repeats: int, seconds: float, timing, with_cityflow: bool
) -> dict[str, object]:
    """Load, build, compile and time ``name`` with each controller, and CityFlow beside it."""
    from c2t_env.engine import Engine
    from c2t_env.metrics import network_metrics
    from c2t_env.oracle import CityFlowEngine
    from c2t_env.scenarios import get_scenario

    start = time.perf_counter()
    scenario = get_scenario(name)
    load_s = time.perf_counter() - start
    start = time.perf_counter()
    engine = Engine(scenario, timing=timing, seed=0)
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    engine.run_steps(1)
    compile_s = time.perf_counter() - start
    cityflow = CityFlowEngine(engine) if with_cityflow else None

    out: dict[str, object] = {
        "signals": engine.n_signals,
        "lanes": int(engine.network.n_lanes),
        "vehicles": int(scenario.flows.n_flows),
        "load_s": load_s,
        "build_s": build_s,
        "compile_s": compile_s,
        "controllers": {},
    }
    for controller_name in CONTROLLERS:
        ours: tuple[list[float], list[float]] = ([], [])
        theirs: tuple[list[float], list[float]] = ([], [])
        outcomes: list[tuple] = []
        for _ in range(repeats):
            for times, eng in ((ours, engine), (theirs, cityflow)):
                if eng is None:
                    continue
                wall, cpu = _timed(eng, controller_name, seconds)
                times[0].append(wall)
                times[1].append(cpu)
            metrics = network_metrics(engine)
            outcomes.append(
                (
                    float(metrics["att"]),
                    int(metrics["finished"]),
                    int(metrics["emitted"]) - int(metrics["waiting"]),
                    int(metrics["emitted"]),
                    int(metrics["vehicle_steps"]),
                )
            )
        att, finished, entered, emitted, vehicle_steps = outcomes[0]
        figures: dict[str, object] = {
            **_summary(*ours),
            "vehicle_steps": vehicle_steps,
            "att": att,
            "finished": finished,
            "entered": entered,
            "emitted": emitted,
            "deterministic": all(o == outcomes[0] for o in outcomes),
        }
        figures["vehicle_steps_per_s_best"] = vehicle_steps / figures["wall_min_s"]
        figures["vehicle_steps_per_s_median"] = vehicle_steps / figures["wall_median_s"]
        if cityflow is not None:
            counts = cityflow.counts()
            reference = {
                **_summary(*theirs),
                "att": cityflow.average_travel_time(),
                "finished": counts["finished"],
                "entered": counts["emitted"] - counts["waiting"],
            }
            figures["cityflow"] = reference
            for kind in ("wall_min_s", "wall_median_s", "cpu_min_s", "cpu_median_s"):
                figures[f"speedup_{kind[:-2]}"] = reference[kind] / figures[kind]
        out["controllers"][controller_name] = figures
    return out


def _speedup_text(figures: dict) -> str:
    if "cityflow" not in figures:
        return "-"
    return (
        f"{figures['speedup_wall_min']:.1f}× / {figures['speedup_wall_median']:.1f}×; "
        f"CPU {figures['speedup_cpu_min']:.1f}× / {figures['speedup_cpu_median']:.1f}×"
    )


def _cityflow_text(figures: dict) -> str:
    cf = figures.get("cityflow")
    if not cf:
        return "-", "-", "-"
    return (
        f"{cf['wall_min_s']:.2f} / {cf['wall_median_s']:.2f}",
        f"{cf['cpu_min_s']:.2f} / {cf['cpu_median_s']:.2f}",
        f"{cf['att']:.1f}",
    )


_COLUMNS = (
    "scenario",
    "signals",
    "controller",
    "build s",
    "compile s",
    "wall s",
    "CPU s",
    "M veh-steps/s",
    "ATT s",
    "finished / entered",
    "CityFlow wall s",
    "CityFlow CPU s",
    "CityFlow ATT s",
    "speed-up (wall; CPU)",
)


def _rows(results: dict[str, dict]) -> list[list[str]]:
    rows = []
    for name, res in results.items():
        for i, (controller_name, f) in enumerate(res["controllers"].items()):
            rows.append(
                [
                    name if i == 0 else "",
                    str(res["signals"]) if i == 0 else "",
                    controller_name,
                    f"{res['build_s']:.2f}" if i == 0 else "",
                    f"{res['compile_s']:.2f}" if i == 0 else "",
                    f"{f['wall_min_s']:.3f} / {f['wall_median_s']:.3f}",
                    f"{f['cpu_min_s']:.3f} / {f['cpu_median_s']:.3f}",
                    f"{f['vehicle_steps_per_s_best'] / 1e6:.1f} / "
                    f"{f['vehicle_steps_per_s_median'] / 1e6:.1f}",
                    f"{f['att']:.1f}",
                    f"{f['finished']} / {f['entered']}",
                    *_cityflow_text(f),
                    _speedup_text(f),
                ]
            )
    return rows


def print_table(results: dict[str, dict], repeats: int) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{SIM_SECONDS:g} simulated s, best / median of {repeats}, interleaved")
    for k, column in enumerate(_COLUMNS):
        table.add_column(column, justify="left" if k < 3 else "right", no_wrap=True)
    for row in _rows(results):
        if row[0] and table.rows:
            table.add_section()
        table.add_row(*row)
    # a wide console when piped (into a log file), where rich would otherwise use 80 columns
    Console(width=None if sys.stdout.isatty() else 250).print(table)


def results_block(doc: dict) -> str:
    """A dated Markdown block of one run for RESULTS.md."""
    m = doc["machine"]
    probe = doc.get("compile_probe") or {}
    lines = [
        f"## sim_speed {m['date']} · commit {m['git_commit']}"
        + (" (c2t_env modified)" if m["c2t_env_modified"] else ""),
        "",
        f"{m['cpu_model'] or m['processor'] or m['machine']} ({m['machine']}), {m['cpu_count']} "
        f"CPUs, Python {m['python']}, numpy {m['numpy']}, numba {m['numba']}. "
        f"{doc['seconds']:g} simulated s, dt 1 s, timing {doc['timing']}, best / median of "
        f"{doc['repeats']} runs, C2T's and CityFlow's interleaved in one process (wall s and CPU s "
        f"of this process; M veh-steps/s from wall s). Load average (1/5/15 min) at the start "
        f"{', '.join(str(x) for x in doc['load_average_at_start'])}, at the end "
        f"{', '.join(str(x) for x in m['load_average_1_5_15_min'])}. {doc['cityflow_note']}",
        "",
    ]
    if probe:
        parts = []
        if "cold" in probe:
            parts.append(f"cold compile (empty numba cache) {probe['cold']['kernels_s']:.1f} s")
        if "warm" in probe:
            parts.append(f"a fresh process with the disk cache {probe['warm']['kernels_s']:.1f} s")
        lines += ["Kernels on grid_3x4: " + ", ".join(parts) + ".", ""]
    lines += [
        "| " + " | ".join(c for c in _COLUMNS if c != "signals") + " |",
        "|" + "---|" * (len(_COLUMNS) - 1),
    ]
    for row in _rows(doc["scenarios"]):
        del row[1]
        lines.append("| " + " | ".join(row) + " |")
    for name, why in doc["skipped"].items():
        lines.append(f"| {name} | skipped: {why} |" + " |" * (len(_COLUMNS) - 3))
    return "\n".join(lines) + "\n"


_RESULTS_HEADER = """# Benchmark results

Appended by the scripts in this folder, newest last. Each block names the machine and the commit
it measured; compare figures only within a block (same machine, same code).

"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Time C2T's engine on 3600 simulated seconds of FixedTime and MaxPressure, "
        "and CityFlow's on the same runs in the same process (interleaved).",
        epilog="examples:\n  python benchmarks/sim_speed.py\n"
        "  python benchmarks/sim_speed.py --quick\n"
        "  python benchmarks/sim_speed.py --scenarios jinan_1,hangzhou_1 --repeats 8\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--scenarios",
        default=",".join(DEFAULT_SCENARIOS),
        help="comma-separated scenario names (default: %(default)s)",
    )
    parser.add_argument(
        "--repeats", type=int, default=5, help="timed runs per scenario and controller (default 5)"
    )
    parser.add_argument(
        "--timing",
        choices=("cityflow", "paper"),
        default="cityflow",
        help="cityflow = 30 s green, 3 s yellow, no all-red (REFERENCE.md section 3); "
        "paper = 30/3/2 (default: %(default)s)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="2 repeats of grid_3x4 and jinan_1, no compile probes, nothing saved",
    )
    parser.add_argument("--no-save", action="store_true", help="do not write the results files")
    parser.add_argument(
        "--no-cityflow", action="store_true", help="time C2T only, not CityFlow beside it"
    )
    args = parser.parse_args(argv)

    from c2t_env.engine import SignalTiming
    from c2t_env.errors import C2TError

    names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
    repeats = args.repeats
    if args.quick:
        names = [n for n in names if n in ("grid_3x4", "jinan_1")] or names[:2]
        repeats = min(repeats, 2)
    if repeats < 1:
        parser.error("--repeats must be >= 1")
    timing = (
        SignalTiming(30.0, 3.0, 0.0) if args.timing == "cityflow" else SignalTiming(30.0, 3.0, 2.0)
    )

    from c2t_env.oracle import OracleUnavailableError, import_cityflow

    with_cityflow = timing.all_red == 0 and not args.no_cityflow
    cityflow_note = "CityFlow: the oracle build of c2t_env.oracle, thread_num 1."
    if with_cityflow:
        try:
            import_cityflow()
        except OracleUnavailableError as exc:
            with_cityflow = False
            cityflow_note = f"CityFlow not run: {exc}"
            print(cityflow_note, file=sys.stderr)
    elif timing.all_red:
        cityflow_note = "CityFlow not run: it has no all-red state."
    else:
        cityflow_note = "CityFlow not run (--no-cityflow)."
    load_at_start = [round(x, 2) for x in os.getloadavg()]
    results: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    for name in names:
        try:
            print(f"{name}: running ...", file=sys.stderr, flush=True)
            results[name] = bench_scenario(name, repeats, SIM_SECONDS, timing, with_cityflow)
        except C2TError as exc:
            skipped[name] = str(exc).split(". ")[0]
            print(f"{name}: skipped: {exc}", file=sys.stderr)
    probe: dict[str, dict] = {}
    if not args.quick:
        for kind in ("cold", "warm"):
            print(f"compile probe ({kind}) ...", file=sys.stderr, flush=True)
            got = compile_probe(cold=kind == "cold")
            if got is not None:
                probe[kind] = got

    print_table(results, repeats)
    print(
        "build s: Engine construction (the first one also loads or compiles the construction "
        "kernels); compile s: the first 1-step run in this process (numba compiles the step "
        "kernel, or loads it from its disk cache)"
    )
    if probe:
        for kind, got in probe.items():
            what = "empty numba cache" if kind == "cold" else "numba's disk cache"
            print(
                f"fresh process, {what}: kernels {got['kernels_s']:.2f} s "
                f"(imports {got['import_s']:.2f} s) on grid_3x4"
            )
    jinan = results.get("jinan_1", {}).get("controllers", {}).get("fixedtime")
    if jinan and "cityflow" in jinan:
        cf = jinan["cityflow"]
        print(
            f"Jinan 1 FixedTime: C2T {jinan['wall_min_s']:.3f} s min / "
            f"{jinan['wall_median_s']:.3f} s median vs CityFlow {cf['wall_min_s']:.2f} / "
            f"{cf['wall_median_s']:.2f} s: {jinan['speedup_wall_min']:.1f}× / "
            f"{jinan['speedup_wall_median']:.1f}× faster (CPU {jinan['speedup_cpu_min']:.1f}× / "
            f"{jinan['speedup_cpu_median']:.1f}×); ATT {jinan['att']:.2f} s vs {cf['att']:.2f} s"
        )
    for name, why in skipped.items():
        print(f"skipped {name}: {why}")

    if args.quick or args.no_save:
        return 0
    doc = {
        "benchmark": "sim_speed",
        "machine": machine_info(),
        "seconds": SIM_SECONDS,
        "dt": 1.0,
        "timing": f"{timing.green:g}/{timing.yellow:g}/{timing.all_red:g} s (green/yellow/all-red)",
        "repeats": repeats,
        "load_average_at_start": load_at_start,
        "compile_probe": probe,
        "cityflow_note": cityflow_note,
        "scenarios": results,
        "skipped": skipped,
    }
    RESULTS_JSON.parent.mkdir(parents=True, exist_ok=True)
    RESULTS_JSON.write_text(json.dumps(doc, indent=2) + "\n")
    text = RESULTS_MD.read_text() if RESULTS_MD.exists() else _RESULTS_HEADER
    RESULTS_MD.write_text(text.rstrip("\n") + "\n\n" + results_block(doc))
    print(f"wrote {RESULTS_JSON.relative_to(REPO)} and appended to {RESULTS_MD.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
