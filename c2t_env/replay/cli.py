"""The parts of ``c2t replay`` that need nothing beyond ``c2t_env``: recording a controller,
serving replays, exporting CityFlow's logs.

The command itself is registered by ``recipes/replay.py`` (a ``c2t.commands`` entry point),
which adds what needs the recipes and the reward layer: ``record --policy CHECKPOINT`` and the
captions and C2T reward streams of the records. This module gives it the argument groups and the
handlers it shares.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from c2t_env import limits
from c2t_env.replay.format import SUFFIX, ReplayError
from c2t_env.replay.record import TTC_THRESHOLD, Annotate, RecordResult, record_episode


def add_serve_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``serve`` to the ``c2t replay`` subcommands."""
    p = commands.add_parser(
        "serve",
        help="show replays in the browser (side by side, in sync)",
        description="Serve the replay viewer on 127.0.0.1 and print its address: the road "
        "network to scale, vehicles coloured by speed, signals by phase, queue bars, markers "
        "for harsh brakes, red-light entries and TTC below the threshold; a timeline with "
        "play/pause, scrubbing and speed; hover a signal for its caption and C2T streams. "
        "Everything the page loads comes from this server. Stop it with Ctrl-C.",
        epilog="example:\n  c2t replay serve mp.c2treplay mappo.c2treplay --port 8765\n"
        "then open http://127.0.0.1:8765/ (?step=N opens at step N)\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("replays", nargs="+", metavar="REPLAY", help=f"{SUFFIX} files (1 to 4)")
    p.add_argument(
        "--port", type=int, default=8765, help="port on 127.0.0.1, 0 for any (default: %(default)s)"
    )
    p.set_defaults(handler=cmd_serve)
    return p


def cmd_serve(args: argparse.Namespace) -> int:
    """``c2t replay serve``: serve until Ctrl-C."""
    from c2t_env.replay.server import ReplayServer

    if not 0 <= args.port <= 65535:
        raise ReplayError(f"--port must be 0 to 65535, got {args.port}")
    server = ReplayServer(args.replays, port=args.port)
    print(f"serving {len(args.replays)} replay(s) at {server.url}  (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0


def add_export_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``export`` to the ``c2t replay`` subcommands."""
    p = commands.add_parser(
        "export",
        help="write a replay in CityFlow's replay format (roadnet log + replay log)",
        description="Write CityFlow's roadnet log (roadnetLogFile.json) and replay log "
        "(replayLogFile.txt) of a replay into DIR, as CityFlow's engine writes them with "
        "saveReplay, so that CityFlow's own frontend plays a C2T run.",
        epilog="example:\n  c2t replay export --cityflow run.c2treplay --out cityflow_replay/\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--cityflow", required=True, metavar="REPLAY", help=f"the {SUFFIX} file to export"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write (created)")
    p.set_defaults(handler=cmd_export)
    return p


def cmd_export(args: argparse.Namespace) -> int:
    """``c2t replay export --cityflow``."""
    from c2t_env.replay.cityflow import export_cityflow

    for path in export_cityflow(args.cityflow, args.out):
        print(path)
    return 0


def add_record_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``c2t replay record`` that a controller run has (``--policy`` is the
    recipes')."""
    p.add_argument(
        "--scenario",
        metavar="NAME",
        help="scenario name (default: grid_3x4, or a --policy checkpoint's own)",
    )
    p.add_argument(
        "--controller",
        metavar="NAME",
        help="fixedtime, maxpressure, efficient_maxpressure, advanced_maxpressure or random",
    )
    p.add_argument("--out", required=True, metavar=f"RUN{SUFFIX}", help="the replay to write")
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="simulated seconds (default: 3600, or a --policy checkpoint's episode length)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help=f"env seed, 0 to {limits.MAX_SEED} (default: 0)"
    )
    p.add_argument(
        "--ttc",
        type=float,
        default=TTC_THRESHOLD,
        help="mark follower-leader pairs with a rear-end TTC below this, s (default: "
        "%(default)g, the safety mask's threshold)",
    )


def record_controller(
    scenario: str,
    controller: str,
    out: str | Path,
    *,
    seconds: float = 3600.0,
    seed: int = 0,
    ttc_threshold: float = TTC_THRESHOLD,
    annotate: Annotate | None = None,
    env_options: dict[str, Any] | None = None,
) -> RecordResult:
    """Record one episode of a classic controller on ``scenario`` (the env's protocol:
    phase-switch decisions, the paper's timing unless ``env_options`` say otherwise).

    Raises:
        C2TError: An unknown scenario or controller, or bad options (named).
    """
    from c2t_env.vector import VectorTrafficEnv

    limits.check_seed(seed, "--seed")
    options = {"horizon": float(seconds), **(env_options or {})}
    vec = VectorTrafficEnv(scenario, 1, seeds=[seed], **options)
    name = controller.lower()
    made = vec.settings.protocol.controller(name, **({"seed": seed} if name == "random" else {}))
    return record_episode(
        vec,
        out,
        controller=made,
        run={"controller": name, "seed": seed},
        annotate=annotate,
        ttc_threshold=ttc_threshold,
    )


def report(result: RecordResult) -> None:
    """Print what a recording wrote."""
    m = result.metrics
    print(
        f"{result.path}: {result.steps} steps, {result.decisions} decisions, "
        f"{result.bytes / 1e6:.2f} MB, {result.wall_s:.1f} s wall; ATT {m.get('att', 0):.1f} s",
        file=sys.stdout,
    )
