"""The learned reward r_phi: a Bradley-Terry scorer over caption tokens and numerics (paper §4.3).

Model (paper eq. ``rphi_def``)
------------------------------
``r_phi(o) = f_phi(tok(c), x(o))``, with three variants (the caption ablation, table
``caption_ablation``):

* ``fusion`` (default): a caption encoder and a numeric encoder, concatenated, then a head;
* ``caption_only``: the caption encoder alone;
* ``numeric_only``: the numeric encoder alone (no caption is rendered or read).

The *caption encoder* reads the tokens of :mod:`c2t_reward.distil.tokenizer` (words and unit symbols
as ids, numbers as sign/log-magnitude bucket ids plus their value as float features). Its first
layer is a 1-D convolution over the one-hot tokens (window ``conv_kernel = 5``: a number token
sees the two label words before it and the unit after it, ``queue N [3] veh ;``, which binds a
value to its slot whatever the slot order, as the ``shuffled_no_units`` ablation needs), plus a
linear map of the token's own value features and a learned position code, then a ReLU; then
``n_layers`` pre-norm transformer blocks (``n_attn_heads`` heads; none by default, see below);
then the mean over the real tokens and a LayerNorm. Each token thus contributes a learned,
slot-dependent nonlinear function of its value; the head combines the slots.
``n_layers = 1`` adds self-attention between the ~90 tokens of a caption, for judges whose
preferences hinge on interactions between slots; on the reward wrapper's per-step path it costs
about 3 times the default's inference time at a batch of 12 records and 9 times at 196.

The *numeric encoder* reads ``x(o)``: by default the paper's set ``{p_i, d, TTC_p10, TTC_p50,
h_brake}`` (:data:`DEFAULT_NUMERIC_FIELDS`; a missing TTC becomes the 50 s cap plus a "missing"
indicator column), standardised with means and standard deviations fitted on the training
observations, through ``Linear(F, d) + SiLU``. The head is ``Linear(., d) + SiLU + Linear(d,
n_heads)``; the ``n_heads`` outputs are combined with the fixed ``head_weights`` (the paper's
"prompt-specific heads combined linearly"; one head by default). With ``d_model = 32`` and the
~70 words of the caption schema, the fusion model has about 18 k parameters, 16 k of them
embedding rows (5 window offsets x the vocabulary, and 160 positions).

The scorer variant says which inputs the model reads; the *caption* variant
(``caption_variant``: ``full``, ``shuffled_no_units``, ``numeric_only``, ...; see
:mod:`c2t_reward.observe.captions`) says how the captions it reads are rendered. The paper's
"Shuffled / No-units" row is ``fusion`` on ``shuffled_no_units`` captions.

Loss (paper eqs. ``bt_lik``, ``bt_loss_full``)
----------------------------------------------
``p(y=1 | c1, c2) = sigmoid((r1 - r2) / tau_BT)`` and the loss is ``-sum_i w_i log p(y_i) +
eta ||phi||^2 + zeta (E[r])^2`` (:func:`bt_loss`), with ``E[r]`` the mean score of the distinct
observations of the batch. The paper defines ``w`` only up to a constant (``w ∝ 1/nu``); we fix
it so that the training weights sum to one (the NLL is a weighted mean, and ``eta``, ``zeta``
mean the same whatever the data-set size). A minibatch of ``B`` of the ``N`` training pairs uses
``w_i N / B``, an unbiased estimate of the full-data sum. The ``l2`` term is explicit (over every
parameter), not an optimiser's weight decay.

Training (:func:`fit`)
----------------------
Seeded (NumPy split, torch initialisation and minibatch order; one torch thread by default), so
the same data and config give bit-identical weights. A seeded split of the *pairs* into training
and validation, with every repeat of a pair of observations on the same side (an observation may
appear on both sides: the split measures agreement on unseen judgements, as the paper's offline
metrics do). Observations are identified by content (record bytes and caption), so identical
observations from two episodes count as one. Minibatches; Adam; early stopping on the
validation loss (the full eq. ``bt_loss_full`` on the validation pairs) with ``patience``, keeping
the best epoch's weights.

Offline metrics (:func:`preference_metrics`)
--------------------------------------------
* ``accuracy``: fraction of pairs where ``sign(r1 - r2)`` agrees with the label (a tie: 1/2).
* ``auc``: ROC AUC of ``Δr = r1 - r2`` as a classifier of ``y = 1``, over the pairs in *both*
  orientations (``(Δr, y)`` and ``(-Δr, 3 - y)``: the same judgement, as the model is
  antisymmetric). This makes the AUC independent of the random orientation of the pairs and
  defined even when every label is 1. Mann-Whitney with mid-ranks for ties.
* ``spearman``: the Spearman rank correlation, over the held-out observations, between the
  scorer's ``r(o)`` and ``o``'s empirical win rate over its held-out comparisons
  (``(wins + ties / 2) / comparisons``). The AUC asks "does Δr predict each judgement"; this asks
  "does r order the observations as the judge's verdicts do", i.e. whether r is usable as a
  *reward* (a scale), not only as a pairwise classifier. A win rate from few comparisons is
  noisy (one comparison gives 0 or 1), which lowers the correlation but does not bias its sign;
  ``spearman_n`` reports how many observations it is over. Mid-ranks (Pearson of ranks).

Inference (:meth:`Scorer.score`)
--------------------------------
``score(records, captions=None) -> float64[n]``: the protocol the reward wrapper calls at every
decision step. Eval mode, no autograd, frozen parameters; captions are rendered with the caption
variant the scorer was trained on when not given (not at all for ``numeric_only``). A record's
score does not depend on the rest of the batch (up to float rounding).

Given records alone, ``score`` runs the compiled path of :mod:`c2t_reward.distil.fastscore` when the
scorer has one (the default fusion scorer does): the same tokens as the rendered captions, built
from the record values in one numba kernel with the frozen network, about 10 times cheaper than
rendering, tokenizing and calling torch at the wrapper's batch sizes. ``backend="torch"`` runs
the reference path; the two agree up to float32 rounding (the tests bound it). The scorer is
the one dispatcher between the two: it feeds the compiled path :meth:`RewardNet.export` (a
:class:`~c2t_reward.distil.fastscore.FrozenNet` of named arrays) and runs the torch path on whatever
the compiled path declines (records lacking a caption field, or with a non-finite required
value, where torch raises the precise error). :mod:`c2t_reward.distil.fastscore` imports nothing
from this module.

Files (:meth:`Scorer.save`, :meth:`Scorer.load`)
------------------------------------------------
One ``torch.save`` file of plain containers and tensors (loaded with ``weights_only=True``):
format tag, config, state dict, vocabulary, numeric standardisation, the caption variant and
schema hash it was trained on, and its offline metrics. Loading checks all of it and raises
:class:`ScorerFileError` naming the file. Format ``c2t-scorer/2`` names the numeric encoder's
and the head's layers (``numeric_proj``, ``head_hidden``, ``head_out``); files of format
``c2t-scorer/1`` (the same layers as ``nn.Sequential`` entries) are read too, their keys renamed
(:meth:`RewardNet.upgrade_state_dict`), with the same weights and scores.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import pickle
import time
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from c2t_reward.distil.tokenizer import VALUE_FEATURES, EncodedCaptions, Tokenizer
from c2t_reward.records import APPROACHES, TTC_CAP, RewardError

if TYPE_CHECKING:  # pragma: no cover
    from c2t_reward.distil.fastscore import CompiledScorer, FrozenNet

#: Format tag of a saved scorer file.
SCORER_FORMAT = "c2t-scorer/2"
#: The earlier format, still read: the same contents, with the network's numeric encoder and
#: head stored as ``nn.Sequential`` layers (see :meth:`RewardNet.upgrade_state_dict`).
SCORER_FORMAT_V1 = "c2t-scorer/1"

#: Scorer variants (the caption ablation).
VARIANTS: tuple[str, ...] = ("fusion", "numeric_only", "caption_only")

#: The paper's numerics x(o) (eq. ``rphi_def``): pressures, delay, TTC p10/p50, harsh brakes.
DEFAULT_NUMERIC_FIELDS: tuple[str, ...] = (
    "pressure",
    "delay",
    "ttc_p10",
    "ttc_p50",
    "harsh_brakes",
)

#: Fields that may be NaN (missing), with the value that stands in for NaN. A missing TTC means
#: no follower was closing on its leader: the safest case, the cap (as the pairing does).
OPTIONAL_FIELDS: dict[str, float] = {
    "ttc_p10": TTC_CAP,
    "ttc_p50": TTC_CAP,
    "near_speed": 0.0,
    "near_acc": 0.0,
    "near_distance": 0.0,
}

_TTC_FIELDS = ("ttc_p10", "ttc_p50")
_INFERENCE_CHUNK = 1024


class ScorerError(RewardError):
    """Base class of the scorer's user errors."""


class ScorerConfigError(ScorerError):
    """A scorer option is invalid (the message names the option)."""


class ScorerInputError(ScorerError):
    """Training or scoring inputs are inconsistent (lengths, labels, weights, fields)."""


class ScorerFileError(ScorerError):
    """A scorer file is missing, unreadable or incompatible.

    Attributes:
        file: The file.
    """

    def __init__(self, file: str | os.PathLike, reason: str) -> None:
        self.file = str(file)
        super().__init__(f"{file}: {reason}")


# --------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class ScorerConfig:
    """Model and training options of the scorer (every field has a one-line meaning).

    Attributes:
        variant: ``fusion``, ``caption_only`` or ``numeric_only`` (:data:`VARIANTS`).
        caption_variant: Caption variant the captions are rendered with (``full``,
            ``shuffled_no_units``, ...; see :mod:`c2t_reward.observe.captions`).
        numeric_fields: Record fields of ``x(o)``; per-approach fields give 4 columns.
        d_model: Width of embeddings and hidden layers.
        n_layers: Transformer blocks of the caption encoder.
        n_attn_heads: Attention heads per block (must divide ``d_model``).
        conv_kernel: Window of the caption encoder's token convolution (odd).
        max_tokens: Captions are truncated to this many tokens.
        min_token_count: Words seen fewer times in the training captions map to ``<unk>``.
        dropout: Dropout in the encoder and head (0 = none).
        n_heads: Score heads, combined linearly with ``head_weights``.
        head_weights: Weights of the heads (default: ``1 / n_heads`` each).
        tau: Bradley-Terry temperature ``tau_BT`` (> 0).
        eta: Weight of the l2 penalty ``eta ||phi||^2``.
        zeta: Weight of the centering term ``zeta (E[r])^2``.
        lr: Adam learning rate.
        batch_size: Pairs per minibatch.
        epochs: Maximum epochs (0 only when fine-tuning: ``fit(init=...)`` then keeps the
            initial scorer's weights).
        patience: Epochs without a better validation loss before stopping.
        val_fraction: Fraction of the pairs held out for validation (0 = none, no early stop).
        seed: Seed of the split, the initialisation and the minibatch order.
        num_threads: Torch threads while fitting (``None`` = leave as is); 1 for determinism.
        progress: Show a tqdm progress bar over epochs.
    """

    variant: str = "fusion"
    caption_variant: str = "full"
    numeric_fields: tuple[str, ...] = DEFAULT_NUMERIC_FIELDS
    d_model: int = 32
    n_layers: int = 0
    n_attn_heads: int = 2
    conv_kernel: int = 5
    max_tokens: int = 160
    min_token_count: int = 1
    dropout: float = 0.0
    n_heads: int = 1
    head_weights: tuple[float, ...] | None = None
    tau: float = 1.0
    eta: float = 1e-5
    zeta: float = 1e-3
    lr: float = 3e-3
    batch_size: int = 64
    epochs: int = 60
    patience: int = 6
    val_fraction: float = 0.2
    seed: int = 0
    num_threads: int | None = 1
    progress: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "numeric_fields", tuple(self.numeric_fields))
        if self.head_weights is not None:
            object.__setattr__(self, "head_weights", tuple(float(w) for w in self.head_weights))
        checks: list[tuple[str, bool, str]] = [
            ("variant", self.variant in VARIANTS, f"one of {', '.join(VARIANTS)}"),
            ("caption_variant", bool(self.caption_variant), "a caption variant name"),
            ("d_model", self.d_model >= 2, "an integer >= 2"),
            ("n_layers", self.n_layers >= 0, "an integer >= 0"),
            ("n_attn_heads", self.n_attn_heads >= 1, "an integer >= 1"),
            (
                "n_attn_heads",
                self.d_model % max(self.n_attn_heads, 1) == 0,
                f"a divisor of d_model ({self.d_model})",
            ),
            ("conv_kernel", self.conv_kernel >= 1 and self.conv_kernel % 2 == 1, "an odd int"),
            ("max_tokens", self.max_tokens >= 1, "an integer >= 1"),
            ("min_token_count", self.min_token_count >= 1, "an integer >= 1"),
            ("dropout", 0.0 <= self.dropout < 1.0, "in [0, 1)"),
            ("n_heads", self.n_heads >= 1, "an integer >= 1"),
            ("tau", self.tau > 0 and math.isfinite(self.tau), "a finite number > 0"),
            ("eta", self.eta >= 0 and math.isfinite(self.eta), "a finite number >= 0"),
            ("zeta", self.zeta >= 0 and math.isfinite(self.zeta), "a finite number >= 0"),
            ("lr", self.lr > 0 and math.isfinite(self.lr), "a finite number > 0"),
            ("batch_size", self.batch_size >= 1, "an integer >= 1"),
            # 0 only makes sense when fine-tuning (fit(init=...) keeps the initial weights)
            ("epochs", self.epochs >= 0, "an integer >= 0"),
            ("patience", self.patience >= 1, "an integer >= 1"),
            ("val_fraction", 0.0 <= self.val_fraction < 1.0, "in [0, 1)"),
            ("num_threads", self.num_threads is None or self.num_threads >= 1, "None or >= 1"),
        ]
        if self.variant != "caption_only":
            checks.append(
                ("numeric_fields", len(self.numeric_fields) > 0, "at least one record field")
            )
        if self.head_weights is not None:
            checks.append(
                (
                    "head_weights",
                    len(self.head_weights) == self.n_heads
                    and all(math.isfinite(w) for w in self.head_weights),
                    f"{self.n_heads} finite number(s), one per head",
                )
            )
        for key, ok, expected in checks:
            if not ok:
                raise ScorerConfigError(
                    f"scorer option {key!r} must be {expected}, got {getattr(self, key)!r}"
                )

    @property
    def uses_captions(self) -> bool:
        """Whether the model reads caption tokens."""
        return self.variant in ("fusion", "caption_only")

    @property
    def uses_numerics(self) -> bool:
        """Whether the model reads the numerics ``x(o)``."""
        return self.variant in ("fusion", "numeric_only")

    def resolved_head_weights(self) -> tuple[float, ...]:
        """The head weights, defaulting to ``1 / n_heads`` each."""
        return self.head_weights or (1.0 / self.n_heads,) * self.n_heads

    def to_dict(self) -> dict[str, Any]:
        """Plain-container form (lists for tuples), for saving."""
        out = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScorerConfig:
        """Inverse of :meth:`to_dict`.

        Raises:
            ScorerConfigError: Unknown keys or invalid values.
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ScorerConfigError(f"unknown scorer option(s) {', '.join(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)


# ------------------------------------------------------------------------------- numerics
def _require_records(records: Any, fields: Iterable[str], what: str = "records") -> np.ndarray:
    if isinstance(records, np.void):
        records = np.asarray(records).reshape(1)
    if not isinstance(records, np.ndarray) or records.dtype.names is None or records.ndim != 1:
        raise ScorerInputError(f"{what} must be a 1-D NumPy structured array of records")
    missing = [f for f in fields if f not in records.dtype.names]
    if missing:
        raise ScorerInputError(f"{what} lack the field(s) {', '.join(missing)}")
    return records


class NumericColumn(NamedTuple):
    """Where one column of ``x(o)`` comes from (:meth:`NumericFeatures.column_sources`).

    Attributes:
        field: The record field.
        index: The element of the field (0 for a scalar field; the approach of a per-approach
            one).
        width: Elements of the field (1, or 4 per-approach).
        missing: The column is the field's missing indicator (1 where the value is NaN).
        fill: What a NaN value reads (NaN: the field is required; NaN for an indicator).
        cap: Larger values read as this (inf: no cap).
    """

    field: str
    index: int
    width: int
    missing: bool
    fill: float
    cap: float


class NumericFeatures:
    """``x(o)``: record fields as standardised columns, with missing indicators.

    Per-approach fields give one column per approach (``pressure[N]`` ...). A field of
    :data:`OPTIONAL_FIELDS` gets its NaNs replaced (TTC: the cap, also applied to larger values)
    and one ``missing`` indicator column per column. Columns are standardised with the training
    mean and standard deviation (a constant column keeps its scale: std 1).

    Args:
        fields: Record fields, in order.
        mean: ``float64[n_columns]`` training means.
        std: ``float64[n_columns]`` training standard deviations (> 0).
        widths: Columns per field (1 or 4); taken from the records by :meth:`fit`.
    """

    def __init__(
        self,
        fields: Sequence[str],
        mean: np.ndarray,
        std: np.ndarray,
        widths: Sequence[int],
    ) -> None:
        self.fields = tuple(fields)
        self.widths = tuple(int(w) for w in widths)
        self.mean = np.asarray(mean, dtype=np.float64)
        self.std = np.asarray(std, dtype=np.float64)
        self.columns = self._column_names()
        if self.mean.shape != (len(self.columns),) or self.std.shape != self.mean.shape:
            raise ValueError(
                f"numeric standardisation has {self.mean.shape} means and {self.std.shape} stds "
                f"for {len(self.columns)} columns"
            )
        if not (np.all(np.isfinite(self.mean)) and np.all(self.std > 0)):
            raise ValueError("numeric standardisation must be finite with positive stds")

    def column_sources(self) -> list[NumericColumn]:
        """Where each column comes from, in column order (the compiled path computes ``x(o)``
        from these rules; :meth:`transform` applies the same ones)."""
        out: list[NumericColumn] = []
        for fld, width in zip(self.fields, self.widths, strict=True):
            fill = OPTIONAL_FIELDS.get(fld, math.nan)
            cap = TTC_CAP if fld in _TTC_FIELDS else math.inf
            out += [NumericColumn(fld, k, width, False, fill, cap) for k in range(width)]
            if fld in OPTIONAL_FIELDS:
                indicator = (True, math.nan, math.inf)
                out += [NumericColumn(fld, k, width, *indicator) for k in range(width)]
        return out

    def _column_names(self) -> list[str]:
        names: list[str] = []
        for fld, width in zip(self.fields, self.widths, strict=True):
            subs = [fld] if width == 1 else [f"{fld}[{APPROACHES[i]}]" for i in range(width)]
            names += subs
            if fld in OPTIONAL_FIELDS:
                names += [f"{s}_missing" for s in subs]
        return names

    @staticmethod
    def _raw(records: np.ndarray, fields: Sequence[str]) -> tuple[np.ndarray, list[int]]:
        n = len(records)
        blocks: list[np.ndarray] = []
        widths: list[int] = []
        for fld in fields:
            value = np.asarray(records[fld], dtype=np.float64).reshape(n, -1)
            widths.append(value.shape[1])
            if fld in OPTIONAL_FIELDS:
                missing = np.isnan(value)
                value = np.where(missing, OPTIONAL_FIELDS[fld], value)
                if fld in _TTC_FIELDS:
                    value = np.minimum(value, TTC_CAP)
                blocks += [value, missing.astype(np.float64)]
            else:
                if not np.all(np.isfinite(value)):
                    bad = int(np.flatnonzero(~np.all(np.isfinite(value), axis=1))[0])
                    raise ScorerInputError(
                        f"record field {fld!r} is not finite (first at row {bad}); only "
                        f"{', '.join(OPTIONAL_FIELDS)} may be NaN"
                    )
                blocks.append(value)
        return (np.concatenate(blocks, axis=1) if blocks else np.zeros((n, 0))), widths

    @classmethod
    def fit(cls, records: np.ndarray, fields: Sequence[str]) -> NumericFeatures:
        """Fit the standardisation on ``records`` (the training observations)."""
        records = _require_records(records, fields)
        raw, widths = cls._raw(records, fields)
        mean = raw.mean(axis=0) if len(raw) else np.zeros(raw.shape[1])
        std = raw.std(axis=0) if len(raw) else np.ones(raw.shape[1])
        std = np.where(std > 1e-12, std, 1.0)
        return cls(fields, mean, std, widths)

    def transform(self, records: np.ndarray) -> np.ndarray:
        """``float32[n, n_columns]`` standardised columns of ``records``."""
        records = _require_records(records, self.fields)
        raw, widths = self._raw(records, self.fields)
        if tuple(widths) != self.widths:
            raise ScorerInputError(
                f"record fields {self.fields} have widths {tuple(widths)}, the scorer was "
                f"fitted on {self.widths}"
            )
        return ((raw - self.mean) / self.std).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        """Plain-container form, for saving."""
        return {
            "fields": list(self.fields),
            "widths": list(self.widths),
            "mean": [float(v) for v in self.mean],
            "std": [float(v) for v in self.std],
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> NumericFeatures:
        """Inverse of :meth:`state_dict`."""
        return cls(
            state["fields"], np.array(state["mean"]), np.array(state["std"]), state["widths"]
        )


# ---------------------------------------------------------------------------------- model
class _EncoderBlock(nn.Module):
    """Pre-norm transformer block (self-attention over real tokens, then a feed-forward)."""

    def __init__(self, width: int, n_attn_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_attn_heads = n_attn_heads
        self.norm1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width)
        self.ff = nn.Sequential(nn.Linear(width, 2 * width), nn.SiLU(), nn.Linear(2 * width, width))
        self.drop = nn.Dropout(dropout)

    def forward(self, h: torch.Tensor, attend: torch.Tensor) -> torch.Tensor:
        b, length, width = h.shape
        q, k, v = (
            self.qkv(self.norm1(h))
            .view(b, length, 3, self.n_attn_heads, width // self.n_attn_heads)
            .permute(2, 0, 3, 1, 4)
        )
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attend)
        h = h + self.drop(self.out(a.transpose(1, 2).reshape(b, length, width)))
        return h + self.drop(self.ff(self.norm2(h)))


class RewardNet(nn.Module):
    """``f_phi``: caption encoder and/or numeric encoder, then the score heads.

    The caption encoder's first layer is a 1-D convolution over the one-hot tokens (window
    ``conv_kernel``), plus a linear map of the token's own value features and a learned
    position code, then a ReLU. As the input is one-hot, that convolution is a sum of embedding
    rows, one table per window offset, so it runs as a single ``EmbeddingBag`` look-up (the
    reward wrapper calls this at every decision step).

    Args:
        config: The scorer config (variant and sizes).
        vocab_size: Tokens in the tokenizer's vocabulary (caption variants).
        n_numeric: Columns of ``x(o)`` (numeric variants).
    """

    def __init__(self, config: ScorerConfig, vocab_size: int = 0, n_numeric: int = 0) -> None:
        super().__init__()
        d = config.d_model
        self.uses_captions = config.uses_captions
        self.uses_numerics = config.uses_numerics
        width_in = 0
        if self.uses_captions:
            self.window = config.conv_kernel
            # One table per window offset, stacked: row offset * vocab_size + token id.
            self.context = nn.EmbeddingBag(self.window * vocab_size, d, mode="sum")
            nn.init.normal_(self.context.weight, std=1.0 / math.sqrt(self.window))
            self.register_buffer(
                "offset_rows",
                torch.arange(self.window, dtype=torch.int64) * vocab_size,
                persistent=False,
            )
            self.value_proj = nn.Linear(len(VALUE_FEATURES), d)
            self.position = nn.Embedding(config.max_tokens, d)
            nn.init.normal_(self.position.weight, std=0.1)
            self.blocks = nn.ModuleList(
                _EncoderBlock(d, config.n_attn_heads, config.dropout)
                for _ in range(config.n_layers)
            )
            self.norm = nn.LayerNorm(d)
            width_in += d
        if self.uses_numerics:
            self.numeric_proj = nn.Linear(n_numeric, d)  # then SiLU
            width_in += d
        self.head_hidden = nn.Linear(width_in, d)  # then SiLU
        # No Dropout module at all when it is off: every module call counts at batch 12.
        self.head_dropout = nn.Dropout(config.dropout) if config.dropout else None
        self.head_out = nn.Linear(d, config.n_heads)
        self.register_buffer(
            "head_weights",
            torch.tensor(config.resolved_head_weights(), dtype=torch.float32),
            persistent=False,
        )

    def encode_captions(
        self, ids: torch.Tensor, values: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """``float32[b, d]`` caption summaries (mean over the real tokens).

        Args:
            ids: ``int64[b, length]`` token ids (0 = padding), ``length <= max_tokens``.
            values: ``float32[b, length, 3]`` value features.
            mask: ``bool[b, length]``, True on real tokens.
        """
        b, length = ids.shape
        half = self.window // 2
        # Beyond a caption's end its neighbours are <pad> (id 0) whether it is scored alone or
        # padded in a batch, so a real token's features never depend on the batch. Padded
        # positions get features too; the pooling (and the attention) leaves them out.
        context = F.pad(ids, (half, half)).unfold(1, self.window, 1) + self.offset_rows
        h = self.context(context.reshape(b * length, self.window)).view(b, length, -1)
        # In place and ReLU: this is the per-token work of the reward wrapper's per-step path
        # (~1000 tokens for 12 records), where this torch build's GELU costs 10 times more.
        h.add_(self.value_proj(values)).add_(self.position.weight[:length]).relu_()
        if len(self.blocks):
            attend = mask[:, None, None, :]
            for block in self.blocks:
                h = block(h, attend)
        share = mask.to(h.dtype)
        share = share / share.sum(dim=1, keepdim=True).clamp(min=1.0)
        return self.norm(torch.bmm(share[:, None, :], h)[:, 0])

    def forward_heads(
        self,
        ids: torch.Tensor | None,
        values: torch.Tensor | None,
        mask: torch.Tensor | None,
        numerics: torch.Tensor | None,
    ) -> torch.Tensor:
        """``float32[b, n_heads]`` head scores."""
        parts = []
        if self.uses_captions:
            parts.append(self.encode_captions(ids, values, mask))
        if self.uses_numerics:
            parts.append(F.silu(self.numeric_proj(numerics)))
        h = F.silu(self.head_hidden(parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)))
        if self.head_dropout is not None:
            h = self.head_dropout(h)
        return self.head_out(h)

    def forward(
        self,
        ids: torch.Tensor | None,
        values: torch.Tensor | None,
        mask: torch.Tensor | None,
        numerics: torch.Tensor | None,
    ) -> torch.Tensor:
        """``float32[b]`` scores ``r_phi(o)`` (heads combined with ``head_weights``)."""
        return self.forward_heads(ids, values, mask, numerics) @ self.head_weights

    def export(self) -> FrozenNet:
        """The frozen network as contiguous float32 arrays, read from the named layers: what
        the compiled path (:mod:`c2t_reward.distil.fastscore`) runs.

        The attention blocks (``n_layers >= 1``) are not exported: such a net has no compiled
        path (:func:`c2t_reward.distil.fastscore.unsupported_reason`).
        """
        from c2t_reward.distil.fastscore import FrozenNet

        d = self.head_hidden.out_features
        empty = np.zeros((0, d), dtype=np.float32)
        caption: dict[str, Any] = {}
        numeric: dict[str, Any] = {}
        if self.uses_captions:
            caption = {
                "window": int(self.window),
                "vocab_size": int(self.context.weight.shape[0] // self.window),
                "context": _f32(self.context.weight),
                "value_w": _f32(self.value_proj.weight),
                "value_b": _f32(self.value_proj.bias),
                "position": _f32(self.position.weight),
                "norm_w": _f32(self.norm.weight),
                "norm_b": _f32(self.norm.bias),
                "norm_eps": float(self.norm.eps),
            }
        if self.uses_numerics:
            numeric = {
                "numeric_w": _f32(self.numeric_proj.weight),
                "numeric_b": _f32(self.numeric_proj.bias),
            }
        return FrozenNet(
            uses_captions=bool(self.uses_captions),
            uses_numerics=bool(self.uses_numerics),
            window=caption.get("window", 0),
            vocab_size=caption.get("vocab_size", 0),
            context=caption.get("context", empty),
            value_w=caption.get("value_w", np.zeros((0, len(VALUE_FEATURES)), np.float32)),
            value_b=caption.get("value_b", np.zeros(0, np.float32)),
            position=caption.get("position", empty),
            norm_w=caption.get("norm_w", np.zeros(0, np.float32)),
            norm_b=caption.get("norm_b", np.zeros(0, np.float32)),
            norm_eps=caption.get("norm_eps", 0.0),
            numeric_w=numeric.get("numeric_w", np.zeros((d, 0), np.float32)),
            numeric_b=numeric.get("numeric_b", np.zeros(0, np.float32)),
            head_hidden_w=_f32(self.head_hidden.weight),
            head_hidden_b=_f32(self.head_hidden.bias),
            head_out_w=_f32(self.head_out.weight),
            head_out_b=_f32(self.head_out.bias),
            head_weights=_f32(self.head_weights),
        )

    @staticmethod
    def upgrade_state_dict(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A state dict of the ``c2t-scorer/1`` layout (``numeric`` and ``head`` were
        ``nn.Sequential``: ``numeric.0``, ``head.0`` and the head's last layer ``head.2`` or,
        with dropout, ``head.3``) in today's names (``numeric_proj``, ``head_hidden``,
        ``head_out``). Other keys are kept."""
        out = {}
        for key, value in state.items():
            prefix, _, rest = key.partition(".")
            if prefix in ("numeric", "head") and "." in rest:
                index, _, name = rest.partition(".")
                if prefix == "numeric":
                    key = f"numeric_proj.{name}"
                else:
                    key = f"{'head_hidden' if index == '0' else 'head_out'}.{name}"
            out[key] = value
        return out


def _f32(t: torch.Tensor) -> np.ndarray:
    """A tensor as a C-contiguous float32 array (a copy)."""
    return np.ascontiguousarray(t.detach().cpu().numpy().astype(np.float32))


# ----------------------------------------------------------------------------------- loss
def bt_loss(
    r1: torch.Tensor,
    r2: torch.Tensor,
    y: torch.Tensor,
    w: torch.Tensor,
    tau: float,
    params: Iterable[torch.Tensor] = (),
    eta: float = 0.0,
    r_all: torch.Tensor | None = None,
    zeta: float = 0.0,
) -> torch.Tensor:
    """The loss of paper eq. ``bt_loss_full``.

    ``L = -sum_i w_i log p(y_i | o1_i, o2_i) + eta sum_p ||p||^2 + zeta mean(r_all)^2`` with
    ``p(y=1) = sigmoid((r1 - r2) / tau)`` and ``p(y=2) = 1 - p(y=1)``.

    Args:
        r1: ``float[n]`` scores of the first observations.
        r2: ``float[n]`` scores of the second observations.
        y: ``int[n]`` labels in {1, 2}.
        w: ``float[n]`` pair weights (used as given: the caller normalises them).
        tau: Temperature ``tau_BT`` > 0.
        params: Parameters of the l2 penalty (``model.parameters()``).
        eta: Weight of the l2 penalty.
        r_all: Scores of the batch's observations for the centering term (``None``: no term).
        zeta: Weight of the centering term.

    Returns:
        The scalar loss.
    """
    sign = torch.where(y == 1, 1.0, -1.0).to(r1.dtype)
    # log p(y) = log sigmoid(+-Δr / tau), in its stable form; exactly the same for (a, b, 1)
    # and (b, a, 2).
    nll = -(w * F.logsigmoid(sign * (r1 - r2) / tau)).sum()
    loss = nll
    if eta:
        loss = loss + eta * sum(p.square().sum() for p in params)
    if zeta and r_all is not None and r_all.numel():
        loss = loss + zeta * r_all.mean().square()
    return loss


def preference_probability(r1: np.ndarray, r2: np.ndarray, tau: float = 1.0) -> np.ndarray:
    """``p(y=1 | o1, o2) = sigmoid((r1 - r2) / tau)`` (eq. ``bt_lik``), exactly antisymmetric.

    Swapping the observations gives exactly ``1 - p`` in floating point, not only up to
    rounding: the smaller tail ``sigmoid(-|z|)`` is rounded to the grid on which ``1 - tail`` is
    exact (Sterbenz), so a tail below about 1e-16 reads 0. The loss works in log space and has
    no such floor.
    """
    z = (np.asarray(r1, dtype=np.float64) - np.asarray(r2, dtype=np.float64)) / tau
    head = 1.0 - np.exp(-np.logaddexp(0.0, np.abs(z)))  # sigmoid(|z|), in [0.5, 1]
    tail = 1.0 - head  # exact, and 1 - tail == head exactly
    return np.where(z >= 0, head, tail)


# -------------------------------------------------------------------------------- metrics
def rankdata(values: np.ndarray) -> np.ndarray:
    """``float64[n]`` 1-based ranks with ties given their mean rank (mid-ranks)."""
    values = np.asarray(values, dtype=np.float64)
    order = np.argsort(values, kind="stable")
    sorted_values = values[order]
    new_run = np.concatenate(([True], sorted_values[1:] != sorted_values[:-1]))
    run_id = np.cumsum(new_run) - 1
    starts = np.flatnonzero(new_run)
    ends = np.concatenate((starts[1:], [len(values)]))
    mid = (starts + ends + 1) / 2.0  # mean of the 1-based ranks start+1 .. end
    ranks = np.empty(len(values))
    ranks[order] = mid[run_id]
    return ranks


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """ROC AUC of ``scores`` for the boolean ``positive`` (Mann-Whitney, ties count 1/2).

    Returns NaN when one class is empty.
    """
    scores = np.asarray(scores, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    n_pos = int(positive.sum())
    n_neg = len(positive) - n_pos
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (Pearson of mid-ranks); NaN when either side is constant."""
    ra, rb = rankdata(a), rankdata(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = math.sqrt(float((ra * ra).sum() * (rb * rb).sum()))
    return float((ra * rb).sum() / denom) if denom > 0 else math.nan


def win_rates(
    obs_a: np.ndarray, obs_b: np.ndarray, labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Empirical win rate of each observation over the given comparisons.

    Args:
        obs_a: ``int[n]`` observation id of each pair's first side.
        obs_b: ``int[n]`` observation id of the second side.
        labels: ``int[n]`` in {1, 2}.

    Returns:
        ``(ids, rate, count)``: the distinct ids (sorted), their win rates and comparison counts.
    """
    obs_a, obs_b = np.asarray(obs_a), np.asarray(obs_b)
    labels = np.asarray(labels)
    ids, inverse = np.unique(np.concatenate([obs_a, obs_b]), return_inverse=True)
    win_first = (labels == 1).astype(np.float64)
    wins = np.concatenate([win_first, 1.0 - win_first])
    count = np.bincount(inverse, minlength=len(ids)).astype(np.float64)
    rate = np.bincount(inverse, weights=wins, minlength=len(ids)) / count
    return ids, rate, count.astype(np.int64)


def preference_metrics(
    r1: np.ndarray,
    r2: np.ndarray,
    labels: np.ndarray,
    obs_a: np.ndarray | None = None,
    obs_b: np.ndarray | None = None,
) -> dict[str, float]:
    """Offline agreement of a scorer with preference labels (module docstring, "metrics").

    Args:
        r1: ``float[n]`` scores of the first observations.
        r2: ``float[n]`` scores of the second observations.
        labels: ``int[n]`` in {1, 2}.
        obs_a: ``int[n]`` observation ids of the first sides (for the Spearman); ``None``: no
            Spearman.
        obs_b: ``int[n]`` observation ids of the second sides.

    Returns:
        ``accuracy``, ``auc``, ``spearman``, ``spearman_n`` (observations in it) and ``n_pairs``.
    """
    r1 = np.asarray(r1, dtype=np.float64)
    r2 = np.asarray(r2, dtype=np.float64)
    labels = np.asarray(labels)
    delta = r1 - r2
    winner_ahead = np.where(labels == 1, delta, -delta)
    accuracy = (
        float(np.mean(np.where(winner_ahead > 0, 1.0, np.where(winner_ahead == 0, 0.5, 0.0))))
        if len(delta)
        else math.nan
    )
    auc = roc_auc(np.concatenate([delta, -delta]), np.concatenate([labels == 1, labels == 2]))
    out = {"accuracy": accuracy, "auc": auc, "spearman": math.nan, "spearman_n": 0.0}
    if obs_a is not None and obs_b is not None and len(delta):
        ids, rate, _ = win_rates(obs_a, obs_b, labels)
        score_of = dict(zip(np.concatenate([obs_b, obs_a]), np.concatenate([r2, r1]), strict=True))
        r = np.array([score_of[i] for i in ids])
        out["spearman"] = spearman(r, rate)
        out["spearman_n"] = float(len(ids))
    out["n_pairs"] = float(len(delta))
    return out


# --------------------------------------------------------------------------------- scorer
def _caption_schema_hash(variant: str) -> str | None:
    from c2t_reward.observe import captions

    return captions.get_schema(variant).hash


def _render_captions(records: np.ndarray, variant: str) -> list[str]:
    from c2t_reward.observe import captions

    return captions.render_captions(records, variant)


def _c2t_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("c2t")
    except metadata.PackageNotFoundError:
        return "unknown"


class Scorer:
    """A trained, frozen reward model ``r_phi``.

    Args:
        net: The network (set to eval mode and frozen here).
        config: The config it was built and trained with.
        tokenizer: The caption tokenizer (caption variants).
        numeric: The numeric standardisation (numeric variants).
        schema_hash: Hash of the caption schema of ``config.caption_variant`` it was trained on.
        metrics: Offline metrics from training (informative).
    """

    def __init__(
        self,
        net: RewardNet,
        config: ScorerConfig,
        tokenizer: Tokenizer | None = None,
        numeric: NumericFeatures | None = None,
        schema_hash: str | None = None,
        metrics: dict[str, float] | None = None,
    ) -> None:
        if config.uses_captions and tokenizer is None:
            raise ScorerConfigError(f"a {config.variant} scorer needs a tokenizer")
        if config.uses_numerics and numeric is None:
            raise ScorerConfigError(f"a {config.variant} scorer needs numeric standardisation")
        self.net = net.eval().requires_grad_(False)
        self.config = config
        self.tokenizer = tokenizer
        self.numeric = numeric
        self.schema_hash = schema_hash
        self.metrics = dict(metrics or {})
        self._compiled: Any = False  # built on first use (see `compiled`)

    @property
    def variant(self) -> str:
        """``fusion``, ``caption_only`` or ``numeric_only``."""
        return self.config.variant

    @property
    def caption_variant(self) -> str:
        """The caption variant the scorer reads (and renders when not given captions)."""
        return self.config.caption_variant

    @property
    def tau(self) -> float:
        """The Bradley-Terry temperature it was trained with."""
        return self.config.tau

    def _inputs(
        self, records: np.ndarray, captions: Sequence[str] | None
    ) -> tuple[EncodedCaptions | None, np.ndarray | None]:
        numerics = self.numeric.transform(records) if self.numeric is not None else None
        encoded = None
        if self.tokenizer is not None:
            if captions is None:
                captions = _render_captions(records, self.caption_variant)
            if len(captions) != len(records):
                raise ScorerInputError(f"got {len(captions)} captions for {len(records)} records")
            encoded = self.tokenizer.encode(captions)
        return encoded, numerics

    def _run(
        self, encoded: EncodedCaptions | None, numerics: np.ndarray | None, heads: bool
    ) -> torch.Tensor:
        args: list[torch.Tensor | None] = [None, None, None, None]
        if encoded is not None:
            args[:3] = [
                torch.from_numpy(encoded.ids),
                torch.from_numpy(encoded.values),
                torch.from_numpy(encoded.mask),
            ]
        if numerics is not None:
            args[3] = torch.from_numpy(numerics)
        with torch.inference_mode():
            return self.net.forward_heads(*args) if heads else self.net(*args)

    def score(
        self, records: np.ndarray, captions: list[str] | None = None, *, backend: str = "auto"
    ) -> np.ndarray:
        """Scores ``r_phi(o)`` of a batch of records (the reward wrapper's per-step call).

        Args:
            records: ``structured[n]`` records (the record protocol).
            captions: Their captions in the scorer's caption variant; ``None`` renders them
                (ignored by ``numeric_only``).
            backend: ``auto`` (default): the compiled path of :mod:`c2t_reward.distil.fastscore`
                when no captions are given and the scorer has one, else torch; ``torch``: the
                reference path (render, tokenize, torch model); ``compiled``: the compiled path
                (an error when the scorer has none). The two agree up to float32 rounding.

        Returns:
            ``float64[n]`` scores.

        Raises:
            ScorerInputError: Missing fields, non-finite required values, or a caption count
                that does not match.
            ScorerConfigError: ``backend`` is unknown, or ``compiled`` for a scorer without one.
        """
        return self._score(records, captions, heads=False, backend=backend)

    def score_heads(
        self, records: np.ndarray, captions: list[str] | None = None, *, backend: str = "auto"
    ) -> np.ndarray:
        """``float64[n, n_heads]`` per-head scores (:meth:`score` combines them linearly)."""
        return self._score(records, captions, heads=True, backend=backend)

    @property
    def compiled(self) -> CompiledScorer | None:
        """The compiled inference path (:class:`c2t_reward.distil.fastscore.CompiledScorer`, fed
        :meth:`RewardNet.export`), or ``None`` when this scorer has none
        (:attr:`unsupported_reason`). Built on first use."""
        if self._compiled is False:
            from c2t_reward.distil.fastscore import CompiledScorer

            self._compiled = None
            if self.unsupported_reason is None:
                self._compiled = CompiledScorer(
                    self.net.export(),
                    self.caption_variant if self.config.uses_captions else None,
                    self.tokenizer,
                    self.numeric,
                )
        return self._compiled

    @property
    def unsupported_reason(self) -> str | None:
        """Why this scorer has no compiled path (``None`` when it has one)."""
        from c2t_reward.distil.fastscore import unsupported_reason

        return unsupported_reason(self.config)

    def _score(
        self,
        records: np.ndarray,
        captions: Sequence[str] | None,
        heads: bool,
        backend: str = "auto",
    ) -> np.ndarray:
        if backend not in ("auto", "torch", "compiled"):
            raise ScorerConfigError(f"backend must be auto, torch or compiled, got {backend!r}")
        records = _require_records(records, self.numeric.fields if self.numeric else ())
        n = len(records)
        if captions is not None and len(captions) != n:
            raise ScorerInputError(f"got {len(captions)} captions for {n} records")
        if not self.config.uses_captions:
            captions = None
        if backend == "compiled" or (backend == "auto" and captions is None):
            compiled = self.compiled
            if compiled is None and backend == "compiled":
                raise ScorerConfigError(f"no compiled path: {self.unsupported_reason}")
            if compiled is not None:
                scores = compiled.scores(records, heads)
                if scores is not None:
                    return scores
                # Declined (a field is missing or a required value is not finite): the torch
                # path scores what it can and raises its precise error otherwise.
                captions = None
        chunks = []
        for start in range(0, max(n, 1), _INFERENCE_CHUNK):
            stop = min(start + _INFERENCE_CHUNK, n)
            if stop <= start:
                break
            part = None if captions is None else captions[start:stop]
            chunks.append(self._run(*self._inputs(records[start:stop], part), heads))
        if not chunks:
            return np.zeros((0, self.config.n_heads) if heads else 0, dtype=np.float64)
        return torch.cat(chunks).double().numpy()

    # ------------------------------------------------------------------------------ files
    def state(self) -> dict[str, Any]:
        """Everything :meth:`save` writes (plain containers and tensors)."""
        return {
            "format": SCORER_FORMAT,
            "config": self.config.to_dict(),
            "state_dict": {k: v.detach().clone() for k, v in self.net.state_dict().items()},
            "tokenizer": self.tokenizer.state_dict() if self.tokenizer else None,
            "numeric": self.numeric.state_dict() if self.numeric else None,
            "caption_variant": self.caption_variant,
            "caption_schema_hash": self.schema_hash,
            "metrics": {k: float(v) for k, v in self.metrics.items()},
            "c2t_version": _c2t_version(),
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the frozen scorer to one file (written to a temporary file, then renamed).

        Raises:
            ScorerFileError: The file cannot be written.
        """
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        try:
            torch.save(self.state(), tmp)
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise ScorerFileError(path, f"cannot write the scorer: {exc.strerror or exc}") from None
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, *, check_schema: bool = True) -> Scorer:
        """Read a scorer written by :meth:`save`.

        Args:
            path: The file.
            check_schema: Refuse a scorer whose caption schema hash differs from the current
                captioner's for its caption variant (its captions would read differently now).

        Raises:
            ScorerFileError: The file is missing, not a scorer, corrupt, of another format,
                or incompatible with this code or the current caption schema.
        """
        path = Path(path)
        if not path.is_file():
            raise ScorerFileError(path, "no such scorer file")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except (
            RuntimeError,
            pickle.UnpicklingError,
            EOFError,
            zipfile.BadZipFile,
            OSError,
            ValueError,
            AttributeError,
            KeyError,
            TypeError,
        ) as exc:
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ScorerFileError(path, f"not a readable scorer file ({reason})") from None
        if not isinstance(state, dict) or state.get("format") not in (
            SCORER_FORMAT,
            SCORER_FORMAT_V1,
        ):
            found = state.get("format") if isinstance(state, dict) else type(state).__name__
            raise ScorerFileError(
                path, f"not a scorer file of format {SCORER_FORMAT!r} (found {found!r})"
            )
        missing = [
            k
            for k in ("config", "state_dict", "tokenizer", "numeric", "caption_schema_hash")
            if k not in state
        ]
        if missing:
            raise ScorerFileError(path, f"scorer file lacks {', '.join(missing)}")
        try:
            config = ScorerConfig.from_dict(state["config"])
            tokenizer = (
                Tokenizer.from_state_dict(state["tokenizer"]) if state["tokenizer"] else None
            )
            numeric = (
                NumericFeatures.from_state_dict(state["numeric"]) if state["numeric"] else None
            )
            net = RewardNet(
                config,
                vocab_size=len(tokenizer) if tokenizer else 0,
                n_numeric=len(numeric.columns) if numeric else 0,
            )
            weights = state["state_dict"]
            if state["format"] == SCORER_FORMAT_V1:
                weights = RewardNet.upgrade_state_dict(weights)
            net.load_state_dict(weights, strict=True)
            scorer = cls(
                net, config, tokenizer, numeric, state["caption_schema_hash"], state.get("metrics")
            )
        except (ScorerError, KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ScorerFileError(path, f"inconsistent scorer file: {exc}") from None
        if check_schema and config.uses_captions:
            current = _caption_schema_hash(config.caption_variant)
            if state["caption_schema_hash"] != current:
                raise ScorerFileError(
                    path,
                    f"trained on captions of schema hash {state['caption_schema_hash']!r} "
                    f"(variant {config.caption_variant!r}), but the captioner now renders hash "
                    f"{current!r}; retrain the scorer on recaptioned observations",
                )
        return scorer


# -------------------------------------------------------------------------------- fitting
#: ScorerConfig fields that fix the network's shape and inputs: a fine-tuned scorer
#: (``fit(init=...)``) keeps its initial scorer's values.
ARCHITECTURE_FIELDS: tuple[str, ...] = (
    "variant",
    "caption_variant",
    "numeric_fields",
    "d_model",
    "n_layers",
    "n_attn_heads",
    "conv_kernel",
    "max_tokens",
    "min_token_count",
    "n_heads",
    "head_weights",
    "dropout",  # a net without dropout has no Dropout modules to switch on
)


def finetune_config(init: Scorer, config: ScorerConfig | None = None) -> ScorerConfig:
    """The config of fine-tuning ``init``: ``config``'s training options (lr, epochs, seed,
    tau, eta, zeta, batch size, patience, validation share, threads, progress) on ``init``'s
    architecture (:data:`ARCHITECTURE_FIELDS`).

    Args:
        init: The scorer to start from.
        config: The training options; ``None``: ``init``'s own config.

    Raises:
        ScorerConfigError: ``config`` differs from ``init``'s config in an architecture field
            (the message names it).
    """
    if config is None:
        return init.config
    for key in ARCHITECTURE_FIELDS:
        if getattr(config, key) != getattr(init.config, key):
            raise ScorerConfigError(
                f"scorer option {key!r} is {getattr(config, key)!r} but the initial scorer was "
                f"built with {getattr(init.config, key)!r}: fine-tuning keeps the architecture "
                "(leave the option unset)"
            )
    return config


@dataclass
class FitResult:
    """What :func:`fit` returns.

    Attributes:
        scorer: The trained scorer (best validation epoch), frozen.
        history: One dict per epoch: ``epoch``, ``train_loss``, ``val_loss``, ``val_nll``,
            ``seconds``.
        metrics: ``n_train``, ``n_val``, ``n_obs``, ``epochs_run``, ``best_epoch``,
            ``best_val_loss``, ``val_accuracy``, ``val_auc``, ``val_spearman``,
            ``val_spearman_n``, ``train_accuracy``, ``train_auc``, ``n_params``, ``vocab_size``,
            ``train_seconds``.
    """

    scorer: Scorer
    history: list[dict[str, float]] = field(default_factory=list)
    metrics: dict[str, float] = field(default_factory=dict)


def observation_table(
    records_a: np.ndarray,
    records_b: np.ndarray,
    captions_a: Sequence[str] | None,
    captions_b: Sequence[str] | None,
) -> tuple[np.ndarray, list[str] | None, np.ndarray, np.ndarray]:
    """The distinct observations of a pair list, and each pair's two observation ids.

    Two sides are the same observation when their record bytes (and captions) are equal.

    Returns:
        ``(records, captions, obs_a, obs_b)``: ``structured[m]`` distinct records in order of
        first appearance, their captions (``None`` if none were given), ``int64[n]`` ids.
    """
    both = np.concatenate([records_a, records_b])
    caps = None if captions_a is None else [*captions_a, *captions_b]
    keys: dict[tuple[bytes, str], int] = {}
    ids = np.empty(len(both), dtype=np.int64)
    first: list[int] = []
    for i in range(len(both)):
        key = (both[i].tobytes(), caps[i] if caps is not None else "")
        j = keys.get(key)
        if j is None:
            j = keys[key] = len(first)
            first.append(i)
        ids[i] = j
    rows = np.array(first, dtype=np.int64)
    n = len(records_a)
    return both[rows], (None if caps is None else [caps[i] for i in rows]), ids[:n], ids[n:]


def _check_pairs(
    records_a: np.ndarray,
    records_b: np.ndarray,
    captions_a: Sequence[str] | None,
    captions_b: Sequence[str] | None,
    labels: np.ndarray,
    weights: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    n = len(records_a)
    if len(records_b) != n:
        raise ScorerInputError(f"records_a has {n} rows but records_b has {len(records_b)}")
    if records_a.dtype != records_b.dtype:
        raise ScorerInputError("records_a and records_b must have the same dtype")
    if (captions_a is None) != (captions_b is None):
        raise ScorerInputError("give captions for both sides or for neither")
    if captions_a is not None and (len(captions_a) != n or len(captions_b) != n):
        raise ScorerInputError(
            f"got {len(captions_a)} and {len(captions_b)} captions for {n} pairs"
        )
    labels = np.asarray(labels)
    if labels.shape != (n,) or not np.all(np.isin(labels, (1, 2))):
        raise ScorerInputError(f"labels must be {n} values in {{1, 2}} (decisive labels only)")
    weights = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    if weights.shape != (n,) or not np.all(np.isfinite(weights)) or np.any(weights < 0):
        raise ScorerInputError(f"weights must be {n} finite values >= 0")
    return labels.astype(np.int64), weights


def split_pairs(
    obs_a: np.ndarray, obs_b: np.ndarray, val_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/validation split of the pairs, keeping repeats of a pair together.

    Pairs of the same two observations (in either order: a judgement asked again, or the same
    observations met in another episode) all go to one side, so that the validation metrics
    never score a judgement the training already saw.

    Returns:
        ``(train, val)``: sorted pair indices; ``val`` holds about ``val_fraction`` of them.
    """
    n = len(obs_a)
    _, group = np.unique(
        np.stack([np.minimum(obs_a, obs_b), np.maximum(obs_a, obs_b)], axis=1),
        axis=0,
        return_inverse=True,
    )
    group = group.reshape(-1)
    n_groups = int(group.max(initial=-1)) + 1
    in_val = np.zeros(n_groups, dtype=bool)
    if val_fraction > 0 and n_groups >= 2:
        order = np.random.default_rng(seed).permutation(n_groups)
        filled = np.cumsum(np.bincount(group, minlength=n_groups)[order])
        # The first groups in the seeded order until the target is reached; training always
        # keeps at least one group.
        n_val_groups = int(np.searchsorted(filled, max(1, round(val_fraction * n)))) + 1
        in_val[order[: min(n_val_groups, n_groups - 1)]] = True
    val = np.flatnonzero(in_val[group])
    train = np.flatnonzero(~in_val[group])
    return train, val


class _Batcher:
    """Encoded inputs of every observation, and the scores of a subset through the net."""

    def __init__(self, net: RewardNet, encoded: EncodedCaptions | None, x: np.ndarray | None):
        self.net = net
        self.encoded = encoded
        self.x = None if x is None else torch.from_numpy(x)

    def scores(self, obs: np.ndarray) -> torch.Tensor:
        args: list[torch.Tensor | None] = [None, None, None, None]
        if self.encoded is not None:
            enc = self.encoded.take(obs)
            args[:3] = [
                torch.from_numpy(enc.ids),
                torch.from_numpy(enc.values),
                torch.from_numpy(enc.mask),
            ]
        if self.x is not None:
            args[3] = self.x[torch.from_numpy(obs)]
        return self.net(*args)

    def scores_no_grad(self, obs: np.ndarray, chunk: int = 512) -> torch.Tensor:
        with torch.no_grad():
            parts = [self.scores(obs[i : i + chunk]) for i in range(0, len(obs), chunk)]
        return torch.cat(parts) if parts else torch.zeros(0)


def _eval_loss(
    batcher: _Batcher,
    obs_a: np.ndarray,
    obs_b: np.ndarray,
    labels: np.ndarray,
    weights: np.ndarray,
    config: ScorerConfig,
) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Full eq. ``bt_loss_full`` on a pair set (weights normalised to sum 1), and its scores."""
    obs, inverse = np.unique(np.concatenate([obs_a, obs_b]), return_inverse=True)
    r = batcher.scores_no_grad(obs)
    n = len(obs_a)
    r1, r2 = r[torch.from_numpy(inverse[:n])], r[torch.from_numpy(inverse[n:])]
    total = weights.sum()
    # All-zero weights (possible on a small validation split) count the pairs equally.
    w = torch.from_numpy(weights / total if total > 0 else np.full(n, 1.0 / n)).float()
    y = torch.from_numpy(labels)
    with torch.no_grad():
        nll = float(bt_loss(r1, r2, y, w, config.tau))
        loss = float(
            bt_loss(r1, r2, y, w, config.tau, batcher.net.parameters(), config.eta, r, config.zeta)
        )
    return loss, nll, r1.double().numpy(), r2.double().numpy()


def fit(
    records_a: np.ndarray,
    records_b: np.ndarray,
    captions_a: Sequence[str] | None,
    captions_b: Sequence[str] | None,
    labels: np.ndarray,
    weights: np.ndarray | None = None,
    config: ScorerConfig | None = None,
    *,
    init: Scorer | None = None,
) -> FitResult:
    """Train a scorer on preference pairs (paper Algorithm 2, eq. ``bt_loss_full``).

    Fine-tuning (``init``; the paper's few-shot relabelling for city transfer): training starts
    from ``init``'s weights instead of a seeded initialisation, and keeps its tokenizer and
    numeric standardisation, so that the network reads its inputs exactly as ``init`` did
    (with 0 epochs the result scores as ``init`` does). Words of the new captions that
    ``init``'s vocabulary lacks map to ``<unk>``, as :class:`~c2t_reward.distil.tokenizer.Tokenizer`
    maps every unknown word (numbers always have a token: their buckets are fixed); the numeric
    columns are standardised with ``init``'s means and stds. The validation loss of ``init``
    itself is the epoch-0 baseline of early stopping, so the result is never worse than
    ``init`` on the validation pairs.

    Args:
        records_a: ``structured[n]`` records of each pair's first observation.
        records_b: ``structured[n]`` records of the second observation.
        captions_a: ``n`` captions (in ``config.caption_variant``) of the first observations;
            ``None`` renders them (or, for ``numeric_only``, needs none).
        captions_b: Same for the second observations.
        labels: ``int[n]`` judge labels in {1, 2} (1: the first is better).
        weights: ``float[n]`` importance weights ``w ∝ 1/nu(template)`` (``None``: all 1).
        config: Options (:class:`ScorerConfig`; defaults when ``None``; with ``init``, the
            training options of :func:`finetune_config`, ``init``'s config when ``None``).
        init: A trained scorer to fine-tune (``None``: train from scratch).

    Returns:
        The scorer of the best validation epoch, the per-epoch history and offline metrics
        (with ``init``, also ``init_val_loss``: ``init``'s validation loss).

    Raises:
        ScorerInputError: Inconsistent inputs.
        ScorerConfigError: Invalid options (``epochs=0`` without ``init``, an architecture
            option that differs from ``init``'s).
    """
    if init is not None:
        config = finetune_config(init, config)
    config = config or ScorerConfig()
    if init is None and config.epochs == 0:
        raise ScorerConfigError("scorer option 'epochs' must be >= 1 when not fine-tuning, got 0")
    started = time.perf_counter()
    records_a = _require_records(records_a, config.numeric_fields if config.uses_numerics else ())
    records_b = _require_records(records_b, config.numeric_fields if config.uses_numerics else ())
    labels, weights = _check_pairs(records_a, records_b, captions_a, captions_b, labels, weights)
    if len(labels) == 0:
        raise ScorerInputError("no preference pairs to fit on")
    if not config.uses_captions:
        captions_a = captions_b = None
    elif captions_a is None:
        captions_a = _render_captions(records_a, config.caption_variant)
        captions_b = _render_captions(records_b, config.caption_variant)
    schema_hash = _caption_schema_hash(config.caption_variant) if config.uses_captions else None

    obs_records, obs_captions, obs_a, obs_b = observation_table(
        records_a, records_b, captions_a, captions_b
    )
    train, val = split_pairs(obs_a, obs_b, config.val_fraction, config.seed)
    if weights[train].sum() <= 0:
        raise ScorerInputError("the training pairs' weights sum to 0")
    train_obs = np.unique(np.concatenate([obs_a[train], obs_b[train]]))

    threads = torch.get_num_threads()
    if config.num_threads is not None:
        torch.set_num_threads(config.num_threads)
    # fork_rng: seeding here leaves the caller's torch random state as it was.
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            tokenizer = numeric = None
            encoded = x = None
            if config.uses_captions:
                assert obs_captions is not None
                if init is not None:
                    # a fresh copy (its piece cache is its own); unseen words become <unk>
                    tokenizer = Tokenizer.from_state_dict(init.tokenizer.state_dict())
                else:
                    tokenizer = Tokenizer.build(
                        [obs_captions[i] for i in train_obs],
                        config.min_token_count,
                        config.max_tokens,
                    )
                encoded = tokenizer.encode(obs_captions)
            if config.uses_numerics:
                if init is not None:
                    numeric = init.numeric
                else:
                    numeric = NumericFeatures.fit(obs_records[train_obs], config.numeric_fields)
                x = numeric.transform(obs_records)
            if init is not None:
                net = copy.deepcopy(init.net).requires_grad_(True)
            else:
                net = RewardNet(
                    config,
                    vocab_size=len(tokenizer) if tokenizer else 0,
                    n_numeric=len(numeric.columns) if numeric else 0,
                )
            batcher = _Batcher(net, encoded, x)
            optimiser = torch.optim.Adam(net.parameters(), lr=config.lr)
            generator = torch.Generator().manual_seed(config.seed)
            w_train = weights[train] / weights[train].sum() * len(train)  # mean 1 over training
            history: list[dict[str, float]] = []
            best_loss, best_epoch, best_state, stale = math.inf, 0, None, 0
            init_val_loss = math.nan
            if init is not None and len(val):
                # the initial scorer is epoch 0: fine-tuning keeps it unless it improves
                net.eval()
                init_val_loss = _eval_loss(
                    batcher, obs_a[val], obs_b[val], labels[val], weights[val], config
                )[0]
                best_loss, best_state = init_val_loss, copy.deepcopy(net.state_dict())
            epochs = range(1, config.epochs + 1)
            bar = None
            if config.progress:
                from tqdm.auto import tqdm

                bar = tqdm(epochs, desc=f"fit {config.variant}", unit="epoch", disable=None)
                epochs = bar
            for epoch in epochs:
                t0 = time.perf_counter()
                net.train()
                order = train[torch.randperm(len(train), generator=generator).numpy()]
                total, batches = 0.0, 0
                for start in range(0, len(order), config.batch_size):
                    pairs = order[start : start + config.batch_size]
                    obs, inverse = np.unique(
                        np.concatenate([obs_a[pairs], obs_b[pairs]]), return_inverse=True
                    )
                    r = batcher.scores(obs)
                    k = len(pairs)
                    loss = bt_loss(
                        r[torch.from_numpy(inverse[:k])],
                        r[torch.from_numpy(inverse[k:])],
                        torch.from_numpy(labels[pairs]),
                        torch.from_numpy(w_train[np.searchsorted(train, pairs)] / k).float(),
                        config.tau,
                        net.parameters(),
                        config.eta,
                        r,
                        config.zeta,
                    )
                    optimiser.zero_grad(set_to_none=True)
                    loss.backward()
                    optimiser.step()
                    total += loss.item()
                    batches += 1
                net.eval()
                row = {"epoch": float(epoch), "train_loss": total / max(batches, 1)}
                if len(val):
                    row["val_loss"], row["val_nll"], _, _ = _eval_loss(
                        batcher, obs_a[val], obs_b[val], labels[val], weights[val], config
                    )
                row["seconds"] = time.perf_counter() - t0
                history.append(row)
                if bar is not None:
                    bar.set_postfix(
                        train=f"{row['train_loss']:.4f}", val=f"{row.get('val_loss', math.nan):.4f}"
                    )
                current = row.get("val_loss", row["train_loss"])
                if current < best_loss:
                    best_loss, best_epoch, stale = current, epoch, 0
                    best_state = copy.deepcopy(net.state_dict())
                else:
                    stale += 1
                    if len(val) and stale >= config.patience:
                        break
            if bar is not None:
                bar.close()
            if best_state is not None and len(val):
                net.load_state_dict(best_state)
            net.eval()
            metrics: dict[str, float] = {
                "n_train": float(len(train)),
                "n_val": float(len(val)),
                "n_obs": float(len(obs_records)),
                "epochs_run": float(len(history)),
                "best_epoch": float(best_epoch if len(val) else len(history)),
                "best_val_loss": best_loss if len(val) else math.nan,
            }
            _, _, t1, t2 = _eval_loss(
                batcher, obs_a[train], obs_b[train], labels[train], weights[train], config
            )
            train_m = preference_metrics(t1, t2, labels[train], obs_a[train], obs_b[train])
            metrics["train_accuracy"], metrics["train_auc"] = train_m["accuracy"], train_m["auc"]
            if len(val):
                _, _, v1, v2 = _eval_loss(
                    batcher, obs_a[val], obs_b[val], labels[val], weights[val], config
                )
                val_m = preference_metrics(v1, v2, labels[val], obs_a[val], obs_b[val])
            else:
                val_m = {
                    "accuracy": math.nan,
                    "auc": math.nan,
                    "spearman": math.nan,
                    "spearman_n": 0,
                }
            for key in ("accuracy", "auc", "spearman", "spearman_n"):
                metrics[f"val_{key}"] = float(val_m[key])
            if init is not None:
                metrics["init_val_loss"] = float(init_val_loss)
            metrics["n_params"] = float(sum(p.numel() for p in net.parameters()))
            metrics["vocab_size"] = float(len(tokenizer) if tokenizer else 0)
    finally:
        torch.set_num_threads(threads)
    metrics["train_seconds"] = time.perf_counter() - started
    scorer = Scorer(net, config, tokenizer, numeric, schema_hash, metrics)
    return FitResult(scorer, history, metrics)


def evaluate(
    scorer: Scorer,
    records_a: np.ndarray,
    records_b: np.ndarray,
    captions_a: Sequence[str] | None,
    captions_b: Sequence[str] | None,
    labels: np.ndarray,
    weights: np.ndarray | None = None,
    obs_a: np.ndarray | None = None,
    obs_b: np.ndarray | None = None,
) -> dict[str, float]:
    """Offline metrics of a trained scorer on labelled pairs.

    Args:
        scorer: The scorer.
        records_a: ``structured[n]`` first observations.
        records_b: ``structured[n]`` second observations.
        captions_a: Their captions (``None``: rendered in the scorer's caption variant).
        captions_b: Same for the second observations.
        labels: ``int[n]`` in {1, 2}.
        weights: ``float[n]`` pair weights for the NLL (``None``: all 1).
        obs_a: ``int[n]`` observation ids of the first sides (``None``: found from the records).
        obs_b: Same for the second sides.

    Returns:
        :func:`preference_metrics` plus ``nll``, the weighted Bradley-Terry NLL per unit weight.
    """
    labels, weights = _check_pairs(records_a, records_b, captions_a, captions_b, labels, weights)
    r1 = scorer.score(records_a, None if captions_a is None else list(captions_a))
    r2 = scorer.score(records_b, None if captions_b is None else list(captions_b))
    if obs_a is None or obs_b is None:
        _, _, obs_a, obs_b = observation_table(records_a, records_b, captions_a, captions_b)
    out = preference_metrics(r1, r2, labels, obs_a, obs_b)
    p1 = preference_probability(r1, r2, scorer.tau)
    p = np.where(labels == 1, p1, 1.0 - p1)
    total = weights.sum()
    out["nll"] = (
        float(-(weights * np.log(np.maximum(p, 1e-300))).sum() / total) if total > 0 else math.nan
    )
    return out


def inference_cost(
    scorer: Scorer, records: np.ndarray, batch: int = 12, calls: int = 200
) -> dict[str, float]:
    """Median microseconds per record of ``scorer.score`` on batches of ``batch`` records.

    Returns:
        ``{"torch": us, "compiled": us}`` (``compiled`` only when the scorer has that path).
    """
    import statistics

    if len(records) == 0:
        return {}
    batches = [records[i : i + batch] for i in range(0, min(len(records), batch * 20), batch)]
    per_batch = max(calls // len(batches), 1)
    out = {}
    for backend in ("torch", "compiled") if scorer.compiled is not None else ("torch",):
        times = []
        for chunk in batches:
            scorer.score(chunk, backend=backend)  # warm-up (compilation, caches)
            t = time.perf_counter()
            for _ in range(per_batch):
                scorer.score(chunk, backend=backend)
            times.append((time.perf_counter() - t) / per_batch / len(chunk))
        out[backend] = statistics.median(times) * 1e6
    return out


__all__ = [
    "ARCHITECTURE_FIELDS",
    "DEFAULT_NUMERIC_FIELDS",
    "OPTIONAL_FIELDS",
    "SCORER_FORMAT",
    "SCORER_FORMAT_V1",
    "VARIANTS",
    "FitResult",
    "NumericColumn",
    "NumericFeatures",
    "RewardNet",
    "Scorer",
    "ScorerConfig",
    "ScorerConfigError",
    "ScorerError",
    "ScorerFileError",
    "ScorerInputError",
    "bt_loss",
    "evaluate",
    "finetune_config",
    "fit",
    "inference_cost",
    "observation_table",
    "preference_metrics",
    "preference_probability",
    "rankdata",
    "roc_auc",
    "spearman",
    "split_pairs",
    "win_rates",
]
