"""``c2t replay``: record an episode (a controller or a trained policy), show it in the
browser, export it in CityFlow's replay format.

* ``c2t replay record --scenario NAME --controller NAME --out RUN.c2treplay`` records a classic
  controller; ``c2t replay record --policy CHECKPOINT --out RUN.c2treplay`` records the
  deterministic (argmax) policy of a recipe checkpoint (``recipes/mappo.py``'s
  ``checkpoint.pt``) on the env its config describes, as ``evaluate_policy`` runs it. Every
  decision's record gets its caption (``c2t_reward.observe.captions``, the ``full`` variant);
  with a policy trained under a reward wrapper (``reward=c2t``, or ``ext`` normalised) it also
  gets the wrapper's streams (``c2t/r_ext``, ``c2t/r_int``, ``c2t/mask``, ``c2t/reward``, ...)
  from the checkpoint's statistics, frozen.
* ``c2t replay serve RUN.c2treplay [OTHER.c2treplay]``: the viewer on 127.0.0.1.
* ``c2t replay export --cityflow RUN.c2treplay --out DIR``: CityFlow's roadnet and replay logs.

The file format, the recorder and the server are :mod:`c2t_env.replay`; this module adds only
what needs the recipes and the reward layer (``c2t_env`` imports neither). It is a
``c2t.commands`` entry point; ``python -m recipes.replay ...`` is the same command.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from c2t_env.replay.cli import (
    add_export_parser,
    add_record_arguments,
    add_serve_parser,
    record_controller,
    report,
)
from c2t_env.replay.format import ReplayError
from c2t_env.replay.record import TTC_THRESHOLD, Annotate, RecordResult, record_episode

_EPILOG = """\
examples:
  c2t replay record --scenario jinan_1 --controller maxpressure --out mp.c2treplay
  c2t replay record --policy outputs/run/checkpoint.pt --out mappo.c2treplay
  c2t replay serve mp.c2treplay mappo.c2treplay       # side by side, in sync
  c2t replay export --cityflow mp.c2treplay --out cityflow_replay/
"""


def caption_annotator(variant: str = "full") -> Annotate:
    """``annotate`` that adds each record's caption (``caption``)."""
    from c2t_reward.observe.captions import render_captions

    def annotate(signals: np.ndarray, records: np.ndarray, r_ext: np.ndarray) -> list[dict]:
        return [{"caption": c} for c in render_captions(records, variant)]

    return annotate


def stream_annotator(mix: Any, n_agents: int, variant: str = "full") -> Annotate:
    """``annotate`` that adds captions and the reward mix's streams (``streams``: its
    ``c2t/*`` values for the record, computed from the env reward and the record)."""
    captions = caption_annotator(variant)

    def annotate(signals: np.ndarray, records: np.ndarray, r_ext: np.ndarray) -> list[dict]:
        out = captions(signals, records, r_ext)
        table = mix.mix(np.asarray(r_ext, dtype=np.float64), records, signals.astype(np.int64))
        keys = tuple(mix.info_keys)
        for entry, row in zip(out, table, strict=True):
            entry["streams"] = {k: float(v) for k, v in zip(keys, row, strict=True)}
        return out

    if len(mix.tlc_agents) != n_agents:
        from recipes.mappo import RecipeError

        raise RecipeError(
            f"the checkpoint's reward has {len(mix.tlc_agents)} agents, the env {n_agents}"
        )
    return annotate


def record_policy(
    checkpoint: str | Path,
    out: str | Path,
    *,
    scenario: str | None = None,
    seconds: float | None = None,
    seed: int = 0,
    ttc_threshold: float = TTC_THRESHOLD,
) -> RecordResult:
    """Record one episode of a recipe checkpoint's policy (argmax actions).

    Args:
        checkpoint: A ``checkpoint.pt`` of ``recipes/mappo.py``.
        out: The replay to write.
        scenario: Another scenario than the checkpoint's (same number of signals).
        seconds: Episode length (default: the checkpoint's ``env.horizon``).
        seed: The env copy's seed.
        ttc_threshold: TTC (s) below which pairs are marked.

    Raises:
        ReplayError: No such file.
        RecipeError: Not a readable recipe checkpoint.
    """
    path = Path(checkpoint)
    if not path.is_file():  # before importing torch: a typo should not take seconds to report
        raise ReplayError(f"--policy: no checkpoint at {path}")
    from recipes.mappo import load_policy, make_vector_env, policy_actor

    loaded = load_policy(path, scenario=scenario, seconds=seconds, option="--policy")
    cfg, ckpt = loaded.cfg, loaded.ckpt
    vec = make_vector_env(cfg.env, seeds=[seed])
    if loaded.mix is not None:
        annotate = stream_annotator(loaded.mix, vec.n_agents)
    else:
        annotate = caption_annotator()
    act = policy_actor(loaded.policy)

    run = {
        "policy": str(path),
        "algo": cfg.algo.get("name", None),
        "reward": cfg.reward.name,
        "seed": seed,
        "iteration": ckpt.get("iteration"),
    }
    return record_episode(
        vec, out, act=act, run=run, annotate=annotate, ttc_threshold=ttc_threshold
    )


def cmd_record(args: argparse.Namespace) -> int:
    """``c2t replay record``."""
    if (args.controller is None) == (args.policy is None):
        raise ReplayError("give --controller NAME or --policy CHECKPOINT (one of the two)")
    if args.policy is not None:
        result = record_policy(
            args.policy,
            args.out,
            scenario=args.scenario,
            seconds=args.seconds,
            seed=args.seed,
            ttc_threshold=args.ttc,
        )
    else:
        result = record_controller(
            args.scenario or "grid_3x4",
            args.controller,
            args.out,
            seconds=3600.0 if args.seconds is None else args.seconds,
            seed=args.seed,
            ttc_threshold=args.ttc,
            annotate=caption_annotator(),
        )
    report(result)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``replay`` (``record``, ``serve``, ``export``) to the ``c2t`` command parser."""
    p = subparsers.add_parser(
        "replay",
        help="record an episode, show it in the browser, export it for CityFlow's frontend",
        description=__doc__,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = p.add_subparsers(dest="replay_command", metavar="SUBCOMMAND", required=True)
    rec = commands.add_parser(
        "record",
        help="record an episode of a controller or a trained policy",
        description="Run one episode and stream it to a .c2treplay file: vehicles per step, "
        "signals, queues, harsh brakes, red-light entries, low-TTC pairs, every decision's "
        "record with its caption, and the C2T reward's streams for a policy trained with a "
        "reward wrapper.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_record_arguments(rec)
    rec.add_argument(
        "--policy",
        metavar="CHECKPOINT",
        help="a recipes/mappo.py checkpoint.pt: record its argmax policy on its own env "
        "(instead of --controller)",
    )
    rec.set_defaults(handler=cmd_record)
    add_serve_parser(commands)
    add_export_parser(commands)


def main(argv: list[str] | None = None) -> int:
    """``python -m recipes.replay``: the same as ``c2t replay``."""
    from c2t_env.cli import run_parser

    parser = argparse.ArgumentParser(prog="c2t")
    register(parser.add_subparsers(dest="command", required=True))
    return run_parser(parser, ["replay", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    raise SystemExit(main())
