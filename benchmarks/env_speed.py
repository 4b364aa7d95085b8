"""Benchmark: one full episode through the PettingZoo API with random actions.

Wall time of ``reset()`` + every ``step()`` of a 1-hour episode (all Python overhead included:
observations, rewards, records, infos), and decisions per second (agent decisions = acting
agents summed over steps). Scenarios: grid_3x4, jinan_1 (if C2T_DATA_DIR has it), grid_28x7.
Both decision modes: ``fixed`` (every agent every 30 s: 120 decisions x agents) and
``phase_switch`` (the paper's protocol).

Writes benchmarks/results/env_speed.json and appends a row block to benchmarks/RESULTS.md.
Target (issue 3): a Jinan 1-hour episode (120 decisions x 12 agents) in at most 0.5 s.

Usage: python benchmarks/env_speed.py [--repeats 3] [--scenarios grid_3x4 jinan_1 grid_28x7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _common import append_block, run_meta, write_results


def run_episode(env, seed: int) -> tuple[float, int, int]:
    """Wall time, env steps and agent decisions of one random-action episode."""
    rng = np.random.default_rng(seed)
    n = {a: env.action_space(a).n for a in env.possible_agents}
    t0 = time.perf_counter()
    _, infos = env.reset(seed=seed)
    steps = 0
    decisions = len(env.agents)
    while env.agents:
        actions = {a: int(rng.integers(n[a])) for a in env.agents}
        _, _, _, _, infos = env.step(actions)
        steps += 1
        decisions += sum(int(i["acting"]) for i in infos.values())
    return time.perf_counter() - t0, steps, decisions


def main(argv: list[str] | None = None) -> int:
    import c2t_env
    from c2t_env.errors import C2TError

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--repeats", type=int, default=3, help="episodes per case (best and median)"
    )
    parser.add_argument("--scenarios", nargs="+", default=["grid_3x4", "jinan_1", "grid_28x7"])
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)

    rows = []
    for name in args.scenarios:
        for decision in ("fixed", "phase_switch"):
            try:
                env = c2t_env.parallel_env(name, decision=decision)
            except C2TError as exc:
                print(f"skip {name}: {exc}")
                break
            run_episode(env, seed=0)  # warm-up: numba compilation / cache load
            times, steps, decisions = [], 0, 0
            for r in range(args.repeats):
                wall, steps, decisions = run_episode(env, seed=r)
                times.append(wall)
            metrics = env.episode_metrics()
            row = {
                "scenario": name,
                "decision": decision,
                "agents": len(env.possible_agents),
                "env_steps": steps,
                "agent_decisions": decisions,
                "wall_best_s": min(times),
                "wall_median_s": statistics.median(times),
                "decisions_per_s": decisions / min(times),
                "vehicle_steps": metrics["vehicle_steps"],
                "att_s": metrics["att"],
            }
            rows.append(row)
            print(
                f"{name:10s} {decision:12s} agents {row['agents']:4d} steps {steps:4d} "
                f"decisions {decisions:6d} wall best {row['wall_best_s']:.3f} s median "
                f"{row['wall_median_s']:.3f} s  {row['decisions_per_s']:,.0f} decisions/s  "
                f"ATT {row['att_s']:.1f} s"
            )
    if args.no_write:
        return 0
    meta = run_meta()
    write_results("env_speed", meta, rows)
    table = [
        "| scenario | decision | agents | env steps | agent decisions | wall best (s) | "
        "wall median (s) | decisions/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        table.append(
            f"| {r['scenario']} | {r['decision']} | {r['agents']} | {r['env_steps']} | "
            f"{r['agent_decisions']} | {r['wall_best_s']:.3f} | {r['wall_median_s']:.3f} | "
            f"{r['decisions_per_s']:,.0f} |"
        )
    append_block("env_speed", meta, [table])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
