"""Scorer fusion: one intrinsic reward from several scorers, ``r_phi = sum_i w_i r_phi^i``.

The paper's city transfer (section ``sec:gen``, table ``tab:transfer``) fuses a source-city
scorer and a target-city scorer, ``r_phi = lambda r_phi^s + (1 - lambda) r_phi^t`` (the "Fusion
(50/50)" row: both weights 0.5). The paper writes the fusion on ``r_phi`` itself, and the mix
then treats ``r_phi`` as one intrinsic stream; so here the scorers' raw outputs are combined
*before* the per-stream z-score of :mod:`c2t_reward.shape.wrapper`: the wrapper sees one scorer
(:class:`FusedScorer`) and z-scores the fused score with one running mean and std. A
consequence: a scorer whose raw scores spread wider weighs more than its weight says (the
z-score rescales the sum, not each term); scorers fitted with the same Bradley-Terry temperature
and centring term have comparable scales.

The weights are used as given (they need not sum to 1; a weight may be 0, and that scorer is
then not called). :class:`FusedScorer` follows the wrapper's
:class:`~c2t_reward.shape.wrapper.Scorer` protocol, so it serves both
:class:`~c2t_reward.shape.wrapper.C2TReward` and the batched
:class:`~c2t_reward.shape.wrapper.RewardMix` of the TorchRL-native env path.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from c2t_reward.records import RewardError


class FusionError(RewardError):
    """Bad fusion arguments: no scorer, mismatched weights, a weight that is not finite."""


class FusedScorer:
    """``score(records) = sum_i weights[i] * scorers[i].score(records)``.

    Args:
        scorers: Objects with ``score(records) -> float64[n]`` (e.g.
            :class:`~c2t_reward.distil.scorer.Scorer`), at least one.
        weights: One finite weight per scorer.

    Raises:
        FusionError: No scorer, a scorer without ``score``, or weights that do not fit.
    """

    def __init__(self, scorers: Sequence[Any], weights: Sequence[float]) -> None:
        scorers = list(scorers)
        if not scorers:
            raise FusionError("scorer fusion needs at least one scorer")
        for i, s in enumerate(scorers):
            if not callable(getattr(s, "score", None)):
                raise FusionError(
                    f"fused scorer {i} must have a score(records) method, got {type(s).__name__}"
                )
        try:
            w = [float(x) for x in weights]
        except (TypeError, ValueError):
            raise FusionError(f"fusion weights must be numbers, got {weights!r}") from None
        if len(w) != len(scorers):
            raise FusionError(f"{len(scorers)} fused scorers need as many weights, got {len(w)}")
        if not all(math.isfinite(x) for x in w):
            raise FusionError(f"fusion weights must be finite, got {w}")
        self.scorers = scorers
        self.weights = tuple(w)

    def score(self, records: np.ndarray) -> np.ndarray:
        """``float64[n]``: the weighted sum of the scorers' scores of ``records``."""
        total = np.zeros(len(records), dtype=np.float64)
        for scorer, w in zip(self.scorers, self.weights, strict=True):
            if w == 0.0:
                continue
            s = np.asarray(scorer.score(records), dtype=np.float64)
            if s.shape != total.shape:
                raise RewardError(
                    f"fused scorer {type(scorer).__name__}.score() returned shape {s.shape} "
                    f"for {len(records)} records"
                )
            total += w * s
        return total

    def __repr__(self) -> str:
        parts = ", ".join(
            f"{w:g}*{type(s).__name__}" for s, w in zip(self.scorers, self.weights, strict=True)
        )
        return f"FusedScorer({parts})"


def load_fused_scorer(
    paths: Sequence[str | os.PathLike], weights: Sequence[float] | None = None
) -> FusedScorer:
    """Load scorer files (:meth:`~c2t_reward.distil.scorer.Scorer.load`) and fuse them.

    Args:
        paths: Scorer files from ``c2t fit-scorer``.
        weights: One weight per file; ``None`` or empty: equal weights ``1 / len(paths)``.

    Raises:
        FusionError: No path, or weights that do not fit.
        ScorerFileError: A file is missing or not a scorer.
    """
    from c2t_reward.distil.scorer import Scorer

    paths = list(paths)
    if not paths:
        raise FusionError("scorer fusion needs at least one scorer file")
    if not weights:
        weights = [1.0 / len(paths)] * len(paths)
    if len(weights) != len(paths):
        raise FusionError(f"{len(paths)} scorer files need as many weights, got {len(weights)}")
    return FusedScorer([Scorer.load(p) for p in paths], weights)


__all__ = ["FusedScorer", "FusionError", "load_fused_scorer"]
