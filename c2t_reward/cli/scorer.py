"""The scorer's commands: ``c2t fit-scorer`` and ``c2t eval-scorer``.

:func:`register` adds them to the main ``c2t`` parser; ``python -m c2t_reward.cli.scorer ...``
runs them on their own through :func:`main`.

* ``c2t fit-scorer --buffer buffer.npz --labels labels.npz --variant fusion --out scorer.pt``:
  train a Bradley-Terry scorer on a label set over an observation buffer, save it, and print a
  summary (train/validation sizes, epochs, best validation loss, accuracy, AUC, Spearman).
* ``c2t fit-scorer --init jinan.pt --fraction 0.01 --fraction-seed 0 --buffer hz.npz
  --labels hz_labels.npz --out hz_1pct.pt``: fine-tune a trained scorer (its weights,
  vocabulary and numeric standardisation; target words it never saw read as ``<unk>``) on a
  seeded 1 % of a target label set (the paper's city transfer). Options not given keep the
  initial scorer's values; an architecture option that differs from it is refused.
* ``c2t eval-scorer --scorer scorer.pt --buffer buffer.npz --labels labels.npz``: the offline
  metrics of a saved scorer on a label set.

The buffer is read with :meth:`c2t_reward.observe.buffer.ObservationBuffer.load` and the labels with
:meth:`c2t_reward.prefer.labels.LabelSet.load`. A plain ``.npz`` also works: ``records`` and
``captions`` arrays for a buffer, ``a_idx``, ``b_idx``, ``label`` (and optionally ``weight``)
for labels, the indices being rows of the buffer; :func:`read_buffer` and :func:`read_labels`
read either kind into those objects. The pairs are then built by
:func:`c2t_reward.distil.preferences.fit_labels` /
:func:`~c2t_reward.distil.preferences.eval_labels`, as the
pipeline builds them.

Errors a user can cause print ``error: <message>`` on stderr and exit with code 2, without a
traceback. Heavy modules (numpy, torch, rich) are imported inside the command functions.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from c2t_env.files import atomic_write_text

if TYPE_CHECKING:  # pragma: no cover
    from c2t_reward.observe.buffer import ObservationBuffer
    from c2t_reward.prefer.labels import LabelSet

_SCORER_VARIANTS = ("fusion", "numeric_only", "caption_only")
_CAPTION_VARIANTS = ("full", "caption_only", "shuffled_no_units", "numeric_only")


#: ``fit-scorer`` options (argparse dest) that set a ScorerConfig field of the same meaning.
_CONFIG_OPTIONS: dict[str, str] = {
    "variant": "variant",
    "caption_variant": "caption_variant",
    "epochs": "epochs",
    "lr": "lr",
    "tau": "tau",
    "eta": "eta",
    "zeta": "zeta",
    "seed": "seed",
    "val_fraction": "val_fraction",
    "batch_size": "batch_size",
    "patience": "patience",
    "d_model": "d_model",
    "n_layers": "n_layers",
    "threads": "num_threads",
}


class _ConfigDefaultsFormatter(argparse.HelpFormatter):
    """Help that shows each option's ScorerConfig default.

    The defaults are read when the help is printed, so that building the ``c2t`` parser does
    not import torch (``c2t --help`` stays fast) and the defaults live in one place.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        field = _CONFIG_OPTIONS.get(action.dest)
        if field is None:
            return text
        from c2t_reward.distil.scorer import ScorerConfig

        return f"{text} (default {getattr(ScorerConfig(), field)})"


# ------------------------------------------------------------------------------------ inputs
def read_buffer(path: str | Path) -> ObservationBuffer:
    """An observation buffer file, or a plain ``.npz`` read into one.

    Args:
        path: An :class:`~c2t_reward.observe.buffer.ObservationBuffer` file, or a plain
            ``.npz`` with ``records`` (structured, following the record protocol) and
            ``captions`` (their ``full`` captions, str) arrays; its episode index is 0, its
            junction and time are read from the records.

    Raises:
        ScorerInputError: The file is missing or neither kind of buffer.
        RecordError: The records do not follow the record protocol.
    """
    import numpy as np

    from c2t_reward.distil.scorer import ScorerInputError
    from c2t_reward.observe.buffer import ObservationBuffer
    from c2t_reward.records import validate_records

    path = Path(path)
    if not path.is_file():
        raise ScorerInputError(f"{path}: no such observation-buffer file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            files = set(npz.files)
            plain = {"records", "captions"} <= files and "metadata" not in files
            if plain:
                records, captions = npz["records"], npz["captions"]
    except (OSError, ValueError, EOFError) as exc:
        raise ScorerInputError(f"{path}: not a readable .npz observation buffer: {exc}") from None
    if not plain:
        return ObservationBuffer.load(path)
    if records.dtype.names is None or records.ndim != 1 or captions.shape != records.shape:
        raise ScorerInputError(
            f"{path}: a buffer needs a structured 'records' array and as many 'captions'"
        )
    validate_records(records, str(path))
    return ObservationBuffer(
        records=records,
        captions=captions,
        episode=np.zeros(len(records), dtype=np.int32),
        junction=records["signal"],
        time=records["time"],
        metadata={"source": str(path)},
    )


def read_labels(path: str | Path, buffer: ObservationBuffer) -> LabelSet:
    """A label set file, or a plain ``.npz`` read into one, checked against ``buffer``.

    Args:
        path: A :class:`~c2t_reward.prefer.labels.LabelSet` file, or a plain ``.npz`` with
        ``a_idx``,
            ``b_idx``, ``label`` (1 or 2) and optionally ``weight`` (default 1), the indices
            being rows of the buffer; it is read as decisive labels asked in one order.
        buffer: The buffer the labels index; a label set that recorded another buffer's
            fingerprint (:func:`~c2t_reward.observe.buffer.buffer_fingerprint`) is refused.

    Raises:
        ScorerInputError: The file is missing or malformed, was made over another buffer, or
            an index is out of range.
    """
    import numpy as np

    from c2t_reward.distil.scorer import ScorerInputError
    from c2t_reward.prefer.labels import LabelSet

    path = Path(path)
    if not path.is_file():
        raise ScorerInputError(f"{path}: no such label-set file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            files = set(npz.files)
            plain = {"a_idx", "b_idx", "label"} <= files and "metadata" not in files
            if plain:
                arrays = {k: npz[k] for k in ("a_idx", "b_idx", "label")}
                arrays["weight"] = npz["weight"] if "weight" in files else None
    except (OSError, ValueError, EOFError) as exc:
        raise ScorerInputError(f"{path}: not a readable .npz label set: {exc}") from None
    if plain:
        a_idx = np.asarray(arrays["a_idx"], dtype=np.int64)
        b_idx = np.asarray(arrays["b_idx"], dtype=np.int64)
        label = np.asarray(arrays["label"])
        m = len(a_idx)
        weight = np.ones(m) if arrays["weight"] is None else np.asarray(arrays["weight"], float)
        if not (len(b_idx) == len(label) == len(weight) == m):
            raise ScorerInputError(f"{path}: a_idx, b_idx, label and weight differ in length")
        if m and not np.isin(label, (1, 2)).all():
            raise ScorerInputError(f"{path}: labels must be 1 or 2")
        label = label.astype(np.int8)
        labels = LabelSet(
            a_idx=a_idx,
            b_idx=b_idx,
            label=label,
            weight=weight,
            template=np.full(m, "", dtype=str),
            pair_a=a_idx,
            pair_b=b_idx,
            verdict_1=label,
            verdict_2=np.zeros(m, dtype=np.int8),
            metadata={"source": str(path)},
        )
    else:
        labels = LabelSet.load(path)
        made_over = labels.metadata.get("buffer_sha256")
        fingerprint = buffer.fingerprint
        if made_over is not None and made_over != fingerprint:
            raise ScorerInputError(
                f"{path}: these labels were made over another observation buffer (sha256 "
                f"{made_over[:12]}..., this buffer's is {fingerprint[:12]}...); label this "
                "buffer with `c2t label`, or pass the buffer the labels were made over"
            )
    n = len(buffer)
    for name in ("a_idx", "b_idx"):
        idx = getattr(labels, name)
        if len(idx) and (idx.min() < 0 or idx.max() >= n):
            raise ScorerInputError(
                f"{path}: {name} has indices outside the buffer's {n} rows "
                "(labels of another buffer?)"
            )
    return labels


def _fmt(value: float, digits: int = 4) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "n/a"
    if float(value).is_integer() and abs(value) < 1e12:
        return str(int(value))
    return f"{value:.{digits}f}"


def _print_table(title: str, rows: list[tuple[str, str]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False)
    table.add_column("quantity", style="cyan", no_wrap=True)
    table.add_column("value", overflow="fold")
    for key, value in rows:
        table.add_row(key, value)
    (Console() if sys.stdout.isatty() else Console(width=120)).print(table)


# -------------------------------------------------------------------------------- commands
def cmd_fit_scorer(args: argparse.Namespace) -> int:
    """``c2t fit-scorer``: train a scorer on a label set, save it, print a summary."""
    import dataclasses

    from c2t_reward.distil.preferences import fit_labels
    from c2t_reward.distil.scorer import Scorer, ScorerConfig

    options = {
        field: getattr(args, dest)
        for dest, field in _CONFIG_OPTIONS.items()
        if getattr(args, dest) is not None
    }
    init = None
    if args.init:
        init = Scorer.load(args.init)
        # fine-tuning: the options given replace the initial scorer's, the rest are its own
        config = dataclasses.replace(init.config, **options, progress=not args.quiet)
    else:
        config = ScorerConfig(**options, progress=not args.quiet)
    buffer = read_buffer(args.buffer)
    result = fit_labels(
        buffer,
        read_labels(args.labels, buffer),
        config,
        init=init,
        fraction=args.fraction,
        fraction_seed=args.fraction_seed,
    )
    out = result.scorer.save(args.out)
    m = result.metrics
    if args.history:
        atomic_write_text(args.history, json.dumps(result.history, indent=2))
    start = [("initial scorer", str(args.init))] if args.init else []
    if args.fraction is not None:
        start.append(("label fraction (seed)", f"{args.fraction:g} ({args.fraction_seed})"))
    if "init_val_loss" in m:
        start.append(("initial scorer's validation loss", _fmt(m["init_val_loss"])))
    _print_table(
        f"scorer {config.variant} (captions {config.caption_variant})",
        [
            *start,
            ("pairs train / validation", f"{_fmt(m['n_train'])} / {_fmt(m['n_val'])}"),
            ("distinct observations", _fmt(m["n_obs"])),
            ("epochs run (best)", f"{_fmt(m['epochs_run'])} ({_fmt(m['best_epoch'])})"),
            ("best validation loss", _fmt(m["best_val_loss"])),
            ("validation accuracy", _fmt(m["val_accuracy"])),
            ("validation AUC", _fmt(m["val_auc"])),
            (
                "validation Spearman (observations)",
                f"{_fmt(m['val_spearman'])} ({_fmt(m['val_spearman_n'])})",
            ),
            ("train accuracy / AUC", f"{_fmt(m['train_accuracy'])} / {_fmt(m['train_auc'])}"),
            ("parameters / vocabulary", f"{_fmt(m['n_params'])} / {_fmt(m['vocab_size'])}"),
            ("caption schema hash", str(result.scorer.schema_hash or "-")),
            ("training time", f"{m['train_seconds']:.1f} s"),
            ("scorer file", str(out)),
        ],
    )
    return 0


def cmd_eval_scorer(args: argparse.Namespace) -> int:
    """``c2t eval-scorer``: offline metrics of a saved scorer on a label set."""
    from c2t_reward.distil.preferences import eval_labels
    from c2t_reward.distil.scorer import Scorer, inference_cost

    scorer = Scorer.load(args.scorer)
    buffer = read_buffer(args.buffer)
    metrics = eval_labels(scorer, buffer, read_labels(args.labels, buffer))
    cost = inference_cost(scorer, buffer.records)
    metrics.update({f"inference_us_per_record_{k}": v for k, v in cost.items()})
    if args.json:
        atomic_write_text(args.json, json.dumps(metrics, indent=2))
    _print_table(
        f"scorer {scorer.variant} (captions {scorer.caption_variant}) on {args.labels}",
        [
            ("pairs", _fmt(metrics["n_pairs"])),
            ("accuracy", _fmt(metrics["accuracy"])),
            ("AUC", _fmt(metrics["auc"])),
            (
                "Spearman (observations)",
                f"{_fmt(metrics['spearman'])} ({_fmt(metrics['spearman_n'])})",
            ),
            ("weighted NLL", _fmt(metrics["nll"])),
            *[(f"inference, {k} path (batch 12)", f"{v:.1f} us/record") for k, v in cost.items()],
        ],
    )
    return 0


# ------------------------------------------------------------------------------------ parser
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``fit-scorer`` and ``eval-scorer`` to the ``c2t`` command parser.

    Each command's function is stored as ``handler`` (``args.handler(args)`` returns the exit
    code and handles the reward layer's user errors itself).
    """
    fit_p = subparsers.add_parser(
        "fit-scorer",
        help="train a Bradley-Terry reward scorer on a label set",
        description=(
            "Train the reward model r_phi (paper eq. bt_loss_full) on the decisive labels of a "
            "label set over an observation buffer; save it as one file and print the offline "
            "metrics on the held-out pairs."
        ),
        formatter_class=_ConfigDefaultsFormatter,
    )
    fit_p.add_argument("--buffer", required=True, help="observation buffer (.npz)")
    fit_p.add_argument("--labels", required=True, help="label set (.npz) over that buffer")
    fit_p.add_argument("--variant", choices=_SCORER_VARIANTS, help="model inputs")
    fit_p.add_argument(
        "--caption-variant", choices=_CAPTION_VARIANTS, help="caption rendering the model reads"
    )
    fit_p.add_argument("--out", default="scorer.pt", help="output file (default scorer.pt)")
    fit_p.add_argument("--epochs", type=int, help="maximum epochs")
    fit_p.add_argument("--lr", type=float, help="Adam learning rate")
    fit_p.add_argument("--tau", type=float, help="Bradley-Terry temperature tau_BT")
    fit_p.add_argument("--eta", type=float, help="weight of the l2 penalty eta ||phi||^2")
    fit_p.add_argument("--zeta", type=float, help="weight of the centering term zeta E[r]^2")
    fit_p.add_argument("--seed", type=int, help="seed of the split, initialisation and batches")
    fit_p.add_argument(
        "--val-fraction", type=float, help="share of the pairs held out (early stopping, metrics)"
    )
    fit_p.add_argument("--batch-size", type=int, help="pairs per minibatch")
    fit_p.add_argument("--patience", type=int, help="epochs without improvement before stopping")
    fit_p.add_argument("--d-model", type=int, help="model width")
    fit_p.add_argument("--n-layers", type=int, help="transformer blocks of the caption encoder")
    fit_p.add_argument("--threads", type=int, help="torch threads while fitting")
    fit_p.add_argument(
        "--init",
        metavar="SCORER",
        help="fine-tune this scorer file (its weights, vocabulary and numeric scaling) instead "
        "of training from scratch; unset options keep its values (--epochs 0: a copy)",
    )
    fit_p.add_argument(
        "--fraction",
        type=float,
        metavar="F",
        help="fit on a seeded fraction F in (0, 1] of the decisive labels (e.g. 0.01)",
    )
    fit_p.add_argument(
        "--fraction-seed",
        type=int,
        default=0,
        metavar="S",
        help="seed of the --fraction draw (default 0)",
    )
    fit_p.add_argument("--history", help="also write the per-epoch history as JSON here")
    fit_p.add_argument("--quiet", action="store_true", help="no progress bar")
    fit_p.set_defaults(handler=cmd_fit_scorer)

    ev = subparsers.add_parser(
        "eval-scorer",
        help="offline metrics of a saved scorer on a label set",
        description=(
            "Accuracy, AUC and Spearman (see c2t_reward.distil.scorer) of a saved scorer on the "
            "decisive labels of a label set over an observation buffer."
        ),
    )
    ev.add_argument("--scorer", required=True, help="scorer file from c2t fit-scorer")
    ev.add_argument("--buffer", required=True, help="observation buffer (.npz)")
    ev.add_argument("--labels", required=True, help="label set (.npz) over that buffer")
    ev.add_argument("--json", help="also write the metrics as JSON here")
    ev.set_defaults(handler=cmd_eval_scorer)


def main(argv: list[str] | None = None) -> int:
    """Run ``fit-scorer`` / ``eval-scorer`` on their own (``python -m c2t_reward.cli.scorer``).

    Args:
        argv: The arguments (without the program name); ``sys.argv[1:]`` by default.

    Returns:
        The exit code: 0 on success, 2 for a user error (bad option or file).
    """
    parser = argparse.ArgumentParser(
        prog="python -m c2t_reward.cli.scorer", description="C2T reward scorer commands."
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    register(commands)
    from c2t_env.cli import run_parser

    return run_parser(parser, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
