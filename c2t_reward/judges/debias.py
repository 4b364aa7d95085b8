"""Ask a judge each pair in both orders and keep a label only when the two answers agree.

Small and even mid-sized LLMs tend to answer by position ("1" whatever the captions say). A pair
``(c1, c2)`` is asked as ``(c1, c2)`` and as ``(c2, c1)``; its label is decisive only when the
answers name the same caption: ``1`` then ``2`` (the first caption is better) or ``2`` then ``1``
(the second is). A judge that always answers ``1`` thus yields no decisive label at all.

This module holds no storage: the label store calls :func:`judge_both_orders` and keeps what it
returns.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from c2t_reward.judges.base import Judge, Verdict


@dataclass(frozen=True)
class BothOrders:
    """One pair asked in both orders.

    Attributes:
        caption_1: The pair's first caption (as given).
        caption_2: The pair's second caption (as given).
        forward: The judge's answer for ``(caption_1, caption_2)``.
        swapped: The judge's answer for ``(caption_2, caption_1)``.
    """

    caption_1: str
    caption_2: str
    forward: Verdict
    swapped: Verdict

    @property
    def label(self) -> Verdict:
        """1 or 2 (which of ``caption_1``/``caption_2`` is better) when both orders agree."""
        if self.forward == 1 and self.swapped == 2:
            return 1
        if self.forward == 2 and self.swapped == 1:
            return 2
        return None

    @property
    def decisive(self) -> bool:
        """Whether both orders agree on the better caption."""
        return self.label is not None

    @property
    def answered(self) -> bool:
        """Whether the judge gave an answer (not ``None``) in both orders."""
        return self.forward is not None and self.swapped is not None


@dataclass(frozen=True)
class BothOrdersStats:
    """Summary of a batch of :class:`BothOrders` (``nan`` where a ratio has nothing to count).

    Attributes:
        n_pairs: Number of pairs.
        decisive_rate: Share of pairs whose two orders agree (the labels that are kept).
        order_agreement: Among pairs answered in both orders, the share that agree.
        position_bias_rate: Share of "1" among all non-None answers (0.5 for an unbiased judge,
            1.0 for one that always answers "1").
        label_balance: Among decisive labels, the share that are 1.
        undecided_rate: Share of single answers that were ``None``.
    """

    n_pairs: int
    decisive_rate: float
    order_agreement: float
    position_bias_rate: float
    label_balance: float
    undecided_rate: float


def judge_both_orders(
    judge: Judge, prompt: str, pairs: Sequence[tuple[str, str]]
) -> list[BothOrders]:
    """Ask ``judge`` every pair in both orders.

    All ``2 * len(pairs)`` questions go through one ``judge_many`` call, so judges with
    concurrency or batching use it.

    Args:
        judge: Any judge.
        prompt: The prompt template (see :mod:`c2t_reward.judges`).
        pairs: ``(caption_1, caption_2)`` pairs.

    Returns:
        One :class:`BothOrders` per pair, in order.
    """
    questions: list[tuple[str, str]] = []
    for caption_1, caption_2 in pairs:
        questions.append((caption_1, caption_2))
        questions.append((caption_2, caption_1))
    answers = judge.judge_many(prompt, questions)
    if len(answers) != len(questions):
        raise RuntimeError(
            f"judge {judge.name!r} returned {len(answers)} answers for {len(questions)} questions"
        )
    return [
        BothOrders(caption_1, caption_2, answers[2 * i], answers[2 * i + 1])
        for i, (caption_1, caption_2) in enumerate(pairs)
    ]


def both_orders_stats(results: Sequence[BothOrders]) -> BothOrdersStats:
    """Decisive rate, order agreement, position bias and label balance of ``results``."""
    n_pairs = len(results)
    decisive = [r for r in results if r.decisive]
    answered = sum(r.answered for r in results)
    answers = [a for r in results for a in (r.forward, r.swapped)]
    given = [a for a in answers if a is not None]
    return BothOrdersStats(
        n_pairs=n_pairs,
        decisive_rate=_ratio(len(decisive), n_pairs),
        order_agreement=_ratio(len(decisive), answered),
        position_bias_rate=_ratio(sum(a == 1 for a in given), len(given)),
        label_balance=_ratio(sum(r.label == 1 for r in decisive), len(decisive)),
        undecided_rate=_ratio(len(answers) - len(given), len(answers)),
    )


def _ratio(count: int, total: int) -> float:
    return count / total if total else math.nan
