"""Diagnostics of the C2T reward on one network: what its labels teach, what its policies hold.

A C2T reward can pay a policy for the wrong thing on a network whose normal traffic trips the
safety thresholds (New York 16x3 at the paper budget: README, "Results at the paper budget").
This script measures the two ways it happens, from files the pipeline and the recipes write:

1. **records** (the scorer's collected observations, ``--buffer``): the share of decisions with
   no closing vehicle pair (TTC P10 ``none``) and with TTC P10 under ``--ttc`` (the mask's
   threshold): how often the unsafe penalty is due under the rule-based controllers. With
   ``--scorer``, also the mean and 95th percentile of r_phi over them: the scores of the states
   the scorer was fitted on, to hold a policy's mean r_phi against.
2. **labels** (a label set over that buffer, ``--labels``): each decisive label re-judged by the
   rubric (``--judge-option`` as in ``c2t label``) to tell which rule decided it: its safety
   gate or its weighted cost. For the gate's labels, the share whose winner has no closing pair
   or the longer queue: how much the scorer learns that standing traffic is good.
3. **policies** (``--checkpoint``, recipe ``checkpoint.pt`` files, beside ``--controller``):
   one evaluation episode each on the checkpoint's scenario; at the acting agents' decisions,
   the stopped vehicles per intersection, the shares with no closing pair and with TTC P10
   under ``--ttc``, and (with ``--scorer``) the mean r_phi, overall and split by whether a pair
   is closing: whether a policy holds traffic, and whether r_phi pays for it.
4. **calibration** (``--calibrate-to``, another network's buffer): the TTC threshold under which
   the same share of this network's closing-pair decisions falls as under ``--ttc`` on that
   network (New York's at Jinan 1's 1.5 s: 1.215 s). A threshold fitted to each network's own
   traffic, for ``reward.ttc_min`` and the rubric's ``ttc_threshold``.

It prints a table per item, writes ``benchmarks/results/reward_diagnostics_<name>.json`` (or
``--results``) and, unless ``--no-write``, a dated block in ``benchmarks/RESULTS.md``.

Usage:
    python benchmarks/reward_diagnostics.py --buffer <cache>/collect-K/buffer.npz \\
        --labels <cache>/label-K/labels.npz --scorer <cache>/scorer-K/scorer.pt \\
        --checkpoint runs/ext/checkpoint.pt runs/c2t/checkpoint.pt --name newyork_16x3
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from _common import append_block, run_meta, write_results  # noqa: E402


def record_shares(records: np.ndarray, ttc: float) -> dict[str, float]:
    """Shares of ``records`` with no closing pair (TTC P10 NaN) and with TTC P10 < ``ttc``."""
    t = np.asarray(records["ttc_p10"], dtype=np.float64)
    n = max(len(t), 1)
    return {
        "decisions": len(t),
        "no_closing_pair": float(np.isnan(t).sum() / n),
        "ttc_below": float((t < ttc).sum() / n),
    }


def _closing_ttc(records: np.ndarray) -> np.ndarray:
    """The TTC P10 of ``records``' decisions with a closing vehicle pair (the finite ones)."""
    ttc = np.asarray(records["ttc_p10"], dtype=np.float64)
    return ttc[~np.isnan(ttc)]


def _scores(scorer, records: np.ndarray) -> np.ndarray:
    """r_phi of each record, as float64."""
    return np.asarray(scorer.score(records), dtype=np.float64)


def calibrated_ttc(records: np.ndarray, reference: np.ndarray, ttc: float) -> dict[str, float]:
    """The TTC threshold ``t`` of ``records`` at the share ``s`` of ``reference``'s closing-pair
    decisions (finite TTC P10) under ``ttc``: the share of ``records``' own closing-pair
    decisions under ``t`` is at most ``s``, and with those at ``t`` more than ``s``."""
    ref, own = _closing_ttc(reference), np.sort(_closing_ttc(records))
    if not len(ref) or not len(own):
        raise SystemExit("error: --calibrate-to: a buffer without one closing vehicle pair")
    ref_share = float((ref < ttc).mean())
    t = own[min(int(np.floor(ref_share * len(own))), len(own) - 1)]
    return {"reference_share": ref_share, "ttc": float(t), "share": float((own < t).mean())}


def label_reasons(buffer, labels, judge, prompt: str) -> dict[str, float]:
    """Which rule of ``judge`` (a rubric) decides each decisive label of ``labels``, and what the
    safety gate's winners look like (no closing pair; the longer total queue)."""
    caps, rec = buffer.captions, buffer.records
    gate = gate_none = gate_longer = agree = 0
    for a, b, lab in zip(
        labels.a_idx.tolist(), labels.b_idx.tolist(), labels.label.tolist(), strict=True
    ):
        comp = judge.compare(prompt, str(caps[a]), str(caps[b]))
        agree += comp.verdict == lab
        if comp.stage != "safety":
            continue
        win, lose = (a, b) if lab == 1 else (b, a)
        gate += 1
        gate_none += bool(np.isnan(rec["ttc_p10"][win]))
        gate_longer += bool(rec["queue"][win].sum() > rec["queue"][lose].sum())
    n = max(len(labels.a_idx), 1)
    return {
        "decisive": len(labels.a_idx),
        "rubric_agrees": agree / n,
        "gate_decided": gate / n,
        "gate_winner_no_closing_pair": gate_none / max(gate, 1),
        "gate_winner_longer_queue": gate_longer / max(gate, 1),
    }


def episode_records(cfg, act=None, controller: str | None = None, seed: int = 0):
    """One episode on ``cfg.env`` (a policy's ``act`` or a rule-based ``controller``): the
    acting agents' records at every decision, and the episode's ATT."""
    from c2t_env.protocols import get_protocol
    from recipes.mappo import EpisodeSeries, make_vector_env

    vec = make_vector_env(cfg.env, seeds=[seed])
    series = EpisodeSeries(vec, cfg)  # it keeps the acting agents' records of every step
    if act is None:
        proto = get_protocol(cfg.env.protocol)
        metrics = vec.run_controllers([proto.controller(controller)], series)
    else:
        metrics = vec.run_episodes(act, series)
    return series.records(), float(metrics[0]["att"])


def policy_row(name: str, records: np.ndarray, att: float, ttc: float, scorer=None) -> dict:
    """The states a controller holds (see the module doc, item 3)."""
    row: dict[str, Any] = {"run": name, "att": att}
    row["stopped_per_intersection"] = float(records["queue"].sum(axis=-1).mean())
    row.update(record_shares(records, ttc))
    if scorer is not None:
        score = _scores(scorer, records)
        none = np.isnan(records["ttc_p10"])
        row["r_phi"] = float(score.mean())
        row["r_phi_no_closing_pair"] = float(score[none].mean()) if none.any() else math.nan
        row["r_phi_closing_pair"] = float(score[~none].mean()) if (~none).any() else math.nan
    return row


def _f(v: Any, digits: int = 3) -> str:
    if isinstance(v, float):
        return "n/a" if math.isnan(v) else f"{v:.{digits}f}"
    return str(v)


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(_f(c) for c in r) + " |" for r in rows),
    ]


def run(args: argparse.Namespace) -> dict:
    """Measure what the options ask for; returns the JSON payload."""
    from c2t_reward.cli.reward import parse_judge_options
    from c2t_reward.distil.scorer import Scorer
    from c2t_reward.observe.buffer import ObservationBuffer
    from c2t_reward.prefer.judges.rubric import RubricJudge
    from c2t_reward.prefer.labels import LabelSet
    from c2t_reward.prefer.prompts import load_prompt
    from recipes.mappo import load_policy, policy_actor

    out: dict[str, Any] = {}
    tables: list[list[str]] = []
    buffer = ObservationBuffer.load(args.buffer) if args.buffer else None
    scorer = Scorer.load(args.scorer) if args.scorer else None
    if buffer is not None:
        out["records"] = record_shares(buffer.records, args.ttc)
        r = out["records"]
        header = ["records", "decisions", "no closing pair", f"TTC P10 < {args.ttc:g} s"]
        cells = [
            Path(args.buffer).parent.name,
            r["decisions"],
            r["no_closing_pair"],
            r["ttc_below"],
        ]
        if scorer is not None:  # the range of r_phi on the states it was fitted on
            score = _scores(scorer, buffer.records)
            r["r_phi"], r["r_phi_p95"] = float(score.mean()), float(np.quantile(score, 0.95))
            header += ["r_phi", "r_phi P95"]
            cells += [r["r_phi"], r["r_phi_p95"]]
        tables.append(_table(header, [cells]))
    if args.calibrate_to:
        if buffer is None:
            raise SystemExit("error: --calibrate-to needs --buffer (the network to calibrate)")
        ref = ObservationBuffer.load(args.calibrate_to)
        out["calibration"] = {"reference": str(args.calibrate_to)}
        out["calibration"].update(calibrated_ttc(buffer.records, ref.records, args.ttc))
        c = out["calibration"]
        tables.append(
            _table(
                ["calibrated to", f"its share under {args.ttc:g} s", "TTC threshold (s)", "share"],
                [[Path(args.calibrate_to).parent.name, c["reference_share"], c["ttc"], c["share"]]],
            )
        )
    if args.labels:
        if buffer is None:
            raise SystemExit("error: --labels needs --buffer (the buffer the labels index)")
        labels = LabelSet.load(args.labels)
        judge = RubricJudge(**parse_judge_options(args.judge_option))
        prompt = load_prompt(labels.metadata.get("prompt", "default")).text
        out["labels"] = {"model_id": judge.model_id, **label_reasons(buffer, labels, judge, prompt)}
        r = out["labels"]
        tables.append(
            _table(
                [
                    "labels",
                    "decisive",
                    "rubric agrees",
                    "gate decided",
                    "gate winner: no closing pair",
                    "gate winner: longer queue",
                ],
                [
                    [
                        Path(args.labels).parent.name,
                        r["decisive"],
                        r["rubric_agrees"],
                        r["gate_decided"],
                        r["gate_winner_no_closing_pair"],
                        r["gate_winner_longer_queue"],
                    ]
                ],
            )
        )
    rows = []
    loaded = [
        load_policy(c, seconds=args.seconds, option="--checkpoint", with_mix=False)
        for c in args.checkpoint or []
    ]
    if loaded and args.controller:
        recs, att = episode_records(loaded[0].cfg, controller=args.controller, seed=args.seed)
        rows.append(policy_row(args.controller, recs, att, args.ttc, scorer))
    names = args.names or [None] * len(loaded)
    if len(names) != len(loaded):
        raise SystemExit(f"error: --names: {len(names)} names for {len(loaded)} --checkpoint files")
    for path, lp, given in zip(args.checkpoint or [], loaded, names, strict=True):
        recs, att = episode_records(lp.cfg, act=policy_actor(lp.policy), seed=args.seed)
        name = given or f"{Path(path).parent.name} ({lp.cfg.reward.name})"
        rows.append(policy_row(name, recs, att, args.ttc, scorer))
    if rows:
        out["policies"] = rows
        keys = ["att", "stopped_per_intersection", "no_closing_pair", "ttc_below"]
        if scorer is not None:
            keys += ["r_phi", "r_phi_no_closing_pair", "r_phi_closing_pair"]
        tables.append(_table(["run", *keys], [[r["run"], *(r[k] for k in keys)] for r in rows]))
    for t in tables:
        print("\n".join(t) + "\n")
    meta = run_meta(benchmark="reward_diagnostics", name=args.name, ttc=args.ttc, seed=args.seed)
    if args.results:
        Path(args.results).write_text(json.dumps({**meta, "rows": [out]}, indent=2, default=str))
    else:
        write_results(f"reward_diagnostics_{args.name}", meta, [out])
    if not args.no_write:
        append_block(f"reward_diagnostics {args.name}", meta, tables, " ".join(sys.argv[1:]))
    return out


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring)."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--buffer", help="an observation buffer (.npz) of `c2t collect`")
    parser.add_argument("--labels", help="a label set (.npz) over --buffer, of `c2t label`")
    parser.add_argument(
        "--judge-option",
        action="append",
        metavar="KEY=VALUE",
        help="the rubric's options, as `c2t label --judge-option` (default: its defaults)",
    )
    parser.add_argument(
        "--calibrate-to",
        metavar="BUFFER",
        help="another network's buffer: the TTC threshold of --buffer with that network's share "
        "of closing-pair decisions under --ttc",
    )
    parser.add_argument("--checkpoint", nargs="+", help="recipe checkpoint.pt files")
    parser.add_argument(
        "--names", nargs="+", help="a row name per --checkpoint (default: folder (reward))"
    )
    parser.add_argument("--scorer", help="a scorer (.pt) to score the policies' records")
    parser.add_argument(
        "--controller",
        default="maxpressure",
        help="a rule-based controller run beside the checkpoints (default maxpressure; '' none)",
    )
    parser.add_argument("--seconds", type=float, help="episode length (default: checkpoint's)")
    parser.add_argument("--seed", type=int, default=0, help="the episodes' env seed (default 0)")
    parser.add_argument("--ttc", type=float, default=1.5, help="TTC threshold in s (the mask's)")
    parser.add_argument("--name", default="run", help="results file suffix (e.g. the scenario)")
    parser.add_argument(
        "--results",
        help="the JSON file (default benchmarks/results/reward_diagnostics_<name>.json)",
    )
    parser.add_argument("--no-write", action="store_true", help="no RESULTS.md block")
    args = parser.parse_args(argv)
    if not (args.buffer or args.checkpoint):
        parser.error("give --buffer (and --labels) and/or --checkpoint")
    from c2t_env.errors import C2TError

    try:
        run(args)
    except C2TError as exc:
        parser.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
