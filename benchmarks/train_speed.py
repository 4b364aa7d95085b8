"""Benchmark: training throughput of the MAPPO recipe, the batched native env against the
PettingZooWrapper path, in the same run.

Two figures per case, in frames (env steps of one copy, summed over the copies) per second:

* **collection**: the recipe's ``Collector`` with the recipe's policy (``algo.sample_size``
  frames per batch, batches after the first timed: the first compiles and warms up);
* **whole iterations**: ``recipes.mappo.train`` for ``--iterations`` iterations, its
  ``charts/SPS`` (collection + PPO update, evaluation left out) of every iteration but the first.

Paths: ``native`` (``c2t_env.torch_env.TrafficTorchEnv``, ``env.num_envs`` copies stepped by one
kernel call) for each ``--num-envs``, and ``pettingzoo`` (``PettingZooWrapper(C2TReward(
parallel_env))``, one copy, the path before the batched env). The reward is ``ext`` with its
z-score (a ``RewardMix`` without the scorer); ``--reward-c2t SCORER`` measures the full C2T mix.

``--profile`` adds the top of a cProfile of one collection batch of both paths.

Writes ``benchmarks/results/train_speed.json`` and a block in ``benchmarks/RESULTS.md``.
Targets (issue 11) on 2 cores, jinan_1: collection >= 1,200 and whole iterations >= 600 frames/s.

Usage: python benchmarks/train_speed.py [--scenarios jinan_1 grid_28x7] [--num-envs 1 4 8 16]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import statistics
import tempfile
import time
import warnings
from pathlib import Path

from _common import append_block, run_meta, write_results

#: Frames per iteration by scenario: the recipe's default, and less on the 196-signal grid
#: (an hour of it is 120 env steps of 196 agents; the PettingZoo path runs it slowly).
SAMPLE_SIZE = {"grid_28x7": 960}


def compose_cfg(
    scenario: str,
    backend: str,
    num_envs: int,
    iterations: int,
    extra: list[str],
    sample_size: int | None = None,
):
    """The recipe config of one case."""
    from recipes.config import compose_config

    overrides = [
        f"env={scenario}",
        f"env.backend={backend}",
        f"env.num_envs={num_envs}",
        f"experiment.iterations={iterations}",
        "experiment.eval_every=0",
        "experiment.checkpoint_every=0",
        "logger.progress=false",
    ]
    size = sample_size or SAMPLE_SIZE.get(scenario)
    if size:
        overrides.append(f"algo.sample_size={size}")
    return compose_config([*overrides, *extra])


def collection_speed(cfg, batches: int, profile: bool) -> tuple[list[float], str | None]:
    """Frames/s of ``batches`` collector batches after a warm-up batch (and a profile of one)."""
    import torch
    from torchrl.collectors import Collector

    from recipes.mappo import batch_frames, make_env, make_policy, seed_everything

    torch.set_num_threads(int(cfg.experiment.threads))
    seed_everything(0)
    frames = batch_frames(cfg)
    env, _ = make_env(cfg, seed=0, total_frames=frames * (batches + 2))
    policy = make_policy(env, cfg.algo)
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames,
        total_frames=frames * (batches + 2),
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    it = iter(collector)
    next(it)  # warm-up: numba's disk cache, torch's first calls
    speeds = []
    for _ in range(batches):
        t0 = time.perf_counter()
        batch = next(it)
        speeds.append(batch.numel() / (time.perf_counter() - t0))
    text = None
    if profile:
        prof = cProfile.Profile()
        prof.enable()
        next(it)
        prof.disable()
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(12)
        text = _trim_profile(out.getvalue())
    collector.shutdown()
    return speeds, text


def _trim_profile(text: str) -> str:
    """The table part of a pstats print, with site-packages paths shortened."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if "function calls" in line)
    keep = [line.rstrip() for line in lines[start:] if line.strip()]
    return "\n".join(line.replace(str(Path(torch_site())), "…") for line in keep)


def torch_site() -> str:
    import torch

    return str(Path(torch.__file__).parents[1])


def kernel_ceiling(
    scenario: str, episodes: int = 2, seconds: float = 3600.0, cores: int | None = None
) -> dict:
    """The most frames/s the simulation kernel alone allows: CPU time of one thread running
    ``simulate`` for whole episodes of 30 s decisions, scaled to ``cores`` busy cores.

    Two kinds of traffic: random phases (the untrained policy the benchmark's collection runs,
    with long queues) and MaxPressure's (close to a trained policy's, fewer vehicles on the
    roads); for random phases also without CityFlow's junction yielding. Thread CPU time does
    not count time the thread waits for a core, so the figure holds on a shared machine; it
    leaves out every cost but the kernel's (policy, observations, records).
    """
    import os

    import numpy as np

    from c2t_env.controllers import MaxPressureController
    from c2t_env.core import kernels
    from c2t_env.core.state import C_VEHICLE_STEPS
    from c2t_env.engine import Engine
    from c2t_env.scenarios import get_scenario

    cores = cores or os.cpu_count() or 1
    sc = get_scenario(scenario)
    out = {"scenario": scenario, "cores": cores}
    warm = Engine(sc, seed=99)
    kernels.simulate(warm.static, warm.state, 5)  # numba's cache loads outside the timing
    for key, crossing_yield, control in (
        ("random", True, "random"),
        ("random_no_yield", False, "random"),
        ("maxpressure", True, "maxpressure"),
    ):
        rng = np.random.default_rng(0)
        cpu = 0.0
        steps = 0
        vehicle_steps = 0
        for seed in range(episodes):
            e = Engine(sc, seed=seed, crossing_yield=crossing_yield)
            mp = MaxPressureController()
            mp.reset(e)
            due = np.ones(e.n_signals, dtype=bool)
            interval = e._seconds_to_steps(30.0)
            for _ in range(int(seconds // 30.0)):
                if control == "random":
                    e.set_phases(rng.integers(0, e.n_green_phases))
                else:
                    e.set_phases(mp.act(e, due))
                v0 = int(e.state.counters[C_VEHICLE_STEPS])
                t0 = time.thread_time()
                kernels.simulate(e.static, e.state, interval)
                cpu += time.thread_time() - t0
                steps += interval
                vehicle_steps += int(e.state.counters[C_VEHICLE_STEPS]) - v0
        out[f"{key}_us_per_copy_step"] = cpu / steps * 1e6
        out[f"{key}_vehicles"] = vehicle_steps / steps
        out[f"{key}_ceiling_fps"] = cores / (cpu / steps * interval)
    return out


def whole_speed(cfg) -> list[float]:
    """``charts/SPS`` of every training iteration but the first."""
    from recipes.mappo import train

    with tempfile.TemporaryDirectory() as tmp:
        result = train(cfg, tmp)
    return [float(r["charts/SPS"]) for r in result.history[1:]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenarios", nargs="+", default=["jinan_1", "grid_28x7"])
    parser.add_argument(
        "--num-envs", nargs="+", type=int, default=[1, 4, 8, 16], help="copies of the native env"
    )
    parser.add_argument("--batches", type=int, default=2, help="timed collection batches")
    parser.add_argument("--iterations", type=int, default=3, help="training iterations (>= 2)")
    parser.add_argument(
        "--whole-envs", type=int, default=8, help="num_envs of the native whole-iteration run"
    )
    parser.add_argument("--no-pettingzoo", action="store_true", help="skip the old path")
    parser.add_argument(
        "--pz-sample-size",
        nargs="*",
        default=[],
        metavar="SCENARIO=FRAMES",
        help="frames per collection batch of the PettingZoo path (e.g. grid_28x7=120: one "
        "episode; its whole-iteration run is then skipped, as it would compare unequal batches)",
    )
    parser.add_argument("--profile", action="store_true", help="profile one batch of each path")
    parser.add_argument("--reward-c2t", metavar="SCORER", help="measure reward=c2t with it")
    parser.add_argument("--no-write", action="store_true", help="print only")
    parser.add_argument(
        "--ceiling-only", action="store_true", help="only the kernel-alone ceiling per scenario"
    )
    args = parser.parse_args(argv)
    from recipes.mappo import batch_frames

    if args.iterations < 2:
        parser.error("--iterations must be >= 2 (the first is not timed)")
    extra = ["reward=c2t", f"reward.scorer={args.reward_c2t}"] if args.reward_c2t else []
    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")

    pz_sizes = {}
    for item in args.pz_sample_size:
        name, _, frames = item.partition("=")
        if not frames.isdigit():
            parser.error(f"--pz-sample-size wants SCENARIO=FRAMES, got {item!r}")
        pz_sizes[name] = int(frames)
    meta = run_meta(reward="c2t" if args.reward_c2t else "ext")
    rows = []
    profiles: dict[str, str] = {}
    ceilings = []
    for scenario in args.scenarios:
        c = kernel_ceiling(scenario)
        ceilings.append(c)
        print(
            f"{scenario:10s} kernel alone, random phases: {c['random_us_per_copy_step']:.1f} us "
            f"CPU per copy-step ({c['random_vehicles']:.0f} vehicles) -> at most "
            f"{c['random_ceiling_fps']:.0f} frames/s on {c['cores']} cores (without junction "
            f"yielding {c['random_no_yield_ceiling_fps']:.0f}); MaxPressure's traffic "
            f"{c['maxpressure_us_per_copy_step']:.1f} us ({c['maxpressure_vehicles']:.0f} "
            f"vehicles) -> {c['maxpressure_ceiling_fps']:.0f} frames/s",
            flush=True,
        )
    for scenario in [] if args.ceiling_only else args.scenarios:
        cases = [("native", n) for n in args.num_envs]
        if not args.no_pettingzoo:
            cases.append(("pettingzoo", 1))
        for backend, n in cases:
            small = pz_sizes.get(scenario) if backend == "pettingzoo" else None
            cfg = compose_cfg(scenario, backend, n, args.iterations, extra, small)
            want_profile = args.profile and (backend == "pettingzoo" or n == args.whole_envs)
            speeds, prof = collection_speed(cfg, args.batches, want_profile)
            if prof:
                profiles[f"{scenario} {backend} num_envs={n}"] = prof
            whole = []
            if (backend == "pettingzoo" and not small) or (
                backend == "native" and n == args.whole_envs
            ):
                whole = whole_speed(cfg)
            row = {
                "scenario": scenario,
                "path": backend,
                "num_envs": n,
                "frames_per_batch": batch_frames(cfg),
                "collection_fps": statistics.median(speeds),
                "collection_fps_all": speeds,
                "whole_fps": statistics.median(whole) if whole else None,
                "whole_fps_all": whole,
            }
            rows.append(row)
            if not args.no_write:  # after every case: a killed run keeps what it measured
                write_results(
                    "train_speed", meta, [*rows, {"profiles": profiles, "ceilings": ceilings}]
                )
            whole_txt = f"{row['whole_fps']:.0f}" if whole else "-"
            print(
                f"{scenario:10s} {backend:10s} num_envs={n:<3d} collection "
                f"{row['collection_fps']:7.0f} frames/s  whole {whole_txt:>6s} frames/s",
                flush=True,
            )

    for name, text in profiles.items():
        print(f"\n--- profile: {name}\n{text}")
    if args.no_write:
        return 0
    path = write_results("train_speed", meta, [*rows, {"profiles": profiles, "ceilings": ceilings}])
    table = [
        "| scenario | path | num_envs | frames/batch | collection frames/s | whole iterations "
        "frames/s | vs pettingzoo (collection / whole) |",
        "|---|---|---|---|---|---|---|",
    ]
    base = {r["scenario"]: r for r in rows if r["path"] == "pettingzoo"}
    for r in rows:
        ref = base.get(r["scenario"])
        ratio = "-"
        if ref and r["path"] == "native":
            ratio = f"{r['collection_fps'] / ref['collection_fps']:.1f}×"
            if r["whole_fps"] and ref["whole_fps"]:
                ratio += f" / {r['whole_fps'] / ref['whole_fps']:.1f}×"
        whole_txt = f"{r['whole_fps']:.0f}" if r["whole_fps"] else "-"
        table.append(
            f"| {r['scenario']} | {r['path']} | {r['num_envs']} | {r['frames_per_batch']} | "
            f"{r['collection_fps']:.0f} | {whole_txt} | {ratio} |"
        )
    tables = [table] if rows else []
    tables.append(
        [
            "Kernel alone (thread CPU time of `simulate`, whole episodes of 30 s decisions), "
            "the most frames/s it allows with every core busy and nothing else to do:",
            "",
            "| scenario | traffic | running vehicles | µs CPU per copy-step | ceiling frames/s |",
            "|---|---|---|---|---|",
            *(
                f"| {c['scenario']} | {label} | {c[key + '_vehicles']:.0f} | "
                f"{c[key + '_us_per_copy_step']:.1f} | {c[key + '_ceiling_fps']:.0f} |"
                for c in ceilings
                for key, label in (
                    ("random", "random phases"),
                    ("random_no_yield", "random phases, no junction yielding"),
                    ("maxpressure", "MaxPressure"),
                )
            ),
        ]
    )
    for name, text in profiles.items():
        tables.append([f"Profile (cProfile, one collection batch), {name}:", "```", text, "```"])
    append_block("train_speed", meta, tables, note=f"reward {meta['reward']}")
    print(f"wrote {path} and appended to benchmarks/RESULTS.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
