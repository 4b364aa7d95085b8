"""Simulation speed of C2T's engine against CityFlow: wall time per simulated hour.

For each scenario: load it, build the Engine, time the first 1-step run of this process
(``compile_s``: numba compiles the kernels, or loads them from its disk cache, on that call), then
run 3600 simulated seconds of FixedTime and of MaxPressure ``--repeats`` times, each on a fresh
``engine.reset()``, and report the best and median wall time, vehicle-steps per second (a
vehicle-step is one running vehicle advanced by one simulated step), ATT and finished counts.
CityFlow's figures measured on this machine kind (``REFERENCE.md`` section 3) give the speed-up.

The signal timing is CityFlow's benchmark protocol of REFERENCE.md section 3 (30 s green, 3 s
yellow, no all-red) unless ``--timing paper`` asks for the paper's 30/3/2.

A cold compile (an empty numba cache, in a subprocess) and a warm start (the project's disk cache,
in a subprocess) are measured once, on grid_3x4, unless ``--quick``.

Writes ``benchmarks/results/sim_speed.json`` and appends a dated block to
``benchmarks/RESULTS.md`` (not with ``--quick`` or ``--no-save``).

Usage:
    python benchmarks/sim_speed.py                      # the full run (about 2 minutes here)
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

#: CityFlow on this machine kind (REFERENCE.md section 3: thread_num 1, 3600 steps of 1 s, 30 s
#: green with a 3 s yellow between): engine wall s min / median of 8, vehicle-steps per s,
#: ATT (s), finished, entered.
CITYFLOW: dict[tuple[str, str], dict[str, float]] = {
    ("jinan_1", "fixedtime"): {
        "wall_min_s": 1.02,
        "wall_median_s": 1.11,
        "vehicle_steps_per_s": 2.5e6,
        "att": 473.4,
        "finished": 5103,
        "entered": 6112,
    },
    ("jinan_1", "maxpressure"): {
        "wall_min_s": 0.90,
        "wall_median_s": 0.96,
        "vehicle_steps_per_s": 2.3e6,
        "att": 346.9,
        "finished": 5653,
        "entered": 6295,
    },
    ("hangzhou_1", "fixedtime"): {
        "wall_min_s": 0.72,
        "wall_median_s": 0.80,
        "vehicle_steps_per_s": 1.9e6,
        "att": 552.8,
        "finished": 2465,
        "entered": 2925,
    },
    ("hangzhou_1", "maxpressure"): {
        "wall_min_s": 0.75,
        "wall_median_s": 0.80,
        "vehicle_steps_per_s": 1.5e6,
        "att": 394.4,
        "finished": 2664,
        "entered": 2983,
    },
    ("hangzhou_2", "fixedtime"): {
        "wall_min_s": 1.06,
        "wall_median_s": 1.16,
        "vehicle_steps_per_s": 2.0e6,
        "att": 552.2,
        "finished": 3868,
        "entered": 5298,
    },
}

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


def bench_scenario(name: str, repeats: int, seconds: float, timing) -> dict[str, object]:
    """Load, build, compile and time ``name`` with each controller."""
    from c2t_env.controllers import make_controller, run_controller
    from c2t_env.engine import Engine
    from c2t_env.metrics import network_metrics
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
        walls: list[float] = []
        cpus: list[float] = []
        outcomes: list[tuple] = []
        for _ in range(repeats):
            engine.reset()
            controller = make_controller(controller_name)
            start, cpu_start = time.perf_counter(), time.process_time()
            run_controller(engine, controller, seconds)
            walls.append(time.perf_counter() - start)
            cpus.append(time.process_time() - cpu_start)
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
        best, median = min(walls), statistics.median(walls)
        figures: dict[str, object] = {
            "wall_s": walls,
            "wall_min_s": best,
            "wall_median_s": median,
            # CPU time of this process: what the wall time would be on an idle machine, nearly
            # (other work on a 2-core machine stretches wall time, not CPU time)
            "cpu_s": cpus,
            "cpu_min_s": min(cpus),
            "cpu_median_s": statistics.median(cpus),
            "vehicle_steps": vehicle_steps,
            "vehicle_steps_per_s_best": vehicle_steps / best,
            "vehicle_steps_per_s_median": vehicle_steps / median,
            "att": att,
            "finished": finished,
            "entered": entered,
            "emitted": emitted,
            "deterministic": all(o == outcomes[0] for o in outcomes),
        }
        reference = CITYFLOW.get((name, controller_name))
        if reference is not None:
            figures["cityflow"] = reference
            figures["speedup_min"] = reference["wall_min_s"] / best
            figures["speedup_median"] = reference["wall_median_s"] / median
            figures["speedup_cpu_min"] = reference["wall_min_s"] / min(cpus)
        out["controllers"][controller_name] = figures
    return out


def _speedup_text(figures: dict) -> str:
    if "speedup_min" not in figures:
        return "-"
    return (
        f"{figures['speedup_min']:.1f}× / {figures['speedup_median']:.1f}× "
        f"(CPU {figures['speedup_cpu_min']:.1f}×)"
    )


def print_table(results: dict[str, dict], repeats: int) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"C2T engine: {SIM_SECONDS:g} simulated s, best / median of {repeats}")
    for column in ("scenario", "signals", "controller", "build s", "compile s"):
        table.add_column(column, no_wrap=True)
    for column in (
        "wall s",
        "CPU s",
        "M veh-steps/s",
        "ATT s",
        "finished / entered",
        "CityFlow wall s",
    ):
        table.add_column(column, justify="right", no_wrap=True)
    table.add_column("speed-up", justify="right", no_wrap=True)
    for name, res in results.items():
        for i, (controller_name, f) in enumerate(res["controllers"].items()):
            cityflow = f.get("cityflow")
            table.add_row(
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
                f"{cityflow['wall_min_s']:.2f} / {cityflow['wall_median_s']:.2f}"
                if cityflow
                else "-",
                _speedup_text(f),
            )
        table.add_section()
    # a wide console when piped (into a log file), where rich would otherwise use 80 columns
    Console(width=None if sys.stdout.isatty() else 200).print(table)


def results_block(doc: dict) -> str:
    """A dated Markdown block of one run for RESULTS.md."""
    m = doc["machine"]
    probe = doc.get("compile_probe") or {}
    lines = [
        f"## {m['date']} · commit {m['git_commit']}"
        + (" (c2t_env modified)" if m["c2t_env_modified"] else ""),
        "",
        f"{m['cpu_model'] or m['processor'] or m['machine']} ({m['machine']}), {m['cpu_count']} "
        f"CPUs, Python {m['python']}, numpy {m['numpy']}, numba {m['numba']}. "
        f"{doc['seconds']:g} simulated s, dt 1 s, timing {doc['timing']}, best / median of "
        f"{doc['repeats']} runs (wall s and CPU s of this process; M veh-steps/s and speed-up "
        f"from wall s, CityFlow's figures being wall s on an idle machine). Load average "
        f"(1/5/15 min) at the start "
        f"{', '.join(str(x) for x in doc['load_average_at_start'])}, at the end "
        f"{', '.join(str(x) for x in m['load_average_1_5_15_min'])}.",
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
        "| scenario | controller | build s | compile s | wall s | CPU s | M veh-steps/s | ATT s "
        "| finished / entered | CityFlow wall s | speed-up |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, res in doc["scenarios"].items():
        for controller_name, f in res["controllers"].items():
            cityflow = f.get("cityflow")
            cityflow_text = (
                f"{cityflow['wall_min_s']:.2f} / {cityflow['wall_median_s']:.2f}"
                if cityflow
                else "-"
            )
            lines.append(
                f"| {name} | {controller_name} | {res['build_s']:.2f} | {res['compile_s']:.2f} "
                f"| {f['wall_min_s']:.3f} / {f['wall_median_s']:.3f} "
                f"| {f['cpu_min_s']:.3f} / {f['cpu_median_s']:.3f} "
                f"| {f['vehicle_steps_per_s_best'] / 1e6:.1f} / "
                f"{f['vehicle_steps_per_s_median'] / 1e6:.1f} "
                f"| {f['att']:.1f} | {f['finished']} / {f['entered']} "
                f"| {cityflow_text} "
                f"| {_speedup_text(f)} |"
            )
    for name, why in doc["skipped"].items():
        lines.append(f"| {name} | skipped: {why} | | | | | | | | | |")
    return "\n".join(lines) + "\n"


_RESULTS_HEADER = """# Benchmark results

Appended by the scripts in this folder, newest last. Each block names the machine and the commit
it measured; compare figures only within a block (same machine, same code).

"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Time C2T's engine on 3600 simulated seconds of FixedTime and MaxPressure "
        "and compare with CityFlow's figures on this machine kind (REFERENCE.md section 3).",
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

    load_at_start = [round(x, 2) for x in os.getloadavg()]
    results: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    for name in names:
        try:
            print(f"{name}: running ...", file=sys.stderr, flush=True)
            results[name] = bench_scenario(name, repeats, SIM_SECONDS, timing)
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
    if jinan:
        print(
            f"Jinan 1 FixedTime: C2T {jinan['wall_min_s']:.3f} s min / "
            f"{jinan['wall_median_s']:.3f} s median vs CityFlow 1.02 / 1.11 s: "
            f"{jinan['speedup_min']:.1f}× / {jinan['speedup_median']:.1f}× faster; "
            f"{jinan['vehicle_steps_per_s_best'] / 1e6:.1f} M vehicle-steps/s vs about 2.5 M "
            f"(by CPU time {jinan['cpu_min_s']:.3f} s: {jinan['speedup_cpu_min']:.1f}×)"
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
