"""How much a few target labels add to a transferred scorer (the transfer table's "1 % prefs").

The paper's transfer table fine-tunes the source city's scorer on 1 % of the target city's
preferences. This benchmark asks, offline, whether that fine-tune can matter: for several seeded
draws of the fraction (``--fraction-seeds``) it fits, on the drawn target labels,

* ``fine-tune (val-selected)``: what the paper suite does (``fit_labels(init=source)``: the
  scorer's own validation split of the drawn labels picks the epoch; epoch 0 is the source);
* ``fine-tune, N epochs, lr X``: every drawn label trains, for a fixed number of epochs;
* ``from scratch``: a fresh scorer of the target's config on the drawn labels only (30 epochs);

and scores each, with the source scorer as is (``zero-shot``) and the target's own scorer
(``target scorer``, fitted on 80 % of all the target's labels), on the same held-out target
pairs: the target scorer's validation pairs less the drawn labels. AUC and Spearman as in
:func:`c2t_reward.distil.scorer.preference_metrics`; mean and std over the fraction seeds.

The stages 1-3 of both scenarios come from (or go to) ``--out``'s pipeline cache, the one
``benchmarks/paper_suite.py`` fills (``<paper_suite --out>/pipeline``), at ``--budget``.
Writes benchmarks/results/transfer_finetune.json and appends a block to benchmarks/RESULTS.md.

Usage: python benchmarks/transfer_finetune.py [--source jinan_1] [--target hangzhou_1]
       [--fraction 0.01] [--fraction-seeds 0 1 2 3 4] [--out outputs/paper_suite/pipeline]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from _common import append_block, mean_std, run_meta, write_results

FIXED = ((3, 1e-3), (3, 3e-3), (10, 1e-3), (10, 3e-3), (30, 1e-3), (30, 3e-3))


def study(src, tgt, fraction: float, fraction_seeds: list[int]) -> list[dict]:
    """One row per fraction seed: the ``(AUC, Spearman)`` of each scorer (module docstring) on
    the held-out target pairs, plus ``labels``, ``held_out_pairs`` and the val-selected
    fine-tune's ``best_epoch``. ``src`` / ``tgt``: :class:`recipes.pipeline.ScorerStages`."""
    from paper_suite import agreement, target_pairs

    from c2t_reward.distil.preferences import fit_labels, fraction_rows
    from c2t_reward.distil.scorer import Scorer
    from c2t_reward.observe.buffer import ObservationBuffer
    from c2t_reward.prefer.labels import LabelSet

    source, target = Scorer.load(src.scorer_path), Scorer.load(tgt.scorer_path)
    buffer, labels = ObservationBuffer.load(tgt.buffer_path), LabelSet.load(tgt.labels_path)
    pairs, obs_a, obs_b, val = target_pairs(tgt)

    rows: list[dict] = []
    for fseed in fraction_seeds:
        drawn = fraction_rows(len(pairs), fraction, fseed)
        held = np.setdiff1d(val, drawn)

        def agree(scorer, held=held) -> tuple[float, float]:
            return agreement(scorer, pairs, obs_a, obs_b, held)

        row = {
            "fraction_seed": fseed,
            "labels": len(drawn),
            "of_labels": len(pairs),
            "held_out_pairs": len(held),
        }
        row["zero-shot"] = agree(source)
        row["target scorer"] = agree(target)
        tuned = fit_labels(buffer, labels, init=source, fraction=fraction, fraction_seed=fseed)
        row["fine-tune (val-selected)"] = agree(tuned.scorer)
        row["best_epoch"] = tuned.metrics["best_epoch"]
        for epochs, lr in FIXED:
            fixed = dataclasses.replace(source.config, val_fraction=0.0, epochs=epochs, lr=lr)
            fit = fit_labels(
                buffer, labels, fixed, init=source, fraction=fraction, fraction_seed=fseed
            )
            row[f"fine-tune, {epochs} epochs, lr {lr:g}"] = agree(fit.scorer)
        scratch = dataclasses.replace(target.config, val_fraction=0.0, epochs=30)
        fit = fit_labels(buffer, labels, scratch, fraction=fraction, fraction_seed=fseed)
        row["from scratch"] = agree(fit.scorer)
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    from c2t_env.errors import C2TError
    from recipes.pipeline import scorer_stages

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--source", default="jinan_1", help="scenario of the source scorer")
    parser.add_argument("--target", default="hangzhou_1", help="scenario of the target labels")
    parser.add_argument("--budget", default="table", help="pipeline budget of stages 1-3")
    parser.add_argument("--fraction", type=float, default=0.01, help="share of target labels")
    parser.add_argument("--fraction-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--out", default="outputs/paper_suite/pipeline", help="pipeline cache")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    if not 0.0 < args.fraction <= 1.0:
        parser.error(f"--fraction must be in (0, 1], got {args.fraction}")

    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    kw = dict(budget=args.budget, seed=0, progress=False, log=print)
    try:
        src = scorer_stages(args.out, scenario=args.source, **kw)
        tgt = scorer_stages(args.out, scenario=args.target, **kw)
    except C2TError as exc:
        parser.error(str(exc))
    per_seed = study(src, tgt, args.fraction, args.fraction_seeds)
    for row in per_seed:
        print(
            f"fraction seed {row['fraction_seed']}: {row['labels']} labels, "
            f"best epoch {row['best_epoch']:g}"
        )

    arms = [k for k in per_seed[0] if isinstance(per_seed[0][k], tuple)]
    header = ["scorer", "target AUC", "target Spearman", "AUC per fraction seed"]
    table = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    summary = []
    for arm in arms:
        aucs = [r[arm][0] for r in per_seed]
        rhos = [r[arm][1] for r in per_seed]
        (ma, sa), (mr, sr) = mean_std(aucs), mean_std(rhos)
        summary.append({"scorer": arm, "auc": [ma, sa], "spearman": [mr, sr], "aucs": aucs})
        seeds = ", ".join(f"{a:.3f}" for a in aucs)
        table.append(f"| {arm} | {ma:.3f} ± {sa:.3f} | {mr:.3f} ± {sr:.3f} | {seeds} |")
    print("\n".join(table))
    first = per_seed[0]
    meta = run_meta(
        source=args.source,
        target=args.target,
        budget=args.budget,
        fraction=args.fraction,
        fraction_seeds=args.fraction_seeds,
        labels=first["of_labels"],
        seconds=round(time.perf_counter() - t0, 1),
    )
    if not args.no_write:
        write_results("transfer_finetune", meta, [*summary, *per_seed])
        note = (
            f"`python benchmarks/transfer_finetune.py --source {args.source} --target "
            f"{args.target} --fraction {args.fraction:g}`: scorers on the {args.target} pairs "
            f"held out of the target scorer's fit and of the drawn labels "
            f"({first['held_out_pairs']} pairs for fraction seed {first['fraction_seed']}; "
            f"{first['labels']} of {first['of_labels']} decisive labels drawn); best epoch of "
            "the val-selected fine-tune per fraction seed: "
            + ", ".join(f"{r['best_epoch']:g}" for r in per_seed)
            + f"; {meta['seconds']:.0f} s."
        )
        append_block("transfer_finetune", meta, [table], note)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
