"""The reward layer's commands: ``c2t collect`` and ``c2t label``.

:func:`register` adds them to the main ``c2t`` parser (``c2t_env.cli`` discovers it through an
entry point); ``python -m c2t_reward.cli.reward ...`` runs them on their own through :func:`main`.

* ``c2t collect``: roll out a controller on a scenario and write the observation buffer (.npz).
* ``c2t label``: sample caption pairs from a buffer, label them with a judge under a prompt
  through the SQLite label store (resumable), print a summary and write the label set (.npz);
  ``--shard K/N`` labels one shard of the pairs (N labellers split the work).
* ``c2t merge-labels``: merge label stores (e.g. one per shard) into a new one.

Errors a user can cause print ``error: <message>`` on stderr and exit with code 2, without a
traceback. Heavy modules are imported inside the command functions.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

#: Judges ``c2t label`` knows by name (the LLM ones come from
#: ``c2t_reward.prefer.judges.make_judge``).
JUDGE_CHOICES: tuple[str, ...] = ("rubric", "llama_cpp", "openai")


def _console() -> Any:
    from rich.console import Console

    return Console()


# ----------------------------------------------------------------------------------- collect
def cmd_collect(args: argparse.Namespace) -> int:
    """``c2t collect``: roll out episodes and write the observation buffer."""
    from c2t_reward.observe.collect import collect

    start = time.perf_counter()
    buffer = collect(
        args.scenario,
        args.controller,
        episodes=args.episodes,
        seed=args.seed,
        seconds=args.seconds,
        dt=args.dt,
        env_options={
            "decision": args.decision,
            "delta_time": args.delta_time,
            "protocol": args.protocol,
        },
        progress=not args.quiet,
    )
    wall = time.perf_counter() - start
    path = buffer.save(args.out)
    from rich.table import Table

    table = Table(title=f"observation buffer {path}", show_header=False)
    meta = buffer.metadata
    for key, value in (
        ("scenario", meta["scenario"]),
        ("controller", meta["controller"]),
        ("episodes", meta["episodes"]),
        ("seconds per episode", f"{meta['seconds']:g}"),
        ("seeds", ", ".join(map(str, meta["seeds"]))),
        ("decisions", f"{args.decision}, every {args.delta_time:g} s of green"),
        ("signals", meta["n_signals"]),
        ("records", len(buffer)),
        ("caption schema", f"{meta['schema_version']} ({meta['schema_hash']})"),
        ("wall time", f"{wall:.2f} s"),
    ):
        table.add_row(key, str(value))
    _console().print(table)
    return 0


# ------------------------------------------------------------------------------------- label
def make_judge_by_name(name: str, **options: Any) -> Any:
    """The judge called ``name``.

    The registry ``c2t_reward.prefer.judges.make_judge`` (with the LLM judges ``llama_cpp`` and
    ``openai``) is used when it can be imported; without it only ``rubric`` is available.
    """
    try:
        from c2t_reward.prefer.judges import make_judge
    except ImportError:
        make_judge = None
    if make_judge is not None:
        from c2t_reward.records import RewardError

        try:
            return make_judge(name, **options)
        except RewardError:
            raise
        except (ValueError, TypeError) as exc:
            # the registry's errors are ValueErrors; a TypeError is an option the judge lacks
            raise RewardError(f"judge {name!r}: {exc}") from None
    # >>> fallback without the judge registry: only the rubric judge
    from c2t_reward.prefer.judges.rubric import RubricJudge
    from c2t_reward.records import RewardError

    if name != "rubric":
        raise RewardError(
            f"judge {name!r} needs c2t_reward.prefer.judges.make_judge, which cannot be imported; "
            "use --judge rubric"
        )
    return RubricJudge(**options)


def parse_judge_options(items: list[str] | None) -> dict[str, Any]:
    """``KEY=VALUE`` strings as judge keyword arguments (a VALUE that parses as JSON is used
    parsed: ``margin=0.2`` gives a float, ``model=x.gguf`` a string).

    Raises:
        RewardError: An item has no ``=``.
    """
    import json

    from c2t_reward.records import RewardError

    options: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise RewardError(f"--judge-option: expected KEY=VALUE, got {item!r}")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def _fmt(value: float, percent: bool = False) -> str:
    if value != value:  # NaN
        return "n/a"
    return f"{100 * value:.1f} %" if percent else f"{value:g}"


def default_labelset_path(
    db: str | Path, prompt: str, judge: str, shard: tuple[int, int] | None = None
) -> Path:
    """Where ``c2t label`` writes the label set: next to the db, named by prompt and judge
    (and shard, ``...shard0of4.labelset.npz``, so shards sharing a store do not collide)."""
    db = Path(db)
    prompt_stem = Path(prompt).stem
    part = "" if shard is None else f".shard{shard[0]}of{shard[1]}"
    return db.with_name(f"{db.stem}.{prompt_stem}.{judge}{part}.labelset.npz")


def cmd_label(args: argparse.Namespace) -> int:
    """``c2t label``: sample pairs, label them through the store, summarise, save the set."""
    from c2t_reward.observe.buffer import ObservationBuffer
    from c2t_reward.prefer.labels import LabelStore, label_pairs, parse_shard
    from c2t_reward.prefer.pairs import PairConfig, sample_pairs
    from c2t_reward.prefer.prompts import load_prompt
    from c2t_reward.records import RewardError

    for export in args.export or []:  # checked before any work is done
        if not export.endswith((".parquet", ".csv")):
            raise RewardError(f"--export {export}: expected a .parquet or .csv file name")
    shard = parse_shard(args.shard) if args.shard else None
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    buffer = ObservationBuffer.load(args.buffer)
    prompt = load_prompt(args.prompt)
    config = PairConfig(
        alpha=args.alpha,
        beta=args.beta,
        gamma=args.gamma,
        delta1=args.delta1,
        delta2=args.delta2,
        max_candidates=args.max_candidates,
    )
    # >>> LLM judges (llama_cpp, openai): their settings (model path, server URL, ...) come as
    # --judge-option KEY=VALUE and go to c2t_reward.prefer.judges.make_judge(name, **options).
    judge_options = parse_judge_options(args.judge_option)
    if args.judge == "rubric" and args.judge_sleep:
        judge_options["sleep_s"] = args.judge_sleep  # test-only: play a slow judge
    judge = make_judge_by_name(args.judge, **judge_options)
    timings["load"] = time.perf_counter() - t0

    try:
        t0 = time.perf_counter()
        pairs = sample_pairs(buffer, args.pairs, config, seed=args.seed)
        timings["pairs"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        with LabelStore(args.db) as store:
            labels = label_pairs(
                buffer,
                pairs,
                judge,
                prompt,
                store,
                both_orders=not args.one_order,
                progress=not args.quiet,
                batch_size=args.batch_size,
                shard=shard,
            )
        timings["label"] = time.perf_counter() - t0
    finally:
        judge.close()
    out = (
        Path(args.out)
        if args.out
        else default_labelset_path(args.db, args.prompt, args.judge, shard)
    )
    labels.save(out)
    if args.export:
        with LabelStore(args.db) as store:
            for export in args.export:
                if export.endswith(".parquet"):
                    store.export_parquet(export)
                else:
                    store.export_csv(export)

    stats = labels.stats
    assert stats is not None
    tp = labels.metadata["throughput"]
    from rich.table import Table

    table = Table(title=f"labels: judge {stats.judge}, prompt {stats.prompt}", show_header=False)
    table.add_column("quantity")
    table.add_column("value", overflow="fold")
    for key, value in (
        ("records", str(len(buffer))),
        ("shard", args.shard or "all pairs"),
        ("pairs", str(stats.pairs)),
        ("same-junction time-shift pairs", f"{int(pairs.window.sum())}"),
        ("questions (both orders)" if stats.both_orders else "questions", str(stats.questions)),
        ("asked now / from the store", f"{stats.asked} / {stats.cached}"),
        ("decisive labels", str(stats.decisive)),
        ("decisive rate", _fmt(stats.decisive_rate, True)),
        ("order agreement", _fmt(stats.order_agreement, True)),
        ("balance (share of 1, first order)", _fmt(stats.balance, True)),
        ("model id", stats.model_id),
        (
            "throughput",
            f"{tp['questions_asked']} asked in {tp['wall_s']:.2f} s "
            f"({tp['labels_per_s']:.2f} labels/s), {tp['calls']} judge calls",
        ),
        (
            "tokens in / out",
            f"{tp['prompt_tokens']} / {tp['completion_tokens']}"
            if tp["usage_reported"]
            else "n/a (the judge reports no usage)",
        ),
        ("label store", str(args.db)),
        ("label set", str(out)),
        (
            "wall time",
            f"load {timings['load']:.2f} s, pairs {timings['pairs']:.2f} s, "
            f"label {timings['label']:.2f} s",
        ),
    ):
        table.add_row(key, value)
    _console().print(table)
    return 0


def cmd_merge_labels(args: argparse.Namespace) -> int:
    """``c2t merge-labels``: merge label stores into a new one, duplicates resolved by key."""
    from c2t_reward.prefer.labels import LabelStore, merge_stores

    report = merge_stores(args.out, args.inputs, on_conflict=args.on_conflict)
    with LabelStore(args.out) as store:
        runs = store.runs()
    asked = sum(int(r.get("questions_asked", 0)) for r in runs)
    tokens_in = sum(int(r.get("prompt_tokens", 0)) for r in runs)
    tokens_out = sum(int(r.get("completion_tokens", 0)) for r in runs)
    calls = sum(int(r.get("calls", 0)) for r in runs)
    from rich.table import Table

    table = Table(title=f"merged label store {args.out}", show_header=False)
    table.add_column("quantity")
    table.add_column("value", overflow="fold")
    for key, value in (
        ("inputs", ", ".join(report["inputs"])),
        ("rows read", str(report["rows_read"])),
        ("labels written", str(report["labels"])),
        ("duplicates (same verdict) dropped", str(report["duplicates"])),
        (f"conflicting keys ({args.on_conflict})", str(report["conflicts"])),
        ("labelling runs", str(report["runs"])),
        ("questions asked / judge calls", f"{asked} / {calls}"),
        ("tokens in / out", f"{tokens_in} / {tokens_out}"),
    ):
        table.add_row(key, value)
    _console().print(table)
    return 0


# ------------------------------------------------------------------------------------ parser
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``collect``, ``label`` and ``merge-labels`` to the ``c2t`` command parser.

    Each command's function is stored as ``handler`` (``args.handler(args)`` returns the exit
    code and handles the reward layer's user errors itself).
    """
    col = subparsers.add_parser(
        "collect",
        help="roll out a controller and write an observation buffer of records and captions",
        description=(
            "Roll out episodes of a signal controller through the C2T env; at every decision "
            "point store each deciding signal's record (the one the reward wrapper scores: at "
            "the decision, before the new phase request) and its caption. Use the decision "
            "options of the env you will train on. Writes an .npz observation buffer."
        ),
    )
    col.add_argument("--scenario", default="grid_3x4", help="scenario name (default grid_3x4)")
    col.add_argument(
        "--controller",
        default="maxpressure",
        help="random, fixedtime or maxpressure (policy checkpoints come with the recipes)",
    )
    col.add_argument("--episodes", type=int, default=1, help="episodes to roll out (default 1)")
    col.add_argument("--seconds", type=float, default=3600.0, help="seconds per episode")
    col.add_argument("--seed", type=int, default=0, help="seed of episode 0 (episode k: seed+k)")
    col.add_argument("--dt", type=float, default=1.0, help="engine step in seconds (default 1)")
    col.add_argument(
        "--decision",
        choices=["fixed", "phase_switch"],
        default="fixed",
        help="decision points: every --delta-time s (fixed, the recipes' default) or at phase "
        "switches (phase_switch)",
    )
    col.add_argument(
        "--delta-time", type=float, default=30.0, help="green seconds between decisions (30)"
    )
    col.add_argument(
        "--protocol", default="default", help="evaluation protocol: default or llmlight"
    )
    col.add_argument("--out", default="buffer.npz", help="output file (default buffer.npz)")
    col.add_argument("--quiet", action="store_true", help="no progress bar")
    col.set_defaults(handler=cmd_collect)

    lab = subparsers.add_parser(
        "label",
        help="sample caption pairs from a buffer and label them with a judge",
        description=(
            "Sample caption pairs from an observation buffer (p_pair: congestion and safety "
            "contrasts, same-junction time shifts), ask a judge under a prompt, in both orders, "
            "through a resumable SQLite label store, and write the decisive labels as a label "
            "set (.npz) next to the store."
        ),
    )
    lab.add_argument("--buffer", required=True, help="observation buffer (.npz) from c2t collect")
    lab.add_argument("--pairs", type=int, default=2000, help="pairs to sample (default 2000)")
    lab.add_argument(
        "--judge",
        default="rubric",
        choices=JUDGE_CHOICES,
        help="judge: rubric (default, deterministic), llama_cpp or openai",
    )
    lab.add_argument(
        "--prompt",
        default="default",
        help="prompt name (default, efficiency, safety, energy) or file",
    )
    lab.add_argument("--db", default="labels.sqlite", help="label store (default labels.sqlite)")
    lab.add_argument("--out", default=None, help="label-set file (default: next to the db)")
    lab.add_argument("--seed", type=int, default=0, help="pair-sampling seed (default 0)")
    lab.add_argument("--alpha", type=float, default=1.0, help="weight of the congestion contrast")
    lab.add_argument("--beta", type=float, default=1.0, help="weight of the safety contrast")
    lab.add_argument("--gamma", type=float, default=1.0, help="weight of same-junction time shifts")
    lab.add_argument("--delta1", type=float, default=30.0, help="shortest time shift (s)")
    lab.add_argument("--delta2", type=float, default=120.0, help="longest time shift (s)")
    lab.add_argument(
        "--max-candidates",
        type=int,
        default=2_000_000,
        help="pairs enumerated exactly; larger buffers use a seeded candidate subsample",
    )
    lab.add_argument(
        "--judge-option",
        action="append",
        metavar="KEY=VALUE",
        help="a judge setting (repeatable), e.g. margin=0.2 or, for LLM judges, model=... url=...",
    )
    lab.add_argument(
        "--export",
        action="append",
        metavar="FILE",
        help="also export the whole label store to FILE (.parquet or .csv; repeatable)",
    )
    lab.add_argument(
        "--shard",
        metavar="K/N",
        default=None,
        help="label only shard K (0-based) of N of the sampled pairs (by a hash of the pair's "
        "captions): N labellers, each with its own K, split the work into one shared store or "
        "N stores joined by c2t merge-labels",
    )
    lab.add_argument("--one-order", action="store_true", help="ask each pair in one order only")
    lab.add_argument("--batch-size", type=int, default=32, help="questions per store commit")
    lab.add_argument("--quiet", action="store_true", help="no progress bar")
    # test-only: seconds the rubric judge sleeps per judgment (plays a slow judge)
    lab.add_argument("--judge-sleep", type=float, default=0.0, help=argparse.SUPPRESS)
    lab.set_defaults(handler=cmd_label)

    merge = subparsers.add_parser(
        "merge-labels",
        help="merge label stores (e.g. one per --shard) into a new store",
        description=(
            "Merge SQLite label stores into the new store OUT. Labels are keyed by the question "
            "and the judge configuration (prompt, judge, model and settings, caption schema): "
            "a key in several stores with the same verdict is kept once; a key with different "
            "verdicts is resolved by --on-conflict. The stores' run counters (calls, tokens, "
            "labels/s) are copied. Then `c2t label --db OUT` with the unsharded options writes "
            "the whole label set without asking again."
        ),
    )
    merge.add_argument("out", help="the merged store to create (must not exist)")
    merge.add_argument("inputs", nargs="+", help="the label stores to merge")
    merge.add_argument(
        "--on-conflict",
        choices=["first", "undecided", "error"],
        default="first",
        help="a key answered differently: keep the earliest answer (first, default), store it "
        "as undecided (0) or refuse to merge (error)",
    )
    merge.set_defaults(handler=cmd_merge_labels)


def build_parser() -> argparse.ArgumentParser:
    """A stand-alone parser with the reward layer's commands."""
    parser = argparse.ArgumentParser(
        prog="python -m c2t_reward.cli.reward",
        description="C2T reward layer: collect observation buffers and label caption pairs.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    register(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the reward layer's commands on their own.

    Args:
        argv: The arguments (without the program name); ``sys.argv[1:]`` by default.

    Returns:
        The exit code: 0 on success, 2 for a user error.
    """
    from c2t_env.cli import run_parser

    return run_parser(build_parser(), argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
