"""Benchmark: one DQN iteration's fit (``recipes.dqn.fit``) before and after two changes, in the
same run.

The DQN baselines follow the authors' round: up to ``algo.epochs`` passes of ``batch_size``-step
minibatches over a ``replay_sample``-step sample, thousands of small updates per iteration; that
fit, not the simulation, is most of a round's time. Three changes made it cheaper:

* threads: the env's parallel numba kernel runs on OpenMP, which torch shares, and left torch at
  numba's thread count (2 here) whatever ``experiment.threads`` said; the TorchRL env now puts
  it back after every kernel call (``c2t_env.torch_env``);
* targets once: the target network is fixed during an iteration, so ``max_a Q_target(s', a)``
  is computed in one forward pass over the sample (what the authors' ``prepare_Xs_Y`` does
  before Keras' ``fit``) instead of once per minibatch;
* direct loss: the TD(0) targets computed once for the sample too, and each minibatch's loss
  from plain tensor slices inside one swap of the online parameters, instead of a ``DQNLoss``
  call (TensorDict copies, parameter swaps, key lookups) per minibatch, and Adam's multi-tensor
  update in place of its loop per parameter; the same losses and weights bit for bit
  (``tests/recipes/test_dqn.py``).

For each algo: one batch collected under the untrained epsilon-greedy policy fills the buffer,
then each case fits from the same initial network and optimizer state (``--passes`` passes, no
early stop), the cases interleaved ``--repeats`` times: before (target per minibatch, 2
threads), 1 thread, 1 thread + targets once, and that + the direct loss. Reported:
milliseconds per minibatch update (median), the speed-ups of the direct loss over targets once
and over before, and the mean minibatch loss of the cases (before and targets once: the same
targets, only the summation order differs; targets once and direct: identical).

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
    cfg,
    loss,
    buffer,
    *,
    precompute: bool,
    passes: int,
    state,
    threads: int = 1,
    direct: bool = False,
) -> tuple[float, float]:
    """Seconds per minibatch update of one fit from ``state`` on ``threads`` torch threads, and
    the mean minibatch loss."""
    import torch
    from omegaconf import OmegaConf

    from recipes import dqn

    torch.set_num_threads(threads)
    loss.load_state_dict(state["loss"])
    optimizer = dqn.make_optimizer(loss, cfg.algo, foreach=direct)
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
    metrics = dqn.fit(loss, optimizer, buffer, algo, precompute_targets=precompute, direct=direct)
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
        # left torch at before c2t_env.torch_env put it back; then each change in turn
        cases = {
            "before": (False, 2, False),
            "threads_1": (False, 1, False),
            "targets_once": (True, 1, False),
            "direct": (True, 1, True),
        }
        times: dict[str, list[float]] = {c: [] for c in cases}
        losses: dict[str, float] = {}
        for _ in range(args.repeats):
            for case, (precompute, threads, direct) in cases.items():
                per_update, mean_loss = time_fit(
                    cfg,
                    loss,
                    buffer,
                    precompute=precompute,
                    passes=args.passes,
                    state=state,
                    threads=threads,
                    direct=direct,
                )
                times[case].append(per_update)
                losses[case] = mean_loss
        ms = {c: statistics.median(times[c]) * 1e3 for c in cases}
        row = {
            "algo": algo_name,
            "buffer_steps": len(buffer),
            "ms_per_update": ms,
            "speedup_direct_vs_targets_once": ms["targets_once"] / ms["direct"],
            "speedup_direct_vs_before": ms["before"] / ms["direct"],
            "mean_loss": losses,
            "direct_loss_identical": losses["direct"] == losses["targets_once"],
            "all_ms": {c: [t * 1e3 for t in v] for c, v in times.items()},
        }
        rows.append(row)
        print(
            f"{algo_name:18s} before {ms['before']:6.2f} ms/update, 1 thread "
            f"{ms['threads_1']:6.2f}, + targets once {ms['targets_once']:6.2f}, + direct loss "
            f"{ms['direct']:6.2f} ({row['speedup_direct_vs_targets_once']:.2f}x over targets "
            f"once, {row['speedup_direct_vs_before']:.2f}x over before); mean loss "
            f"{losses['before']:.6g} / {losses['targets_once']:.6g} / {losses['direct']:.6g}",
            flush=True,
        )
    if args.no_write:
        return 0
    path = write_results("dqn_fit", meta, rows)
    table = [
        "| algo | buffer steps | ms/update before (target per minibatch, 2 threads) | "
        "1 thread | + targets once | + direct loss | direct vs targets once | direct vs before "
        "| mean loss (before / targets once / direct) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ms, loss = r["ms_per_update"], r["mean_loss"]
        table.append(
            f"| {r['algo']} | {r['buffer_steps']} | {ms['before']:.2f} | {ms['threads_1']:.2f} | "
            f"{ms['targets_once']:.2f} | {ms['direct']:.2f} | "
            f"{r['speedup_direct_vs_targets_once']:.2f}× | {r['speedup_direct_vs_before']:.2f}× | "
            f"{loss['before']:.4g} / {loss['targets_once']:.6g} / {loss['direct']:.6g} |"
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
