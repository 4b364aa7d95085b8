"""Benchmark: collection throughput with Ray workers (``algo.collector=ray``) against the local
collector, in the same run.

Frames (env steps of one copy, summed over the copies) per second of collection: each case
collects ``--batches`` timed batches after a warm-up batch (numba's disk cache, torch's first
calls, the actors' start), with the recipe's policy. A Ray batch is one synchronous round: every
worker collects its share, the learner concatenates them, then broadcasts the weights to every
worker (``update_policy_weights_``, acknowledged), so the figure includes the broadcast.

Weak scaling: every worker holds ``--num-envs`` copies and collects one episode of each per
batch, so the batch grows with the workers (``local`` and ``ray`` with 1 worker collect the same
batch). A local Ray instance on 127.0.0.1 is started per case with one CPU per worker, and
stopped after it.

Writes ``benchmarks/results/collect_scale.json`` and a block in ``benchmarks/RESULTS.md``.

Usage: python benchmarks/collect_scale.py [--scenario grid_3x4] [--workers 1 2] [--num-envs 8]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

from _common import append_block, run_meta, write_results


def compose_cfg(scenario: str, collector: str, workers: int, num_envs: int):
    """The recipe config of one case (one episode per copy per batch)."""
    from recipes.config import compose_config

    return compose_config(
        [
            f"env={scenario}",
            f"env.num_envs={num_envs}",
            f"algo.collector={collector}",
            f"ray.num_workers={workers}",
            "algo.sample_size=1",  # rounded up to one episode of every copy
            "logger.progress=false",
        ]
    )


def collection_speed(cfg, batches: int) -> tuple[list[float], float, int]:
    """Frames/s of ``batches`` batches after a warm-up one, the seconds until the warm-up batch
    was in (the workers' start included) and the frames per batch."""
    import torch

    from recipes.collectors import make_collector
    from recipes.mappo import batch_frames, make_env, make_policy, seed_everything

    torch.set_num_threads(int(cfg.experiment.threads))
    seed_everything(0)
    frames = batch_frames(cfg)
    total = frames * (batches + 1)
    t_start = time.perf_counter()
    env, wrapper = make_env(cfg, seed=0, total_frames=total)
    policy = make_policy(env, cfg.algo)
    collector, _ = make_collector(
        cfg, env, policy, frames_per_batch=frames, total_frames=total, wrapper=wrapper
    )
    try:
        it = iter(collector)
        next(it)
        collector.update_policy_weights_()
        startup = time.perf_counter() - t_start
        speeds = []
        for _ in range(batches):
            t0 = time.perf_counter()
            batch = next(it)
            collector.update_policy_weights_()
            speeds.append(batch.numel() / (time.perf_counter() - t0))
    finally:
        collector.shutdown()
    return speeds, startup, frames


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenario", default="grid_3x4", help="scenario (default grid_3x4)")
    parser.add_argument(
        "--workers", nargs="+", type=int, default=[1, 2], help="Ray workers of each case"
    )
    parser.add_argument("--num-envs", type=int, default=8, help="env copies per worker")
    parser.add_argument("--batches", type=int, default=4, help="timed batches per case")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")

    meta = run_meta(scenario=args.scenario, num_envs=args.num_envs)
    cases = [("local", 1)] + [("ray", w) for w in args.workers]
    rows = []
    for collector, workers in cases:
        cfg = compose_cfg(args.scenario, collector, workers, args.num_envs)
        speeds, startup, frames = collection_speed(cfg, args.batches)
        row = {
            "collector": collector,
            "workers": workers,
            "num_envs_per_worker": args.num_envs,
            "frames_per_batch": frames,
            "collection_fps": statistics.median(speeds),
            "collection_fps_all": speeds,
            "startup_s": startup,
        }
        rows.append(row)
        if not args.no_write:  # after every case: a killed run keeps what it measured
            write_results("collect_scale", meta, rows)
        print(
            f"{collector:5s} workers={workers}  frames/batch {frames:5d}  collection "
            f"{row['collection_fps']:7.0f} frames/s  (start + first batch {startup:5.1f} s)",
            flush=True,
        )
    if args.no_write:
        return 0
    path = write_results("collect_scale", meta, rows)
    local = rows[0]["collection_fps"]
    table = [
        "| collector | workers | frames/batch | collection frames/s (median) | vs local | "
        "start + first batch (s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        table.append(
            f"| {r['collector']} | {r['workers']} | {r['frames_per_batch']} | "
            f"{r['collection_fps']:.0f} | {r['collection_fps'] / local:.2f}× | "
            f"{r['startup_s']:.1f} |"
        )
    append_block(
        "collect_scale",
        meta,
        [table],
        note=f"{args.scenario}, {args.num_envs} copies per worker, {args.batches} timed batches",
    )
    print(f"wrote {path} and appended to benchmarks/RESULTS.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
