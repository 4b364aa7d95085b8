"""The preference set D_pref as the scorer's input: a label set over a buffer -> fit / evaluate.

A :class:`~c2t_reward.prefer.labels.LabelSet` indexes the observations of an
:class:`~c2t_reward.observe.buffer.ObservationBuffer`; :func:`fit_labels` and :func:`eval_labels`
turn
the two into the arguments of :func:`c2t_reward.distil.scorer.fit` and
:func:`c2t_reward.distil.scorer.evaluate`, so the pipeline, the CLI (``c2t fit-scorer``,
``c2t eval-scorer``) and the benchmarks all train and measure on the same pairs
(:func:`preference_pairs`):

* Orientation: each decisive pair is given preferred observation first, with label 1. The loss
  and the offline metrics do not depend on a pair's orientation (the model is exactly
  antisymmetric), but the seeded train/validation split does (observations are numbered in
  order of first appearance), so the orientation is fixed here, once.
* Captions: a buffer holds ``full`` captions, which a scorer reading ``full`` or
  ``caption_only`` captions reads as they are (the two variants render the same text); other
  caption variants are rendered from the records. A scorer that reads no captions gets none.
* Weights: the label set's template-frequency weights
(:func:`c2t_reward.prefer.labels.template_weights`).
* Fine-tuning and few-shot labels (the paper's city transfer, "1 % of the target city's
  preferences relabelled"): ``fit_labels(..., init=scorer)`` starts from a trained scorer (see
  :func:`c2t_reward.distil.scorer.fit`), and ``fraction=F, fraction_seed=S`` fits on a seeded
  fraction of the decisive labels (:func:`fraction_rows`); ``eval_labels(..., rows=...)``
  measures on chosen labels, e.g. the ones left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from c2t_reward.distil.scorer import (
    FitResult,
    Scorer,
    ScorerConfig,
    ScorerConfigError,
    ScorerInputError,
    evaluate,
    fit,
)

if TYPE_CHECKING:  # pragma: no cover
    from c2t_reward.observe.buffer import ObservationBuffer
    from c2t_reward.prefer.labels import LabelSet

#: Caption variants that read the buffer's (``full``) captions as they are.
_BUFFER_CAPTION_VARIANTS = ("full", "caption_only")


@dataclass(frozen=True)
class PreferencePairs:
    """The decisive pairs of a label set, in the form :func:`c2t_reward.distil.scorer.fit` takes.

    Attributes:
        records_a: ``structured[m]`` records of the preferred observations.
        records_b: ``structured[m]`` records of the rejected observations.
        captions_a: Their ``m`` captions in the scorer's caption variant (``None``: the scorer
            reads no captions).
        captions_b: Same for the rejected observations.
        labels: ``int64[m]`` all 1 (the first observation is preferred).
        weights: ``float64[m]`` the label set's weights.
    """

    records_a: np.ndarray
    records_b: np.ndarray
    captions_a: list[str] | None
    captions_b: list[str] | None
    labels: np.ndarray
    weights: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)

    def take(self, rows: np.ndarray) -> PreferencePairs:
        """The pairs at ``rows`` (``int[k]`` indices into these pairs)."""
        rows = np.asarray(rows, dtype=np.int64)
        return PreferencePairs(
            records_a=self.records_a[rows],
            records_b=self.records_b[rows],
            captions_a=None if self.captions_a is None else [self.captions_a[i] for i in rows],
            captions_b=None if self.captions_b is None else [self.captions_b[i] for i in rows],
            labels=self.labels[rows],
            weights=self.weights[rows],
        )


def fraction_rows(n: int, fraction: float, seed: int = 0) -> np.ndarray:
    """A seeded fraction of ``n`` decisive labels: sorted ``int64[k]`` row indices.

    ``k = max(1, round(fraction * n))`` rows, the first ``k`` of a seeded permutation of
    ``range(n)`` (``numpy.random.default_rng(seed)``): the same seed picks the same rows, and a
    larger fraction with the same seed holds every row of a smaller one.

    Args:
        n: Number of decisive labels (>= 1).
        fraction: In (0, 1]; 1 keeps every row.
        seed: The permutation's seed.

    Raises:
        ScorerConfigError: ``fraction`` is not in (0, 1].
        ScorerInputError: ``n`` < 1.
    """
    try:
        f = float(fraction)
    except (TypeError, ValueError):
        f = math.nan
    if not (0.0 < f <= 1.0):
        raise ScorerConfigError(f"label fraction must be in (0, 1], got {fraction!r}")
    if n < 1:
        raise ScorerInputError("no decisive labels to take a fraction of")
    k = max(1, round(f * n))
    return np.sort(np.random.default_rng(int(seed)).permutation(n)[:k]).astype(np.int64)


def preference_pairs(
    buffer: ObservationBuffer, labels: LabelSet, caption_variant: str | None
) -> PreferencePairs:
    """The decisive pairs of ``labels`` over ``buffer``, preferred observation first.

    Args:
        buffer: The observation buffer the label set indexes.
        labels: The label set (its ``a_idx``, ``b_idx``, ``label``, ``weight``).
        caption_variant: The caption variant the scorer reads, or ``None`` for one that reads
            no captions.
    """
    preferred, rejected = labels.preferred, labels.rejected
    captions_a = captions_b = None
    if caption_variant is not None:
        captions = buffer.captions
        if caption_variant not in _BUFFER_CAPTION_VARIANTS:
            from c2t_reward.observe.captions import render_captions

            used = np.union1d(preferred, rejected)
            rendered = np.empty(len(buffer), dtype=object)
            rendered[used] = render_captions(buffer.records[used], caption_variant)
            captions = rendered
        captions_a = [captions[i] for i in preferred]
        captions_b = [captions[i] for i in rejected]
    return PreferencePairs(
        records_a=buffer.records[preferred],
        records_b=buffer.records[rejected],
        captions_a=captions_a,
        captions_b=captions_b,
        labels=np.ones(len(preferred), dtype=np.int64),
        weights=np.asarray(labels.weight, dtype=np.float64),
    )


def fit_labels(
    buffer: ObservationBuffer,
    labels: LabelSet,
    config: ScorerConfig | None = None,
    *,
    init: Scorer | None = None,
    fraction: float | None = None,
    fraction_seed: int = 0,
) -> FitResult:
    """Train a scorer on the decisive labels of ``labels`` over ``buffer``.

    Args:
        buffer: The observation buffer the label set indexes.
        labels: The label set.
        config: Scorer options (:class:`~c2t_reward.distil.scorer.ScorerConfig`; defaults when
            ``None``); its variant and caption variant say which captions are read. With
            ``init``, its training options (:func:`~c2t_reward.distil.scorer.finetune_config`;
            ``init``'s config when ``None``).
        init: A trained scorer to fine-tune (its weights, tokenizer and numeric
            standardisation; see :func:`c2t_reward.distil.scorer.fit`); ``None``: from scratch.
        fraction: Fit on this seeded fraction of the decisive labels only
            (:func:`fraction_rows`); ``None``: all of them.
        fraction_seed: The seed of that fraction.

    Returns:
        What :func:`c2t_reward.distil.scorer.fit` returns (its ``n_train`` + ``n_val`` are the
        labels used).

    Raises:
        ScorerInputError: No decisive label, or inconsistent inputs.
        ScorerConfigError: Invalid options, or a fraction outside (0, 1].
    """
    if init is not None:
        from c2t_reward.distil.scorer import finetune_config

        config = finetune_config(init, config)
    config = config or ScorerConfig()
    pairs = preference_pairs(
        buffer, labels, config.caption_variant if config.uses_captions else None
    )
    if fraction is not None:
        pairs = pairs.take(fraction_rows(len(pairs), fraction, fraction_seed))
    return fit(
        pairs.records_a,
        pairs.records_b,
        pairs.captions_a,
        pairs.captions_b,
        pairs.labels,
        pairs.weights,
        config,
        init=init,
    )


def eval_labels(
    scorer: Scorer, buffer: ObservationBuffer, labels: LabelSet, rows: np.ndarray | None = None
) -> dict[str, float]:
    """Offline metrics (:func:`c2t_reward.distil.scorer.evaluate`) of ``scorer`` on the decisive
    labels of ``labels`` over ``buffer``, the captions in the scorer's caption variant.

    ``rows``: only these decisive labels (``int[k]`` indices, in the order of ``labels``; e.g.
    those :func:`fraction_rows` left out of a fine-tuning); ``None``: all of them."""
    pairs = preference_pairs(
        buffer, labels, scorer.caption_variant if scorer.config.uses_captions else None
    )
    if rows is not None:
        pairs = pairs.take(rows)
    # Observations are identified by content, as fit does (buffers repeat identical records).
    return evaluate(
        scorer,
        pairs.records_a,
        pairs.records_b,
        pairs.captions_a,
        pairs.captions_b,
        pairs.labels,
        pairs.weights,
    )


__all__ = ["PreferencePairs", "eval_labels", "fit_labels", "fraction_rows", "preference_pairs"]
