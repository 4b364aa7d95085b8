"""Benchmark: one DQN iteration's fit (``recipes.dqn.fit``) before and after two changes, in the
same run.

The DQN baselines follow the authors' round: up to ``algo.epochs`` passes of ``batch_size``-step
minibatches over a ``replay_sample``-step sample, thousands of small updates per iteration; that
fit, not the simulation, is most of a round's time. Two changes made it cheaper:

* threads: the env's parallel numba kernel runs on OpenMP, which torch shares, and left torch at
  numba's thread count (2 here) whatever ``experiment.threads`` said; the TorchRL env now puts
  it back after every kernel call (``c2t_env.torch_env``);
* targets once: the target network is fixed during an iteration, so ``max_a Q_target(s', a)``
  is computed in one forward pass over the sample (what the authors' ``prepare_Xs_Y`` does
  before Keras' ``fit``) instead of once per minibatch.

For each algo: one batch collected under the untrained epsilon-greedy policy fills the buffer,
then each case fits from the same initial network and optimizer state (``--passes`` passes, no
early stop), the cases interleaved ``--repeats`` times: before (target per minibatch, 2
threads), 1 thread, 1 thread + targets once. Reported: milliseconds per minibatch update
(median), the speed-up, and the mean minibatch loss of the first and last case (the same
targets; only the summation order differs).

Writes ``benchmarks/results/dqn_fit.json`` and a block in ``benchmarks/RESULTS.md``.

Usage: python benchmarks/dqn_fit.py [--env jinan_1] [--algos mplight colight advanced_colight]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
import warnings

from _common import append_block, run_meta, write_results


def setup(env_name: str, algo_name: str, num_envs: int):
    """The recipe's env, Q-network, loss and a buffer holding one collected batch."""
    import torch
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from recipes import dqn
    from recipes.config import compose_config
    from recipes.mappo import batch_frames, seed_everything

    cfg = compose_config(
        [
            f"algo={algo_name}",
            f"env={env_name}",
            "env.protocol=llmlight",
            f"env.num_envs={num_envs}",
            "logger.progress=false",
        ]
    )
    torch.set_num_threads(1)
    seed_everything(0)
    frames = batch_frames(dqn.run_config(cfg))
    env, _ = dqn.make_env(cfg, seed=0, total_frames=frames)
    qnet = dqn.make_qnet(env, cfg.algo)
    policy, _ = dqn.make_policy(qnet, env, cfg.algo)
    loss = dqn.make_loss(qnet, env, cfg.algo)
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames,
        total_frames=frames,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    batch["next", dqn.GROUP, "reward"] = batch["next", dqn.GROUP, "reward"] * cfg.algo.reward_scale
    buffer = ReplayBuffer(storage=LazyTensorStorage(int(cfg.algo.buffer_size)))
    buffer.extend(batch.reshape(-1).exclude(("next", dqn.GROUP, "episode_reward")))
    return cfg, loss, buffer


def time_fit(
    cfg, loss, buffer, *, precompute: bool, passes: int, state, threads: int = 1
) -> tuple[float, float]:
    """Seconds per minibatch update of one fit from ``state`` on ``threads`` torch threads, and
    the mean minibatch loss."""
    import torch
    from omegaconf import OmegaConf

    from recipes import dqn

    torch.set_num_threads(threads)
    loss.load_state_dict(state["loss"])
    optimizer = torch.optim.Adam(loss.value_network_params.values(True, True), lr=cfg.algo.lr)
    algo = OmegaConf.merge(cfg.algo, {"epochs": passes, "patience": 0})
    updates = 0
    original = optimizer.step

    def step(*args, **kwargs):  # counts the updates
        nonlocal updates
        updates += 1
        return original(*args, **kwargs)

    optimizer.step = step
    torch.manual_seed(0)
    t0 = time.perf_counter()
    metrics = dqn.fit(loss, optimizer, buffer, algo, precompute_targets=precompute)
    elapsed = time.perf_counter() - t0
    return elapsed / updates, metrics["losses/loss"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default="jinan_1", help="scenario (default jinan_1)")
    parser.add_argument(
        "--algos",
        nargs="+",
        default=["mplight", "colight", "advanced_colight"],
        help="DQN baselines to time",
    )
    parser.add_argument("--num-envs", type=int, default=8, help="copies collected into the buffer")
    parser.add_argument("--passes", type=int, default=3, help="passes over the sample per fit")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved fits per path")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")

    meta = run_meta(env=args.env, num_envs=args.num_envs, passes=args.passes)
    rows = []
    for algo_name in args.algos:
        cfg, loss, buffer = setup(args.env, algo_name, args.num_envs)
        state = {"loss": copy.deepcopy(loss.state_dict())}
        # before: the target network per minibatch, on the 2 threads the env's OpenMP kernel
        # left torch at before c2t_env.torch_env put it back; then each change alone
        cases = {"before": (False, 2), "threads_1": (False, 1), "after": (True, 1)}
        times: dict[str, list[float]] = {c: [] for c in cases}
        losses: dict[str, float] = {}
        for _ in range(args.repeats):
            for case, (precompute, threads) in cases.items():
                per_update, mean_loss = time_fit(
                    cfg,
                    loss,
                    buffer,
                    precompute=precompute,
                    passes=args.passes,
                    state=state,
                    threads=threads,
                )
                times[case].append(per_update)
                losses[case] = mean_loss
        old, mid, new = (statistics.median(times[c]) for c in cases)
        row = {
            "algo": algo_name,
            "buffer_steps": len(buffer),
            "old_ms_per_update": old * 1e3,
            "threads_1_ms_per_update": mid * 1e3,
            "new_ms_per_update": new * 1e3,
            "speedup": old / new,
            "old_mean_loss": losses["before"],
            "new_mean_loss": losses["after"],
            "all_ms": {c: [t * 1e3 for t in v] for c, v in times.items()},
        }
        rows.append(row)
        print(
            f"{algo_name:18s} before {old * 1e3:6.2f} ms/update, 1 thread {mid * 1e3:6.2f}, "
            f"+ targets once {new * 1e3:6.2f} ({old / new:.2f}x); mean loss "
            f"{losses['before']:.6g} vs {losses['after']:.6g}",
            flush=True,
        )
    if args.no_write:
        return 0
    path = write_results("dqn_fit", meta, rows)
    table = [
        "| algo | buffer steps | ms/update before (target per minibatch, 2 threads) | "
        "1 thread | 1 thread + targets once | speed-up | mean loss (before / after) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        table.append(
            f"| {r['algo']} | {r['buffer_steps']} | {r['old_ms_per_update']:.2f} | "
            f"{r['threads_1_ms_per_update']:.2f} | {r['new_ms_per_update']:.2f} | "
            f"{r['speedup']:.2f}× | "
            f"{r['old_mean_loss']:.4g} / {r['new_mean_loss']:.4g} |"
        )
    append_block(
        "dqn_fit",
        meta,
        [table],
        note=f"{args.env} llmlight, {args.passes} passes, median of {args.repeats}, interleaved",
    )
    print(f"wrote {path} and appended to benchmarks/RESULTS.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
