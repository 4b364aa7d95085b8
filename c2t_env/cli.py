"""The ``c2t`` command line: run a controller on a scenario, list scenarios, write built-ins.

Commands:

* ``c2t simulate``: run a classic controller on a named scenario or a CityFlow roadnet/flow pair
  and print every metric of :func:`c2t_env.metrics.network_metrics` (optionally to JSON).
* ``c2t scenarios``: the built-in and dataset scenario names, with descriptions.
* ``c2t generate``: write a built-in scenario's CityFlow roadnet and flow JSON.

Every error a user can cause (a :class:`~c2t_env.errors.C2TError`) prints ``error: <message>``
on stderr and exits with code 2, without a traceback. Heavy modules (numpy, numba, rich, tqdm,
the engine) are imported inside the command functions so that ``c2t --help`` stays fast.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from c2t_env import limits
from c2t_env.errors import C2TError, ConfigError
from c2t_env.files import atomic_write_text

#: Exit code for errors a user caused (argparse uses the same code for bad options).
EXIT_USAGE = 2

#: Row groups of the metrics table, in display order.
METRIC_GROUPS: tuple[str, ...] = ("efficiency", "LLMLight metrics", "safety", "signals", "run")

#: Every metric of ``network_metrics`` (plus the run's timing): (group, unit, one-line meaning).
#: Metrics that ``network_metrics`` gains later and are missing here are shown under "other".
METRIC_INFO: dict[str, tuple[str, str, str]] = {
    "time": ("efficiency", "s", "simulated time at the end of the run"),
    "emitted": ("efficiency", "veh", "vehicles the flows have emitted so far"),
    "finished": ("efficiency", "veh", "vehicles that completed their route"),
    "running": ("efficiency", "veh", "vehicles on a lane or inside a junction now"),
    "waiting": ("efficiency", "veh", "emitted vehicles still waiting to enter their first lane"),
    "att": (
        "efficiency",
        "s",
        "average travel time as CityFlow defines it: finished trips, plus every unfinished "
        "vehicle counted to now (waiting ones included)",
    ),
    "throughput": ("efficiency", "veh", "vehicles that finished their route"),
    "delay": (
        "efficiency",
        "s",
        "mean over emitted vehicles of time in the network minus the free-flow time of the "
        "distance driven",
    ),
    "stops_per_vehicle": (
        "efficiency",
        "stops/veh",
        "moving-to-stopped (< 0.1 m/s) transitions per emitted vehicle",
    ),
    "mean_speed": ("efficiency", "m/s", "mean speed over all running vehicle-steps"),
    "speed_variance": ("efficiency", "m²/s²", "speed variance over all running vehicle-steps"),
    "llm_att": (
        "LLMLight metrics",
        "s",
        "per vehicle, time from first arriving to last leaving each signal's incoming lanes, "
        "summed; unfinished ones to now",
    ),
    "aql": (
        "LLMLight metrics",
        "veh",
        "mean over samples (decision points; llmlight: every 30 s) of waiting (< 0.1 m/s) "
        "vehicles on the signals' incoming lanes",
    ),
    "awt": (
        "LLMLight metrics",
        "s",
        "mean over samples of the waiting vehicles' mean current waiting time (on incoming "
        "lanes; llmlight: all, restarting on a new drivable)",
    ),
    "ttc_p10": (
        "safety",
        "s",
        "10th percentile of rear-end time-to-collision over closing pairs and steps (cap 50)",
    ),
    "ttc_p25": ("safety", "s", "25th percentile of rear-end time-to-collision (cap 50)"),
    "ttc_p50": ("safety", "s", "median rear-end time-to-collision (cap 50)"),
    "ttc_samples": ("safety", "pair-steps", "closing follower-leader pairs counted for the TTC"),
    "harsh_brakes": ("safety", "events", "onsets of braking harder than -3 m/s²"),
    "harsh_brakes_per_km": (
        "safety",
        "1/veh-km",
        "harsh-brake onsets per vehicle-kilometre driven",
    ),
    "red_light_violations": ("safety", "veh", "vehicles that entered a junction on red"),
    "oscillation": (
        "signals",
        "1/decision",
        "phase switches per decision over all signals, in [0, 1]",
    ),
    "vehicle_steps": ("run", "veh-steps", "running vehicles summed over steps"),
    "compile_s": ("run", "s", "numba kernel compile, or load from its disk cache, before the run"),
    "wall_time_s": ("run", "s", "wall-clock time of the simulation loop (controller included)"),
    "vehicle_steps_per_s": ("run", "veh-steps/s", "simulation speed: vehicle-steps per wall s"),
}

_EPILOG = """\
examples:
  c2t simulate --scenario grid_3x4
  c2t simulate --scenario jinan_1 --controller maxpressure --json jinan_mp.json
  c2t simulate --scenario hangzhou_1 --yellow 3 --all-red 0      # CityFlow's benchmark timing
  c2t simulate --scenario grid_4x4 --timing llmlight --phases 8 --seconds 1800
  c2t simulate --scenario jinan_1 --controller maxpressure --protocol llmlight  # LLMLight Table 2
  c2t simulate --scenario jinan_1 --controller advanced_maxpressure --protocol llmlight
  c2t simulate --roadnet roadnet.json --flow flow.json --controller random --seed 3
  c2t simulate --scenario grid_3x4 --controller llm --seconds 300 \\
      --controller-option model=my-model.gguf --controller-option cache=llm.sqlite
  c2t scenarios
  c2t generate --scenario grid_3x4 --out scenarios/

Real datasets (jinan_1 ... newyork_16x3) are read from the folder named by C2T_DATA_DIR.
Errors caused by bad input print "error: <message>" and exit with code 2.
"""


def _version() -> str:
    from c2t_env import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    """The ``c2t`` argument parser (all commands)."""
    parser = argparse.ArgumentParser(
        prog="c2t",
        description=(
            "C2T: a fast CityFlow-compatible traffic simulator with safety, stability and "
            "comfort metrics, for traffic-signal control research."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"c2t {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    sim = commands.add_parser(
        "simulate",
        help="run a signal controller on a scenario and print the network metrics",
        description=(
            "Run a classic signal controller on a scenario and print every network metric "
            "(efficiency, LLMLight metrics, safety, signals) with its unit and meaning, the "
            "wall time of the simulation and its speed in vehicle-steps per second."
        ),
        epilog=(
            "examples:\n"
            "  c2t simulate --scenario grid_3x4 --controller maxpressure\n"
            "  c2t simulate --scenario jinan_1 --yellow 3 --all-red 0 --json out.json\n"
            "  c2t simulate --roadnet roadnet.json --flow flow.json --seconds 600 --quiet\n"
            "  c2t simulate --scenario grid_3x4 --controller llm --seconds 300 \\\n"
            "      --controller-option backend=openai --controller-option model=NAME \\\n"
            "      --controller-option url=http://127.0.0.1:8000/v1 \\\n"
            "      --controller-option cache=llm.sqlite\n"
            "  (llm: in process by default, with model=PATH.gguf; see README 'LLM controller')\n"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = sim.add_argument_group(
        "scenario (give --scenario, or --roadnet with --flow)"
    ).add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--scenario",
        metavar="NAME",
        help="a built-in (grid_3x4, ...) or dataset (jinan_1, ...) name; see 'c2t scenarios'",
    )
    source.add_argument("--roadnet", metavar="R.json", help="a CityFlow roadnet file")
    sim.add_argument("--flow", metavar="F.json", help="the CityFlow flow file for --roadnet")
    sim.add_argument(
        "--controller",
        default="fixedtime",
        metavar="NAME",
        help="fixedtime (phases in turn), maxpressure, efficient_maxpressure, "
        "advanced_maxpressure, random, or one an installed package adds (llm: the LLM "
        "controller of c2t_reward) (default: %(default)s)",
    )
    sim.add_argument(
        "--controller-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an option of the controller, repeatable; VALUE reads as a number, true/false, "
        "none, or text. llm: backend=llama_cpp|openai, model=PATH.gguf|PACKAGE|NAME, url=URL "
        "(openai), cache=FILE.sqlite (answers kept, reruns ask nothing), fallback=keep|"
        "maxpressure, temperature, max_tokens, prompt=NAME|FILE, endpoint=chat|completions; "
        "maxpressure: counts=waiting, ...",
    )
    sim.add_argument(
        "--seconds",
        type=float,
        default=3600.0,
        help="simulated seconds to run: a whole number of steps of --dt, at most "
        f"{limits.MAX_SECONDS:.0f} (7 days) (default: %(default)g)",
    )
    sim.add_argument(
        "--seed",
        type=int,
        default=0,
        help=f"seed of the engine's first-lane draws and of the random controller, 0 to "
        f"{limits.MAX_SEED} (default: %(default)s)",
    )
    sim.add_argument(
        "--dt",
        type=float,
        default=1.0,
        help="step length in s, 0.1 to 1 (default: %(default)g). The clock is a running sum of "
        "dt, as CityFlow's: below 1 s (0.5 excepted) it steps over most one-vehicle flows "
        "(startTime == endTime, the real datasets' and the built-in grids'), as CityFlow "
        "does; the engine warns when flows emit nothing",
    )
    timing = sim.add_argument_group(
        "signal timing (--timing sets all three; an explicit --green/--yellow/--all-red wins)"
    )
    timing.add_argument(
        "--timing",
        choices=("paper", "llmlight"),
        default="paper",
        help="preset: paper = 30 s green, 3 s yellow, 2 s all-red; llmlight = 30 s, 5 s, 0 s "
        "(default: %(default)s)",
    )
    timing.add_argument(
        "--green",
        type=float,
        help="green time (s) between two decisions, > 0 (paper: 30); each of the three is a "
        f"multiple of --dt and at most {limits.MAX_SIGNAL_TIME:.0f} s",
    )
    timing.add_argument(
        "--yellow", type=float, help="yellow time (s) on a phase change, >= 0 (paper: 3)"
    )
    timing.add_argument(
        "--all-red", type=float, help="all-red time (s) after the yellow, >= 0 (paper: 2)"
    )
    sim.add_argument(
        "--phases",
        default="auto",
        choices=("auto", "4", "8", "all"),
        help="phases a controller picks from: auto = the green phases (phases 1-4 in the "
        "datasets' 9-phase layout), 4 / 8 = the first four / eight greens, all = every phase; "
        "transition phases (all-red or right turns only) are not greens (default: %(default)s)",
    )
    sim.add_argument(
        "--protocol",
        choices=("default", "llmlight"),
        default="default",
        help="evaluation protocol: default = C2T's (the timing options above, AQL/AWT at the "
        "decision points); llmlight = LLMLight's code exactly (30 s decisions with a 5 s yellow "
        "inside, its FixedTime and queue MaxPressure, lane changing, its ATT/AQL/AWT); it fixes "
        "the timing (default: %(default)s)",
    )
    sim.add_argument(
        "--lane-change",
        action="store_true",
        help="vehicles change lanes (CityFlow's laneChange; on under --protocol llmlight)",
    )
    sim.add_argument(
        "--no-yield",
        action="store_true",
        help="vehicles do not give way at junction crossings (CityFlow's Cross switched off, to "
        "measure what yielding changes)",
    )
    sim.add_argument("--json", metavar="OUT.json", help="also write the metrics and settings here")
    sim.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bar (it is also off when stderr is not a terminal)",
    )
    sim.set_defaults(handler=cmd_simulate)

    scen = commands.add_parser(
        "scenarios",
        help="list the built-in and dataset scenarios",
        description="List every scenario name with a description and whether it can be loaded "
        "here (datasets need their files under C2T_DATA_DIR). Each dataset has the stress "
        "variants <dataset>_surge and <dataset>_24h, as each built-in grid has.",
    )
    scen.set_defaults(handler=cmd_scenarios)

    gen = commands.add_parser(
        "generate",
        help="write a built-in scenario's CityFlow roadnet and flow JSON",
        description="Write a built-in scenario as CityFlow JSON: DIR/roadnet_NAME.json and "
        "DIR/NAME.json (readable by CityFlow and by 'c2t simulate --roadnet/--flow').",
        epilog="example:\n  c2t generate --scenario grid_4x4_surge --out scenarios/\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    gen.add_argument("--scenario", required=True, metavar="NAME", help="a built-in scenario name")
    gen.add_argument("--out", required=True, metavar="DIR", help="folder to write (created)")
    gen.add_argument(
        "--seed",
        type=int,
        default=None,
        help=f"demand seed, 0 to {limits.MAX_SEED} (default: the built-in's own, 0)",
    )
    gen.set_defaults(handler=cmd_generate)

    ren = commands.add_parser(
        "render",
        help="animate an episode of a controller as a GIF (or one PNG frame)",
        description="Run a controller on a scenario and write an animated GIF with a frame "
        "every --every seconds: lanes coloured by queue (green empty, red jammed), signals by "
        "their current phase with a yellow ring while changing. An --out ending in .png writes "
        "the last frame only.",
        epilog="example:\n  c2t render --scenario jinan_1 --controller maxpressure --out run.gif\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ren.add_argument("--scenario", default="grid_3x4", metavar="NAME", help="scenario name")
    ren.add_argument(
        "--controller",
        default="maxpressure",
        help="fixedtime, maxpressure, efficient_maxpressure, advanced_maxpressure or random "
        "(default: %(default)s)",
    )
    ren.add_argument(
        "--seconds",
        type=float,
        default=3600.0,
        help="simulated seconds, whole, at most 7 days (default: %(default)g)",
    )
    ren.add_argument(
        "--every",
        type=float,
        default=60.0,
        help=f"whole seconds between two frames; at most {limits.MAX_RENDER_FRAMES} frames "
        "(default: %(default)g)",
    )
    ren.add_argument(
        "--fps",
        type=int,
        default=4,
        help=f"frames per second of the GIF, {limits.FPS.low:g} to {limits.FPS.high:g} "
        "(default: %(default)s)",
    )
    ren.add_argument(
        "--seed", type=int, default=0, help=f"engine seed, 0 to {limits.MAX_SEED} (default: 0)"
    )
    ren.add_argument(
        "--out", default="run.gif", help="output file ending in .gif (or .png for one frame)"
    )
    ren.set_defaults(handler=cmd_render)

    _register_plugins(commands)
    return parser


def _register_plugins(commands: argparse._SubParsersAction) -> None:
    """Commands of other C2T packages (the reward layer, the recipes), via entry points.

    ``c2t_env`` never imports them directly: a package adds commands by declaring a
    ``c2t.commands`` entry point whose target is ``register(subparsers)``.
    """
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group="c2t.commands"), key=lambda e: e.name):
        try:
            register = ep.load()
        except ImportError as exc:  # a package that is installed but broken: say so, go on
            print(f"warning: c2t commands from {ep.value} unavailable: {exc}", file=sys.stderr)
            continue
        register(commands)


# ----------------------------------------------------------------------------------- simulate
def _resolve_timing(args: argparse.Namespace, dt: float, fixed=None):
    """The run's SignalTiming: the preset, then the explicit options over it (or the timing a
    protocol ``fixed``), each checked against its bounds and ``dt`` and named by its option
    when given, else by where it came from."""
    from c2t_env.engine import SignalTiming, timing_preset

    if fixed is None:
        base, source = timing_preset(args.timing), f"--timing {args.timing}"
    else:
        base, source = fixed, f"--protocol {args.protocol}"
    values = {}
    for name in ("green", "yellow", "all_red"):
        given = getattr(args, name)
        label = f"--{name.replace('_', '-')}" if given is not None else f"{source}'s {name}"
        value = getattr(base, name) if given is None else given
        limits.check_signal_time(value, dt, label, positive=name == "green", dt_name="--dt")
        values[name] = value
    return SignalTiming(**values)


def _controller_options(pairs: list[str]) -> dict[str, Any]:
    """``--controller-option KEY=VALUE`` pairs as keyword arguments (later ones win)."""
    options: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key.isidentifier():
            raise ConfigError(
                f"--controller-option {pair!r}: expected KEY=VALUE, e.g. backend=openai"
            )
        value: Any = text
        if text.lower() in ("true", "false"):
            value = text.lower() == "true"
        elif text.lower() in ("none", "null"):
            value = None
        else:
            for kind in (int, float):
                try:
                    value = kind(text)
                    break
                except ValueError:
                    continue
        options[key] = value
    return options


def _resolve_scenario(args: argparse.Namespace):
    from c2t_env.scenarios import get_scenario

    if args.scenario is not None:
        if args.flow is not None:
            raise ConfigError("--flow goes with --roadnet, not with --scenario")
        return get_scenario(args.scenario)
    if args.flow is None:
        raise ConfigError("--roadnet needs --flow (the CityFlow flow file)")
    return get_scenario((args.roadnet, args.flow))


def _plain(value: Any) -> Any:
    """A NumPy scalar as the Python number it holds; anything else as it is."""
    return value.item() if hasattr(value, "item") and not isinstance(value, str) else value


def _json_safe(value: Any) -> Any:
    """``value`` with NumPy scalars as Python numbers and NaN/inf as ``None`` (strict JSON)."""
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(item) for item in value]
    value = _plain(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _format_value(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        if value != 0 and abs(value) >= 1e5:
            return f"{value:,.0f}"
        return f"{value:.3f}" if abs(value) < 10 else f"{value:.2f}"
    return str(value)


def _console():
    """A rich console on stdout; 120 columns when it is not a terminal (pipes, files, tests)."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=120)


def metrics_table(metrics: dict[str, Any], title: str, caption: str | None = None):
    """A rich table of ``metrics``, grouped as :data:`METRIC_GROUPS`, with units and meanings."""
    from rich.table import Table

    table = Table(title=title, caption=caption, show_lines=False)
    table.add_column("group", style="bold")
    table.add_column("metric", no_wrap=True, style="cyan")
    table.add_column("value", justify="right", no_wrap=True)
    table.add_column("unit", no_wrap=True)
    table.add_column("meaning")
    groups = (*METRIC_GROUPS, "other")
    for group in groups:
        names = [name for name in metrics if METRIC_INFO.get(name, ("other", "", ""))[0] == group]
        for i, name in enumerate(names):
            _, unit, meaning = METRIC_INFO.get(name, ("other", "", ""))
            table.add_row(
                group if i == 0 else "", name, _format_value(metrics[name]), unit, meaning
            )
        if names and group != groups[-1]:
            table.add_section()
    return table


def cmd_simulate(args: argparse.Namespace) -> int:
    """``c2t simulate``: run a controller and print (and optionally save) the metrics."""
    import json
    import time
    from dataclasses import replace
    from pathlib import Path

    from tqdm import tqdm

    from c2t_env.engine import Engine
    from c2t_env.metrics import network_metrics
    from c2t_env.protocols import get_protocol, run_protocol

    dt = limits.check_dt(args.dt, "--dt")
    limits.check_seed(args.seed, "--seed")
    steps = limits.check_seconds(args.seconds, dt, "--seconds", dt_name="--dt")
    protocol = get_protocol(args.protocol)
    name = args.controller.lower()
    options = {"seed": args.seed} if name == "random" else {}
    options |= _controller_options(args.controller_option)
    controller = protocol.controller(name, **options)
    if protocol.name == "default":
        timing = _resolve_timing(args, dt)
        protocol = replace(protocol, timing=timing)
    else:
        given = [opt for opt in ("green", "yellow", "all_red") if getattr(args, opt) is not None]
        if given or args.timing != "paper":
            flags = ", ".join(f"--{g.replace('_', '-')}" for g in given) or "--timing"
            raise ConfigError(
                f"--protocol {protocol.name} fixes the signal timing "
                f"({protocol.timing.green:g}/{protocol.timing.yellow:g}/"
                f"{protocol.timing.all_red:g} s); drop {flags}"
            )
        timing = _resolve_timing(args, dt, fixed=protocol.timing)
    lane_change = args.lane_change or protocol.lane_change
    scenario = _resolve_scenario(args)
    limits.check_vehicles(
        scenario.flows, args.seconds, f"--seconds {args.seconds:g}", scenario.name
    )
    if args.seconds > limits.LONG_RUN_SECONDS:
        print(
            f"note: simulating {args.seconds / 3600:.1f} h of traffic ({steps:,} steps of "
            f"{dt:g} s) on {scenario.name}; this can take a while",
            file=sys.stderr,
        )
    engine = Engine(
        scenario,
        seed=args.seed,
        timing=timing,
        dt=dt,
        phase_set=args.phases,
        # the run's demand laid out once, checked against the engine's bounds up front
        horizon=max(args.seconds, dt),
        lane_change=lane_change,
        crossing_yield=not args.no_yield,
    )
    recorder = protocol.recorder(engine)
    # Compile (or load from numba's disk cache) the kernels the run needs before timing it, so
    # that wall_time_s is the simulation alone. Zero steps and a throwaway sample change nothing.
    start = time.perf_counter()
    engine.run_steps(0)
    protocol.recorder(engine).sample()
    compile_s = time.perf_counter() - start

    show_bar = not args.quiet and sys.stderr.isatty()
    with tqdm(
        total=args.seconds,
        unit="sim s",
        desc=f"{scenario.name} {controller.name}",
        disable=not show_bar,
        file=sys.stderr,
        leave=False,
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}]",
    ) as bar:
        start = time.perf_counter()
        run_protocol(engine, controller, protocol, args.seconds, recorder, progress=bar.update)
        wall = time.perf_counter() - start

    report = getattr(controller, "report", None)  # a plugin's own counts (llm: its fallbacks)
    report = report() if callable(report) else None
    metrics = {key: _plain(value) for key, value in network_metrics(engine, recorder).items()}
    metrics["compile_s"] = compile_s
    metrics["wall_time_s"] = wall
    metrics["vehicle_steps_per_s"] = metrics["vehicle_steps"] / wall if wall > 0 else math.nan

    settings = {
        "c2t_version": _version(),
        "scenario": scenario.name,
        "roadnet": args.roadnet,
        "flow": args.flow,
        "controller": controller.name,
        # secrets (api_key=...) are not written to the JSON
        "controller_options": {
            k: "<hidden>" if any(w in k for w in ("key", "token", "secret")) else v
            for k, v in options.items()
        },
        "seed": args.seed,
        "dt": engine.dt,
        "timing": {
            "green": timing.green,
            "yellow": timing.yellow,
            "all_red": timing.all_red,
        },
        "phases": args.phases,
        "protocol": protocol.name,
        "lane_change": lane_change,
        "crossing_yield": not args.no_yield,
        "seconds": args.seconds,
        "signals": engine.n_signals,
        "compile_s": compile_s,
        "wall_time_s": wall,
    }
    caption = (
        f"{engine.n_signals} signals, dt {engine.dt:g} s, seed {args.seed}, green "
        f"{timing.green:g} s, yellow {timing.yellow:g} s, all-red {timing.all_red:g} s, "
        f"phases {args.phases}, protocol {protocol.name}"
        f"{', lane changing' if lane_change else ''}; wall {wall:.2f} s"
    )
    title = f"{scenario.name} · {controller.name} · {args.seconds:g} s"
    _console().print(metrics_table(metrics, title, caption))
    if report is not None:
        settings["controller_report"] = report
        print(f"{controller.name}: " + ", ".join(f"{k} {v}" for k, v in report.items()))

    if args.json is not None:
        path = Path(args.json)
        document = _json_safe({**settings, "metrics": metrics})
        try:
            if path.parent != Path():
                path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(document, indent=2, allow_nan=False) + "\n")
        except OSError as exc:
            raise ConfigError(f"--json: cannot write {path}: {exc.strerror or exc}") from None
        print(f"wrote {path}", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------------- scenarios
def cmd_scenarios(args: argparse.Namespace) -> int:
    """``c2t scenarios``: a table of every scenario name."""
    from rich.table import Table

    from c2t_env.errors import DatasetNotFoundError
    from c2t_env.scenarios import (
        BUILTIN_SCENARIOS,
        DATASET_VARIANTS,
        DATASETS,
        dataset_files,
        list_scenarios,
    )

    table = Table(title="C2T scenarios")
    table.add_column("name", no_wrap=True, style="cyan")
    table.add_column("description")
    table.add_column("available", no_wrap=True)
    for name, description in list_scenarios().items():
        if name in BUILTIN_SCENARIOS:
            available = True
        elif name in DATASETS or name in DATASET_VARIANTS:
            try:  # a variant (jinan_1_surge) needs its dataset's files
                dataset_files(name if name in DATASETS else name.rsplit("_", 1)[0])
                available = True
            except DatasetNotFoundError:
                available = False
        else:
            available = False
        table.add_row(name, description, "yes" if available else "[red]no[/red]")
    _console().print(table)
    return 0


# ----------------------------------------------------------------------------------- generate
def cmd_generate(args: argparse.Namespace) -> int:
    """``c2t generate``: write a built-in's CityFlow JSON."""
    from c2t_env.scenarios import write_scenario

    if args.seed is not None:
        limits.check_seed(args.seed, "--seed")
    try:
        paths = write_scenario(args.scenario, args.out, seed=args.seed)
    except OSError as exc:
        raise ConfigError(f"--out: cannot write into {args.out}: {exc.strerror or exc}") from None
    for path in paths:
        print(path)
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    """``c2t render``: an animated GIF (or a PNG frame) of a controlled episode."""
    from c2t_env.controllers import make_controller
    from c2t_env.engine import Engine
    from c2t_env.render import RENDER_DT, check_render_options, render_episode
    from c2t_env.scenarios import get_scenario

    limits.check_seed(args.seed, "--seed")
    names = ("--seconds", "--every", "--fps", "--out")
    check_render_options(args.seconds, args.every, args.fps, args.out, names=names)
    scenario = get_scenario(args.scenario)
    limits.check_vehicles(
        scenario.flows, args.seconds, f"--seconds {args.seconds:g}", scenario.name
    )
    controller = make_controller(args.controller)
    engine = Engine(scenario, seed=args.seed, dt=RENDER_DT, horizon=args.seconds)
    try:
        n = render_episode(
            engine, controller, args.seconds, args.out, every=args.every, fps=args.fps
        )
    except OSError as exc:
        raise ConfigError(f"--out: cannot write {args.out}: {exc.strerror or exc}") from None
    print(f"{args.out}: {n} frame(s) of {engine.scenario.name} under {args.controller}")
    return 0


# ----------------------------------------------------------------------------------- entry
def main(argv: list[str] | None = None) -> int:
    """Run the ``c2t`` command line.

    Args:
        argv: The arguments (without the program name); ``sys.argv[1:]`` by default.

    Returns:
        The exit code: 0 on success, 2 for a user error (bad option, name or file).
    """
    return run_parser(build_parser(), argv)


def run_parser(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse ``argv`` with a parser of ``handler`` subcommands and run the chosen one.

    The one place where C2T's command lines (``c2t``, and the reward layer's and the
    pipeline's stand-alone entry points) turn a user error into words: any
    :class:`~c2t_env.errors.C2TError` (env, reward layer or recipes) prints ``error: ...`` and
    gives exit code 2.

    Returns:
        The handler's exit code; 2 for a usage or user error or no command, 130 on Ctrl-C.
    """
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or an argparse usage error
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    if getattr(args, "command", None) is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.handler(args)
    except C2TError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
