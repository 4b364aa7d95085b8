"""How closely C2T's engine reproduces CityFlow, and LLMLight's published numbers.

Two tables, both from runs made here (CityFlow: the oracle build of ``c2t_env.oracle``):

1. **Same traffic**: every real flow under FixedTime and MaxPressure (the same controller code
   driving both engines), CityFlow's benchmark timing (30 s green, 3 s yellow through phase 0, no
   all-red, dt 1 s), lane changing off and on: ATT, finished vehicles, and how many vehicles sit on
   a different lane at 5 min, 30 min and 60 min (the sum over lanes of the count difference).
2. **LLMLight's protocol**: ``c2t_env.protocols``' ``llmlight`` run in C2T, LLMLight's own code
   replayed on CityFlow (``c2t_env.oracle.llmlight_cityflow``), and LLMLight's Table 2.

Writes ``benchmarks/results/cityflow_agreement.json``, appends a dated block to
``benchmarks/RESULTS.md`` and rewrites the README's agreement section between its markers (not
with ``--no-write``).

Usage:
    python benchmarks/cityflow_agreement.py              # everything (about 5 minutes here)
    python benchmarks/cityflow_agreement.py --quick      # jinan_1 only, nothing written
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path

from _common import append_block, run_meta, write_results

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
BEGIN, END = "<!-- cityflow-agreement:begin -->", "<!-- cityflow-agreement:end -->"
FLOWS = ("jinan_1", "jinan_2", "jinan_3", "hangzhou_1", "hangzhou_2", "newyork_16x3")
LLMLIGHT_FLOWS = ("jinan_1", "jinan_2", "jinan_3", "hangzhou_1", "hangzhou_2")
CONTROLLERS = ("fixedtime", "maxpressure")
SNAPSHOTS = (300.0, 1800.0, 3600.0)


def same_traffic(flows, progress) -> list[dict]:
    from c2t_env.oracle import compare

    rows = []
    for flow in flows:
        for lane_change in (False, True):
            for controller in CONTROLLERS:
                progress(f"{flow} {controller} lane_change={lane_change}")
                r = compare(flow, controller, lane_change=lane_change, snapshot_times=SNAPSHOTS)
                rows.append(
                    {
                        "flow": flow,
                        "controller": controller,
                        "lane_change": lane_change,
                        "att": r.ours.att,
                        "cityflow_att": r.cityflow.att,
                        "att_diff": r.att_diff,
                        "finished": r.ours.counts["finished"],
                        "cityflow_finished": r.cityflow.counts["finished"],
                        "finished_diff": r.finished_diff,
                        "lane_diff": {f"{t:g}": r.lane_count_diff(t) for t in SNAPSHOTS},
                        "on_lanes": {
                            f"{t:g}": int(r.cityflow.lane_counts[t].sum()) for t in SNAPSHOTS
                        },
                        "wall_s": r.ours.wall_s,
                        "cityflow_wall_s": r.cityflow.wall_s,
                    }
                )
    return rows


def llmlight(flows, progress) -> list[dict]:
    from c2t_env.engine import Engine
    from c2t_env.metrics import network_metrics
    from c2t_env.oracle import LLMLIGHT_TABLE2, llmlight_cityflow
    from c2t_env.protocols import get_protocol, run_protocol
    from c2t_env.scenarios import get_scenario

    protocol = get_protocol("llmlight")
    rows = []
    for flow in flows:
        for controller in CONTROLLERS:
            progress(f"LLMLight protocol {flow} {controller}")
            engine = Engine(get_scenario(flow), timing=protocol.timing, lane_change=True)
            recorder = protocol.recorder(engine)
            start = time.perf_counter()
            run_protocol(engine, protocol.controller(controller), protocol, 3600, recorder)
            wall = time.perf_counter() - start
            ours = network_metrics(engine, recorder)
            start = time.perf_counter()
            replay = llmlight_cityflow(flow, controller)
            replay_wall = time.perf_counter() - start
            published = LLMLIGHT_TABLE2.get((flow, controller))
            rows.append(
                {
                    "flow": flow,
                    "controller": controller,
                    "c2t": {k: ours[k] for k in ("llm_att", "aql", "awt")},
                    "cityflow_replay": replay,
                    "published": dict(zip(("llm_att", "aql", "awt"), published, strict=True))
                    if published
                    else None,
                    "wall_s": wall,
                    "replay_wall_s": replay_wall,
                }
            )
    return rows


def _pct(x: float) -> str:
    return f"{100 * x:+.2f} %"


def tables(traffic: list[dict], protocol: list[dict]) -> list[list[str]]:
    t1 = [
        "| flow | controller | lane change | C2T ATT s | CityFlow ATT s | ATT diff | C2T finished "
        "| CityFlow finished | vehicles on another lane at 5 / 30 / 60 min |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in traffic:
        lanes = " / ".join(
            f"{r['lane_diff'][k]} of {r['on_lanes'][k]}" for k in ("300", "1800", "3600")
        )
        t1.append(
            f"| {r['flow']} | {r['controller']} | {'on' if r['lane_change'] else 'off'} "
            f"| {r['att']:.2f} | {r['cityflow_att']:.2f} | {_pct(r['att_diff'])} "
            f"| {r['finished']} | {r['cityflow_finished']} | {lanes} |"
        )
    t2 = [
        "| flow | controller | C2T ATT / AQL / AWT | LLMLight's code on CityFlow | "
        "LLMLight Table 2 | C2T vs published ATT |",
        "|---|---|---|---|---|---|",
    ]
    for r in protocol:
        c, p = r["c2t"], r["published"]
        rp = r["cityflow_replay"]
        fmt = "{llm_att:.2f} / {aql:.2f} / {awt:.2f}"
        t2.append(
            f"| {r['flow']} | {r['controller']} | {fmt.format(**c)} | {fmt.format(**rp)} "
            f"| {fmt.format(**p) if p else '-'} "
            f"| {_pct(c['llm_att'] / p['llm_att'] - 1) if p else '-'} |"
        )
    return [t1, t2]


def update_readme(text_tables: list[list[str]], meta: dict) -> None:
    readme = README.read_text()
    if BEGIN not in readme or END not in readme:
        print(f"README has no {BEGIN} ... {END} section; not updated", file=sys.stderr)
        return
    body = (
        f"{BEGIN}\n"
        f"Measured {meta['date'][:10]} at commit `{meta['commit']}` by "
        "`python benchmarks/cityflow_agreement.py` (CityFlow at 81ee0f4, thread_num 1).\n\n"
        + "\n".join(text_tables[0])
        + "\n\nLLMLight's evaluation protocol (`c2t simulate --protocol llmlight`; ATT s / AQL "
        "veh / AWT s):\n\n" + "\n".join(text_tables[1]) + f"\n{END}"
    )
    README.write_text(re.sub(re.escape(BEGIN) + ".*?" + re.escape(END), body, readme, flags=re.S))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="C2T against CityFlow on the real flows, and against LLMLight's Table 2.",
        epilog="examples:\n  python benchmarks/cityflow_agreement.py\n"
        "  python benchmarks/cityflow_agreement.py --quick\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--quick", action="store_true", help="jinan_1 only, nothing written")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    if not os.environ.get("C2T_DATA_DIR"):
        parser.error("set C2T_DATA_DIR to the real datasets' folder (see the README)")
    from c2t_env.oracle import install_cityflow

    install_cityflow()
    flows = ("jinan_1",) if args.quick else FLOWS
    llm_flows = ("jinan_1",) if args.quick else LLMLIGHT_FLOWS

    def progress(msg: str) -> None:
        print(f"... {msg}", file=sys.stderr, flush=True)

    traffic = same_traffic(flows, progress)
    protocol = llmlight(llm_flows, progress)
    text = tables(traffic, protocol)
    print("\n".join(text[0]) + "\n\n" + "\n".join(text[1]))
    if args.quick or args.no_write:
        return 0
    meta = run_meta(cityflow="81ee0f4, thread_num 1")
    write_results("cityflow_agreement", meta, [*traffic, *protocol])
    append_block("cityflow_agreement", meta, text)
    update_readme(text, meta)
    print("wrote benchmarks/results/cityflow_agreement.json, RESULTS.md and the README section")
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # CityFlow's engines are never destroyed (c2t_env.oracle): skip finalisation
