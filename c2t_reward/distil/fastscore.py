"""Compiled inference of a frozen scorer: records -> caption tokens -> ``r_phi``, with no text.

The reward wrapper calls :meth:`c2t_reward.distil.scorer.Scorer.score` at every decision step. The
reference path renders each record's caption as text (:mod:`c2t_reward.observe.captions`),
tokenizes it
(:mod:`c2t_reward.distil.tokenizer`) and runs the torch model; for a batch of 12 records that is
about
2 ms, half of a simulated decision step. This module computes the same scores in one numba
kernel, straight from the record values:

* The caption schema is fixed, so a caption's token sequence is a *template*: per slot, the
  label's word tokens, the value's token, the unit's tokens, and ``;`` between slots
  (``none`` replaces value and unit when an optional value is missing). The template is built
  once from the schema and the tokenizer's vocabulary (:class:`CaptionTemplate`); only the value
  tokens change from record to record.
* A value's token is what the tokenizer would read from the rendered text: the number rounded
  to the slot's format (``int``/``fixed0``: nearest integer, ties to even, as Python's
  ``round`` and ``format`` do; ``fixed1``: the nearest tenth, computed exactly with the
  product's rounding error, see :func:`_round_slots`). Values beyond ``4e14`` are rounded by
  Python's own formatting, so the kernel's tokens equal the text path's exactly.
* The network (a :class:`~c2t_reward.distil.scorer.RewardNet` without attention blocks, the default)
  is small enough that a plain loop over tokens and the 32-wide hidden vectors beats torch's
  per-operation overhead by an order of magnitude at these batch sizes.

Layering: this module knows nothing of the scorer (it imports no ``c2t_reward.distil.scorer``).
``RewardNet.export()`` hands it the frozen network as a :class:`FrozenNet` (named, contiguous
arrays), and :class:`CompiledScorer` builds the kernels' other inputs from it, the tokenizer and
the numeric standardisation: :class:`CaptionTemplate`, :class:`CaptionLayouts` and
:class:`NumericPlan`. :class:`~c2t_reward.distil.scorer.Scorer` is the one dispatcher: it chooses
this
path or the torch path, and runs the torch path on the records this one declines
(:meth:`CompiledScorer.scores` returns ``None``).

The kernels read those named tuples of arrays by name, as the engine's kernels read ``Static``
and ``Dynamic`` (:mod:`c2t_env.core.state`), with one difference: the Python face passes each
as a plain tuple of its fields (``tuple(net)``) and the kernel rebuilds the named tuple
(``FrozenNet(*net)``), which costs nothing. numba types a plain tuple argument in C but a named
tuple in Python, about 0.2 us a field; for the ~45 fields of a call that was a fifth of the
reward wrapper's call at a batch of 12 records. The two kernels are called from Python, not
from a jitted driver: the driver's cached machine code differed from its freshly compiled code
in the last bits of the fastmath kernel's sums.

The results equal the torch path's up to float32 rounding (the sums run in another order; the
tests bound the difference). A record's score does not depend on the rest of its batch, nor on
the CPU numba compiles for: the kernel's fastmath leaves out reassociation, contraction and the
approximate reciprocal square root (with them, Intel AVX-512 and AMD machines gave other last
bits, and every C2T training diverged from there), so it computes IEEE sums, products, square
roots and quotients in the source's order; the tests compile it for several CPUs and check that
no estimate instruction is emitted.

Supported: scorer variants ``fusion``, ``caption_only`` and ``numeric_only``, with caption
variants ``full``, ``caption_only`` and ``numeric_only``, and no transformer blocks
(``n_layers = 0``). Anything else (``shuffled_no_units`` captions, ``n_layers >= 1``) runs on
the torch path; :func:`unsupported_reason` says why.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from c2t_reward.distil.tokenizer import N_BUCKETS, EncodedCaptions, caption_pieces, number_value
from c2t_reward.observe.captions import NONE_TEXT, SLOT_SEPARATOR, SLOTS

#: Caption variants whose token sequence is a fixed template.
TEMPLATE_VARIANTS: tuple[str, ...] = ("full", "caption_only", "numeric_only")

#: Width of the kernel's per-token vectors: caption encoders up to this ``d_model`` are compiled,
#: their vectors zero-padded to it (a compile-time trip count lets LLVM unroll and vectorise the
#: per-token loops, which are the kernel's work).
LANES = 32
#: Widest token window (``conv_kernel``) of the compiled kernel; narrower ones read zero rows.
MAX_WINDOW = 5

#: Status codes of :func:`_prepare`.
OK, UNSURE_ROUNDING, NOT_FINITE = 0, 1, 2

# Value kinds of a slot in the kernel.
_K_ROUND0 = 0  # int / fixed0: nearest integer
_K_ROUND1 = 1  # fixed1: nearest tenth
_K_FLAG_WORD = 2  # yes / no words
_K_FLAG_NUMBER = 3  # 1 / 0 numbers (numeric_only captions)

#: ``bool[n_slots]``: the slots whose missing value reads ``none``.
_OPTIONAL = np.asarray([s.optional for s in SLOTS], dtype=np.bool_)


# ------------------------------------------------------------------------------ structs
class FrozenNet(NamedTuple):
    """A frozen :class:`~c2t_reward.distil.scorer.RewardNet`: what ``RewardNet.export()`` returns.

    Every array is C-contiguous float32 in torch's layout (a linear map is ``[out, in]``).
    The arrays of a part the variant lacks (the caption encoder of ``numeric_only``, the
    numeric encoder of ``caption_only``) are empty (0 rows).

    Attributes:
        uses_captions: Whether the net reads caption tokens.
        uses_numerics: Whether the net reads the numerics ``x(o)``.
        window: Token window of the caption encoder (``conv_kernel``; 0 without captions).
        vocab_size: Tokens in the vocabulary the caption encoder was built for.
        context: ``float32[window * vocab_size, d_model]`` one embedding table per window
            offset, stacked: row ``offset * vocab_size + token id``.
        value_w: ``float32[d_model, 3]`` linear map of a token's value features.
        value_b: ``float32[d_model]`` its bias.
        position: ``float32[max_tokens, d_model]`` position codes.
        norm_w: ``float32[d_model]`` scale of the caption summary's LayerNorm.
        norm_b: ``float32[d_model]`` its shift.
        norm_eps: Its epsilon.
        numeric_w: ``float32[d_model, n_numeric]`` linear map of ``x(o)`` (then SiLU).
        numeric_b: ``float32[d_model]`` its bias.
        head_hidden_w: ``float32[d_model, width_in]`` the head's first layer (then SiLU), over
            the caption summary and the numeric features, concatenated in that order.
        head_hidden_b: ``float32[d_model]`` its bias.
        head_out_w: ``float32[n_heads, d_model]`` the head's output layer.
        head_out_b: ``float32[n_heads]`` its bias.
        head_weights: ``float32[n_heads]`` the fixed weights that combine the heads.
    """

    uses_captions: bool
    uses_numerics: bool
    window: int
    vocab_size: int
    context: np.ndarray
    value_w: np.ndarray
    value_b: np.ndarray
    position: np.ndarray
    norm_w: np.ndarray
    norm_b: np.ndarray
    norm_eps: float
    numeric_w: np.ndarray
    numeric_b: np.ndarray
    head_hidden_w: np.ndarray
    head_hidden_b: np.ndarray
    head_out_w: np.ndarray
    head_out_b: np.ndarray
    head_weights: np.ndarray


class CaptionTemplate(NamedTuple):
    """The token template of a caption variant under one tokenizer's vocabulary.

    Attributes:
        prefix: ``int64[n_slots, P]`` token ids before each slot's value (padded with -1): the
            ``;`` of the previous slot and the label's words.
        suffix: ``int64[n_slots, S]`` token ids after a present value (the unit), padded -1.
        kind: ``int64[n_slots]`` how the value becomes a token (module constants).
        optional: ``bool[n_slots]`` whether a missing value reads ``none``.
        opt_slots: ``int64[n_optional]`` the optional slots, in order.
        words: ``int64[3]`` ids of the words ``none``, ``yes``, ``no``.
        zero_id: Id of the number bucket ``<num:0>``.
        pos_ids: ``int64[N_BUCKETS]`` ids of ``<num:+k>``.
        neg_ids: ``int64[N_BUCKETS]`` ids of ``<num:-k>``.
        max_tokens: Captions are truncated to this many tokens.
        max_length: Tokens of the longest caption before truncation (every value present).
    """

    prefix: np.ndarray
    suffix: np.ndarray
    kind: np.ndarray
    optional: np.ndarray
    opt_slots: np.ndarray
    words: np.ndarray
    zero_id: int
    pos_ids: np.ndarray
    neg_ids: np.ndarray
    max_tokens: int
    max_length: int

    @property
    def none_id(self) -> int:
        """Id of the word ``none``."""
        return int(self.words[0])

    @classmethod
    def build(cls, variant: str, tokenizer: Any) -> CaptionTemplate:
        """The template of caption ``variant`` (one of :data:`TEMPLATE_VARIANTS`) under the
        vocabulary of ``tokenizer`` (a :class:`~c2t_reward.distil.tokenizer.Tokenizer`)."""
        if variant not in TEMPLATE_VARIANTS:
            raise ValueError(f"caption variant {variant!r} has no fixed template")
        index = tokenizer.index

        def ids(text: str) -> list[int]:
            out = []
            for piece in caption_pieces(text):
                if number_value(piece) is not None:  # pragma: no cover - schema words only
                    raise ValueError(f"template text {text!r} holds a number")
                out.append(index.get(piece, 1))
            return out

        named = variant != "numeric_only"
        separator = ids(SLOT_SEPARATOR) if named else []
        prefixes, suffixes, kinds = [], [], []
        for position, slot in enumerate(SLOTS):
            prefix = (separator if position else []) + (ids(slot.label) if named else [])
            suffix = ids(slot.unit) if named and slot.unit else []
            if slot.fmt == "flag":
                kind = _K_FLAG_WORD if named else _K_FLAG_NUMBER
            elif slot.fmt == "fixed1":
                kind = _K_ROUND1
            else:
                kind = _K_ROUND0
            prefixes.append(prefix)
            suffixes.append(suffix)
            kinds.append(kind)
        prefix, suffix = _padded(prefixes), _padded(suffixes)
        return cls(
            prefix=prefix,
            suffix=suffix,
            kind=np.asarray(kinds, dtype=np.int64),
            optional=_OPTIONAL,
            opt_slots=np.flatnonzero(_OPTIONAL).astype(np.int64),
            words=np.asarray(
                [index.get(NONE_TEXT, 1), index.get("yes", 1), index.get("no", 1)], np.int64
            ),
            zero_id=int(index["<num:0>"]),
            pos_ids=np.asarray([index[f"<num:+{k}>"] for k in range(N_BUCKETS)], np.int64),
            neg_ids=np.asarray([index[f"<num:-{k}>"] for k in range(N_BUCKETS)], np.int64),
            max_tokens=int(tokenizer.max_tokens),
            max_length=int((prefix >= 0).sum() + (suffix >= 0).sum() + len(SLOTS)),
        )

    @classmethod
    def empty(cls) -> CaptionTemplate:
        """The stand-in of a scorer that reads no captions (the kernels never use it)."""
        return cls(
            prefix=np.full((len(SLOTS), 1), -1, np.int64),
            suffix=np.full((len(SLOTS), 1), -1, np.int64),
            kind=np.zeros(len(SLOTS), np.int64),
            optional=_OPTIONAL,
            opt_slots=np.flatnonzero(_OPTIONAL).astype(np.int64),
            words=np.zeros(3, np.int64),
            zero_id=0,
            pos_ids=np.zeros(N_BUCKETS, np.int64),
            neg_ids=np.zeros(N_BUCKETS, np.int64),
            max_tokens=0,
            max_length=0,
        )


class CaptionLayouts(NamedTuple):
    """The caption encoder's work that does not depend on a record's values, per *layout*
    (which optional slots read ``none``; layout bit ``k`` set: optional slot ``k`` present).

    Attributes:
        context: ``float32[window * vocab + 1, LANES]`` the embedding rows, zero-padded to
            :data:`LANES`, with a zero row last (what absent terms read).
        value_w: ``float32[3, LANES]`` the value features' linear map, transposed and padded.
        static: ``float32[n_layouts, width, LANES]`` token ``t``'s pre-activation without its
            value tokens' terms: its position code, the value bias and the word tokens in its
            window.
        neighbour: ``int64[n_layouts, width, n_near]`` the value tokens in the window of token
            ``t``, as ``slot * MAX_WINDOW + offset`` (-1: none).
        token_slot: ``int64[n_layouts, width]`` the slot of token ``t`` when it is a value
            token (-1: a word).
        lengths: ``int64[n_layouts]`` tokens of the layout's caption (after truncation).
        vocab: Tokens in the vocabulary (rows per window offset in ``context``).
        width: The caption summary's width (``d_model``; the lanes beyond it are zero).
    """

    context: np.ndarray
    value_w: np.ndarray
    static: np.ndarray
    neighbour: np.ndarray
    token_slot: np.ndarray
    lengths: np.ndarray
    vocab: int
    width: int

    @classmethod
    def build(cls, net: FrozenNet, template: CaptionTemplate) -> CaptionLayouts:
        """The layouts of ``template`` under the caption encoder of ``net``."""
        table = _lanes(net.context)
        context = np.concatenate([table, np.zeros((1, LANES), np.float32)])
        position = _lanes(net.position)
        value_b = _lanes(net.value_b)
        window, vocab = int(net.window), int(net.vocab_size)
        t = template
        half = window // 2
        n_layouts = 1 << len(t.opt_slots)
        width = min(t.max_length, t.max_tokens)
        static = np.zeros((n_layouts, width, len(value_b)), dtype=np.float32)
        neighbour = np.full((n_layouts, width, MAX_WINDOW), -1, dtype=np.int64)
        token_slot = np.full((n_layouts, width), -1, dtype=np.int64)
        lengths = np.zeros(n_layouts, dtype=np.int64)
        context64 = context.astype(np.float64)
        for layout in range(n_layouts):
            present = np.ones(len(SLOTS), dtype=bool)
            for k, s in enumerate(t.opt_slots):
                present[s] = bool(layout >> k & 1)
            ids: list[int] = []  # word token id, or -1 - slot for a value token
            for s in range(len(SLOTS)):
                ids += [int(x) for x in t.prefix[s] if x >= 0]
                if present[s]:
                    ids.append(-1 - s)
                    ids += [int(x) for x in t.suffix[s] if x >= 0]
                else:
                    ids.append(t.none_id)
            ids = ids[: t.max_tokens]
            length = len(ids)
            lengths[layout] = length
            for pos in range(length):
                pre = position[pos].astype(np.float64) + value_b
                if ids[pos] < 0:
                    token_slot[layout, pos] = -1 - ids[pos]
                near = 0
                for o in range(window):
                    j = pos + o - half
                    tok = ids[j] if 0 <= j < length else 0  # beyond the ends: <pad>
                    if tok < 0:
                        neighbour[layout, pos, near] = (-1 - tok) * MAX_WINDOW + o
                        near += 1
                    else:
                        pre = pre + context64[o * vocab + tok]
                static[layout, pos] = pre
        # keep as many neighbour columns as some token needs (at least 2: the kernel reads 2)
        used = max(int((neighbour >= 0).sum(axis=2).max(initial=0)), 2)
        return cls(
            context=context,
            value_w=_lanes(net.value_w.T),
            static=static,
            neighbour=np.ascontiguousarray(neighbour[:, :, :used]),
            token_slot=token_slot,
            lengths=lengths,
            vocab=vocab,
            width=int(net.norm_w.shape[0]),
        )

    @classmethod
    def empty(cls) -> CaptionLayouts:
        """The stand-in of a scorer that reads no captions (the kernels never use it)."""
        return cls(
            context=np.zeros((1, LANES), np.float32),  # only the zero row
            value_w=np.zeros((3, LANES), np.float32),
            static=np.zeros((1, 1, LANES), np.float32),
            neighbour=np.full((1, 1, 2), -1, np.int64),
            token_slot=np.full((1, 1), -1, np.int64),
            lengths=np.zeros(1, np.int64),
            vocab=1,
            width=1,
        )


class NumericPlan(NamedTuple):
    """How each column of ``x(o)`` comes from a slot value, when every numeric field is a
    caption slot's (``from_slots``); otherwise the columns come from ``NumericFeatures``.

    Attributes:
        from_slots: Whether the kernel computes ``x(o)`` from the slot values itself.
        slot: ``int64[n_columns]`` the slot each column reads.
        missing: ``bool[n_columns]`` the column is its field's missing indicator.
        fill: ``float64[n_columns]`` what a NaN reads (NaN: the field is required).
        cap: ``float64[n_columns]`` larger values read as this (inf: no cap).
        mean: ``float64[n_columns]`` the training means.
        std: ``float64[n_columns]`` the training standard deviations.
    """

    from_slots: bool
    slot: np.ndarray
    missing: np.ndarray
    fill: np.ndarray
    cap: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def build(cls, numeric: Any) -> NumericPlan:
        """The plan of ``numeric``, a :class:`~c2t_reward.distil.scorer.NumericFeatures` (its
        ``column_sources()``, ``mean`` and ``std``), or of none (``numeric=None``)."""
        if numeric is None:
            return cls._given()
        where = {(s.field, s.index if s.index is not None else 0): j for j, s in enumerate(SLOTS)}
        slots, missing, fill, cap = [], [], [], []
        for source in numeric.column_sources():
            j = where.get((source.field, source.index))
            if j is None or (source.width > 1 and SLOTS[j].index is None):
                return cls._given()  # a field that is no slot: x(o) comes from NumericFeatures
            slots.append(j)
            missing.append(source.missing)
            fill.append(source.fill)
            cap.append(source.cap)
        return cls(
            from_slots=True,
            slot=np.asarray(slots, dtype=np.int64),
            missing=np.asarray(missing, dtype=np.bool_),
            fill=np.asarray(fill, dtype=np.float64),
            cap=np.asarray(cap, dtype=np.float64),
            mean=np.asarray(numeric.mean, dtype=np.float64),
            std=np.asarray(numeric.std, dtype=np.float64),
        )

    @classmethod
    def _given(cls) -> NumericPlan:
        zero = np.zeros(1)
        return cls(False, np.zeros(1, np.int64), np.zeros(1, np.bool_), zero, zero, zero, zero)


def _lanes(a: np.ndarray) -> np.ndarray:
    """``a`` with its last axis zero-padded to :data:`LANES` (float32, C-contiguous)."""
    out = np.zeros((*a.shape[:-1], LANES), dtype=np.float32)
    out[..., : a.shape[-1]] = a
    return out


def _padded(rows: list[list[int]]) -> np.ndarray:
    width = max((len(r) for r in rows), default=0)
    out = np.full((len(rows), max(width, 1)), -1, dtype=np.int64)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
    return out


# ------------------------------------------------------------------------------ kernels
@njit(cache=True, nogil=True)
def _times_ten(v: float) -> tuple[float, float]:
    """``p = fl(10 v)`` and its exact error ``10 v - p``, for ``|v| < 1e300``.

    ``10 v = 8 v + 2 v`` with both terms exact (powers of two), so Knuth's two-sum gives the
    error with additions only: no product whose rounding a fused multiply-add (which LLVM may
    contract a product and a sum into) could change. Must not be compiled with fastmath.
    """
    a = 8.0 * v
    b = 2.0 * v
    p = a + b
    bb = p - a
    return p, (a - (p - bb)) + (b - bb)


@njit(cache=True, nogil=True)
def _round_slots(values: np.ndarray, kind: np.ndarray, out: np.ndarray, exact: np.ndarray) -> int:
    """Round every slot value as its text format does; flag the values it cannot settle
    (``exact[i, j] = False``, only ``|v| >= 4e14``) and return how many there are.

    ``fixed1``: the text is ``10 v`` rounded to an integer (ties to even) in exact arithmetic,
    over ten. ``p = fl(10 v)`` lies on the same side of every half-integer as ``10 v`` unless it
    *is* one; then the sign of the product's exact error decides (zero: a true tie, to even).
    """
    n, m = values.shape
    unsure = 0
    for i in range(n):
        for j in range(m):
            v = values[i, j]
            k = kind[j]
            exact[i, j] = True
            if not math.isfinite(v):
                out[i, j] = v
            elif k == _K_ROUND1:
                if abs(v) >= 4.0e14:
                    exact[i, j] = False
                    unsure += 1
                    out[i, j] = v
                    continue
                p, err = _times_ten(v)
                q = np.rint(p)
                if abs(p - q) == 0.5 and err != 0.0:  # p is a half-integer, 10 v is not
                    q = math.floor(p) + (1.0 if err > 0.0 else 0.0)
                r = q / 10.0
                out[i, j] = 0.0 if r == 0.0 else r
            elif k in (_K_FLAG_WORD, _K_FLAG_NUMBER):
                out[i, j] = 1.0 if v != 0.0 else 0.0
            else:
                r = np.rint(v)
                out[i, j] = 0.0 if r == 0.0 else r
    return unsure


@njit(cache=True, nogil=True, inline="always")
def _number(v, zero_id, pos_ids, neg_ids, ids, vals, at):
    if v == 0.0:
        ids[at] = zero_id
        vals[at, 0] = 1.0
        vals[at, 1] = 0.0
        vals[at, 2] = 0.0
        return
    a = abs(v)
    k = min(math.floor(math.log2(1.0 + a)), N_BUCKETS - 1)
    ids[at] = pos_ids[k] if v > 0 else neg_ids[k]
    slog = math.log1p(a)
    vals[at, 0] = 1.0
    vals[at, 1] = np.float32(slog if v > 0 else -slog)
    vals[at, 2] = np.float32(min(max(v / 10.0, -10.0), 10.0))


@njit(cache=True, nogil=True)
def _tokens(rounded, tpl, ids, vals):
    """Token ids and value features of one record's caption; its length.

    Args:
        rounded: ``float64[n_slots]`` the record's rounded slot values.
        tpl: The :class:`CaptionTemplate`.
        ids: ``int64[width]`` output token ids.
        vals: ``float32[width, 3]`` output value features.
    """
    n_slots = rounded.shape[0]
    words = tpl.words
    length = 0
    for s in range(n_slots):
        v = rounded[s]
        length = _words(tpl.prefix[s], ids, vals, length)
        if tpl.optional[s] and not math.isfinite(v):
            length = _words(words[:1], ids, vals, length)
            continue
        if tpl.kind[s] == _K_FLAG_WORD:
            length = _words(words[1:2] if v != 0.0 else words[2:3], ids, vals, length)
        else:
            _number(v, tpl.zero_id, tpl.pos_ids, tpl.neg_ids, ids, vals, length)
            length += 1
        length = _words(tpl.suffix[s], ids, vals, length)
    return min(length, tpl.max_tokens)


@njit(cache=True, nogil=True, inline="always")
def _words(tokens, ids, vals, at):
    """Append the word tokens ``tokens`` (up to a -1) at ``at``; the new length."""
    for q in range(tokens.shape[0]):
        t = tokens[q]
        if t < 0:
            break
        ids[at] = t
        vals[at, 0] = 0.0
        vals[at, 1] = 0.0
        vals[at, 2] = 0.0
        at += 1
    return at


@njit(cache=True, nogil=True)
def _encode_kernel(rounded, tpl, width):
    """Tokens of the captions of ``rounded`` (``float64[n, n_slots]``) under the
    :class:`CaptionTemplate` ``tpl`` (as a plain tuple, see the module docstring):
    ``int64[n, width]`` ids, ``float32[n, width, 3]`` value features (zero-padded) and
    ``int64[n]`` lengths."""
    tpl = CaptionTemplate(*tpl)
    n = rounded.shape[0]
    ids = np.zeros((n, width), dtype=np.int64)
    vals = np.zeros((n, width, 3), dtype=np.float32)
    lengths = np.zeros(n, dtype=np.int64)
    for i in range(n):
        lengths[i] = _tokens(rounded[i], tpl, ids[i], vals[i])
        for t in range(lengths[i], width):
            ids[i, t] = 0
            vals[i, t, 0] = 0.0
            vals[i, t, 1] = 0.0
            vals[i, t, 2] = 0.0
    return ids, vals, lengths


@njit(cache=True, nogil=True, inline="always")
def _silu(x):
    return x / (np.float32(1.0) + np.exp(-x))


@njit(cache=True, nogil=True)
def _gather(buf, offsets, codes, out):
    """Slot values of raw record bytes ``uint8[n, itemsize]`` (a field's byte offset and type
    code per slot, see :data:`_TYPE_CODES`). Each value's bytes are copied into one 8-byte
    scratch word that typed views read back (no per-value array views)."""
    n = buf.shape[0]
    word = np.zeros(8, dtype=np.uint8)
    f8 = word.view(np.float64)
    f4 = word.view(np.float32)
    i8 = word.view(np.int64)
    i4 = word.view(np.int32)
    i2 = word.view(np.int16)
    i1 = word.view(np.int8)
    sizes = np.array([8, 4, 8, 4, 2, 1, 1])
    for i in range(n):
        for j in range(offsets.shape[0]):
            o = offsets[j]
            c = codes[j]
            for b in range(sizes[c]):
                word[b] = buf[i, o + b]
            if c == 0:
                out[i, j] = f8[0]
            elif c == 1:
                out[i, j] = f4[0]
            elif c == 2:
                out[i, j] = i8[0]
            elif c == 3:
                out[i, j] = i4[0]
            elif c == 4:
                out[i, j] = i2[0]
            elif c == 5:
                out[i, j] = i1[0]
            else:
                out[i, j] = word[0]


@njit(cache=True, nogil=True)
def _prepare(
    buf, offsets, codes, given, values, rounded, kind, optional, num, use_captions, use_numerics
):
    """Read and round the slot values for :func:`_score_kernel`; returns a status.

    Unless ``given``, the slot values are read from the record bytes ``buf`` (:func:`_gather`,
    with the fields' byte ``offsets`` and type ``codes``) into ``values`` and rounded into
    ``rounded`` (both ``float64[n, n_slots]``). ``UNSURE_ROUNDING``: a value needs Python's
    decimal rounding (the caller rounds it and calls again with ``given``); ``NOT_FINITE``: a
    required caption value or numeric input is not finite (the torch path raises the precise
    error). ``kind`` and ``optional`` are the :class:`CaptionTemplate`'s (its other arrays are
    left out: every argument costs at each call), ``num`` the :class:`NumericPlan` (as a plain
    tuple, see the module docstring).

    A function of its own, without fastmath: numba compiles the functions a kernel calls with
    the kernel's flags, and the exact rounding (:func:`_times_ten`) must not be reassociated.
    """
    num = NumericPlan(*num)
    n, n_slots = values.shape
    if not given:
        _gather(buf, offsets, codes, values)
        if use_captions:
            exact = np.empty((n, n_slots), dtype=np.bool_)
            if _round_slots(values, kind, rounded, exact):
                return UNSURE_ROUNDING
    if use_captions:
        for i in range(n):
            for j in range(n_slots):
                if not optional[j] and not math.isfinite(values[i, j]):
                    return NOT_FINITE
    if use_numerics and num.from_slots:
        num_slot, num_missing, num_fill = num.slot, num.missing, num.fill
        for i in range(n):
            for k in range(num_slot.shape[0]):
                required = not num_missing[k] and math.isnan(num_fill[k])
                if required and not math.isfinite(values[i, num_slot[k]]):
                    return NOT_FINITE
    return OK


# fastmath "nsz" only (no signed zeros: the ReLU's max vectorises). Not "nnan"/"ninf": the kernel
# tests for NaN (missing values) itself. Not "reassoc" and "contract": with them LLVM vectorised
# the dot products' sums and fused their products in an order that depends on the CPU it
# compiles for, so r_phi's last bits (and every C2T training after them) differed between an
# Intel AVX-512 machine and an AMD one; without them every sum runs in the source's order and
# the loops vectorise across independent outputs instead (the layers read their weights
# input-major). Not "arcp" and "afn": with them the LayerNorm's 1 / sqrt became ``rsqrtss`` and a
# Newton step, an estimate whose bits are the CPU maker's, not IEEE's. The test suite checks
# the bits for several CPU targets and that no estimate instruction is emitted.
_FAST = {"nsz"}


@njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy")
def _score_kernel(values, rounded, numerics, net, tpl, enc, num, out_heads, out):
    """``out[i] = r_phi(record i)`` and ``out_heads[i] =`` its head scores.

    The four structs come as plain tuples of their fields (see the module docstring).

    Args:
        values: ``float64[n, n_slots]`` slot values (:func:`_prepare`).
        rounded: ``float64[n, n_slots]`` their rounded forms (what the caption reads).
        numerics: ``float32[n, n_columns]`` standardised ``x(o)`` when ``num.from_slots`` is
            false (otherwise unused).
        net: The :class:`FrozenNet` as :func:`_input_major` gives it (``numeric_w`` and
            ``head_hidden_w`` transposed).
        tpl: The :class:`CaptionTemplate`.
        enc: The :class:`CaptionLayouts` (caption vectors :data:`LANES` wide, zero beyond
            ``enc.width``).
        num: The :class:`NumericPlan`.
        out_heads: ``float32[n, n_heads]`` output head scores.
        out: ``float32[n]`` output scores.
    """
    net = FrozenNet(*net)
    tpl = CaptionTemplate(*tpl)
    enc = CaptionLayouts(*enc)
    num = NumericPlan(*num)
    use_captions = net.uses_captions
    use_numerics = net.uses_numerics
    numerics_given = use_numerics and not num.from_slots
    num_slot, num_missing, num_fill, num_cap = num.slot, num.missing, num.fill, num.cap
    num_mean, num_std = num.mean, num.std
    kind, opt_slots, words = tpl.kind, tpl.opt_slots, tpl.words
    zero_id, pos_ids, neg_ids = tpl.zero_id, tpl.pos_ids, tpl.neg_ids
    static, neighbour, token_slot, lengths = enc.static, enc.neighbour, enc.token_slot, enc.lengths
    dc, context, vocab, value_w = enc.width, enc.context, enc.vocab, enc.value_w
    norm_w, norm_b = net.norm_w, net.norm_b
    num_wt, num_b = net.numeric_w, net.numeric_b  # input-major (_input_major)
    head1_wt, head1_b = net.head_hidden_w, net.head_hidden_b  # input-major (_input_major)
    head2_w, head2_b = net.head_out_w, net.head_out_b
    head_weights = net.head_weights
    n, n_slots = values.shape
    d = head1_b.shape[0]
    dn = num_b.shape[0] if use_numerics else 0
    width_in = (dc if use_captions else 0) + dn
    n_near = neighbour.shape[2]
    slot_id = np.zeros(n_slots, dtype=np.int64)
    slot_proj = np.zeros((n_slots + 1, LANES), dtype=np.float32)  # + a zero row
    zero_row = context.shape[0] - 1  # the context table ends with a zero row
    rows = np.full(MAX_WINDOW, zero_row, dtype=np.int64)
    acc = np.zeros(LANES, dtype=np.float32)
    feat = np.zeros(max(width_in, 1), dtype=np.float32)
    xnum = np.zeros(max(num_slot.shape[0], numerics.shape[1]), dtype=np.float32)
    hidden = np.zeros(d, dtype=np.float32)
    n_heads = head2_b.shape[0]
    eps = np.float32(net.norm_eps)
    dcap = 0
    for i in range(n):
        if use_captions:
            dcap = dc
            layout = 0
            for k in range(opt_slots.shape[0]):
                if math.isfinite(rounded[i, opt_slots[k]]):
                    layout |= 1 << k
            # the value tokens: ids and the projection of their value features
            for s in range(n_slots):
                v = rounded[i, s]
                f0 = np.float32(0.0)
                f1 = np.float32(0.0)
                f2 = np.float32(0.0)
                if not math.isfinite(v):
                    slot_id[s] = words[0]
                elif kind[s] == _K_FLAG_WORD:
                    slot_id[s] = words[1] if v != 0.0 else words[2]
                elif v == 0.0:
                    slot_id[s] = zero_id
                    f0 = np.float32(1.0)
                else:
                    m = abs(v)
                    b = min(math.floor(math.log2(1.0 + m)), N_BUCKETS - 1)
                    slot_id[s] = pos_ids[b] if v > 0 else neg_ids[b]
                    slog = math.log1p(m)
                    f0 = np.float32(1.0)
                    f1 = np.float32(slog if v > 0 else -slog)
                    f2 = np.float32(min(max(v / 10.0, -10.0), 10.0))
                for c in range(LANES):
                    slot_proj[s, c] = value_w[0, c] * f0 + value_w[1, c] * f1 + value_w[2, c] * f2
            length = lengths[layout]
            for c in range(LANES):
                acc[c] = 0.0
            for t in range(length):
                # Branch-free: absent terms read the zero rows (the last of each table).
                sp = token_slot[layout, t]
                sp = sp if sp >= 0 else n_slots
                for k in range(n_near):
                    e = neighbour[layout, t, k]
                    if e >= 0:
                        rows[k] = (e % MAX_WINDOW) * vocab + slot_id[e // MAX_WINDOW]
                    else:
                        rows[k] = zero_row
                r0 = rows[0]
                r1 = rows[1]
                if n_near <= 2:  # full captions: at most two value tokens in a window
                    for c in range(LANES):
                        x = static[layout, t, c] + slot_proj[sp, c] + context[r0, c]
                        x += context[r1, c]
                        acc[c] += max(x, np.float32(0.0))
                else:
                    r2 = rows[2]
                    r3 = rows[3]
                    r4 = rows[4]
                    for c in range(LANES):
                        x = static[layout, t, c] + slot_proj[sp, c] + context[r0, c]
                        x += context[r1, c] + context[r2, c] + context[r3, c] + context[r4, c]
                        acc[c] += max(x, np.float32(0.0))
            inv = np.float32(1.0) / np.float32(max(length, 1))
            mean = np.float32(0.0)
            for c in range(dc):
                acc[c] *= inv
                mean += acc[c]
            mean /= np.float32(dc)
            var = np.float32(0.0)
            for c in range(dc):
                dev = acc[c] - mean
                var += dev * dev
            var /= np.float32(dc)
            scale = np.float32(1.0) / np.sqrt(var + eps)
            for c in range(dc):
                feat[c] = (acc[c] - mean) * scale * norm_w[c] + norm_b[c]
        if use_numerics:
            if numerics_given:
                for k in range(numerics.shape[1]):
                    xnum[k] = numerics[i, k]
            else:
                for k in range(num_slot.shape[0]):
                    v = values[i, num_slot[k]]
                    if num_missing[k]:
                        x = 1.0 if math.isnan(v) else 0.0
                    else:
                        x = num_fill[k] if math.isnan(v) else min(v, num_cap[k])
                    xnum[k] = np.float32((x - num_mean[k]) / num_std[k])
            for c in range(dn):
                feat[dcap + c] = num_b[c]
            for k in range(num_wt.shape[0]):
                xk = xnum[k]
                for c in range(dn):
                    feat[dcap + c] += num_wt[k, c] * xk
            for c in range(dn):
                feat[dcap + c] = _silu(feat[dcap + c])
        for c in range(d):
            hidden[c] = head1_b[c]
        for k in range(width_in):
            fk = feat[k]
            for c in range(d):
                hidden[c] += head1_wt[k, c] * fk
        for c in range(d):
            hidden[c] = _silu(hidden[c])
        total = np.float32(0.0)
        for h in range(n_heads):
            x = head2_b[h]
            for c in range(d):
                x += head2_w[h, c] * hidden[c]
            out_heads[i, h] = x
            total += x * head_weights[h]
        out[i] = total


def _input_major(net: FrozenNet) -> FrozenNet:
    """``net`` with its numeric and hidden layers' weights transposed (``[inputs, outputs]``,
    contiguous), as :func:`_score_kernel` reads them: each output's sum then runs over the
    inputs in order while the inner loop runs across outputs, vectorised without reassociating
    any sum. Done once per scorer, not per call."""
    return net._replace(
        numeric_w=np.ascontiguousarray(net.numeric_w.T),
        head_hidden_w=np.ascontiguousarray(net.head_hidden_w.T),
    )


# ------------------------------------------------------------------------------ scorer
def unsupported_reason(config: Any) -> str | None:
    """Why a scorer of ``config`` (a :class:`~c2t_reward.distil.scorer.ScorerConfig`) has no
    compiled
    path (``None`` when it has one)."""
    if config.uses_captions and config.caption_variant not in TEMPLATE_VARIANTS:
        return (
            f"caption variant {config.caption_variant!r} has no fixed token template "
            f"(compiled: {', '.join(TEMPLATE_VARIANTS)})"
        )
    if config.uses_captions and config.n_layers:
        return f"n_layers={config.n_layers}: attention blocks run on the torch path"
    if config.uses_captions and config.conv_kernel > MAX_WINDOW:
        return f"conv_kernel={config.conv_kernel} is wider than the compiled kernel's {MAX_WINDOW}"
    if config.uses_captions and config.d_model > LANES:
        return f"d_model={config.d_model} is wider than the compiled kernel's {LANES} lanes"
    return None


_NO_BYTES = np.zeros((1, 1), dtype=np.uint8)
_NO_PLAN = np.zeros(len(SLOTS), dtype=np.int64)
_NO_NUMERICS = np.zeros((1, 1), dtype=np.float32)

#: Type codes of :func:`_gather` for the record field types it reads.
_TYPE_CODES: dict[str, int] = {
    "f8": 0,
    "f4": 1,
    "i8": 2,
    "i4": 3,
    "i2": 4,
    "i1": 5,
    "u1": 6,
    "b1": 6,
}


class CompiledScorer:
    """The compiled inference path of one frozen network.

    :class:`~c2t_reward.distil.scorer.Scorer` builds it (``Scorer.compiled``) and calls
    :meth:`scores`; records this path cannot read directly (a missing field, a required value
    that is not finite) are declined (``None``) and the scorer runs its torch path on them,
    which gives the same scores or raises its precise error.

    Args:
        net: The frozen network (``RewardNet.export()``); no attention blocks.
        caption_variant: The caption variant it reads (one of :data:`TEMPLATE_VARIANTS`), or
            ``None`` when it reads no captions.
        tokenizer: The caption tokenizer (``None`` without captions).
        numeric: The numeric standardisation, a :class:`~c2t_reward.distil.scorer.NumericFeatures`
            (its ``column_sources()``, ``mean``, ``std`` and ``transform``; ``None`` without
            numerics).
    """

    def __init__(
        self,
        net: FrozenNet,
        caption_variant: str | None,
        tokenizer: Any = None,
        numeric: Any = None,
    ) -> None:
        if net.uses_captions and (caption_variant is None or tokenizer is None):
            raise ValueError("a caption-reading net needs its caption variant and tokenizer")
        if net.uses_numerics and numeric is None:
            raise ValueError("a numeric-reading net needs its numeric standardisation")
        self.net = net
        self.numeric = numeric if net.uses_numerics else None
        if net.uses_captions:
            self.template = CaptionTemplate.build(caption_variant, tokenizer)
            self.layouts = CaptionLayouts.build(net, self.template)
        else:
            self.template = CaptionTemplate.empty()
            self.layouts = CaptionLayouts.empty()
        self.numeric_plan = NumericPlan.build(self.numeric)
        self._given_numerics = net.uses_numerics and not self.numeric_plan.from_slots
        self._captions, self._numerics = bool(net.uses_captions), bool(net.uses_numerics)
        self.n_heads = int(net.head_out_b.shape[0])
        # the structs as plain tuples, as the kernels take them (module docstring)
        self._structs = (
            tuple(_input_major(net)),
            tuple(self.template),
            tuple(self.layouts),
            tuple(self.numeric_plan),
        )
        self._plans: dict[np.dtype, tuple[np.ndarray, np.ndarray] | None] = {}

    def _plan(self, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray] | None:
        """Byte offsets and type codes of the slots in records of ``dtype`` (``None``: the
        dtype lacks a slot field or stores one in a type :func:`_gather` does not read)."""
        if dtype in self._plans:
            return self._plans[dtype]
        plan = None
        fields = dtype.fields or {}
        offsets, codes = [], []
        for slot in SLOTS:
            if slot.field not in fields:
                break
            sub, offset = fields[slot.field][:2]
            base = sub.base
            code = _TYPE_CODES.get(f"{base.kind}{base.itemsize}")
            if code is None or base.byteorder == ">" or (slot.index is None) != (sub.shape == ()):
                break
            if slot.index is not None:
                if slot.index >= int(np.prod(sub.shape)):
                    break
                offset += slot.index * base.itemsize
            offsets.append(offset)
            codes.append(code)
        else:
            plan = (np.asarray(offsets, dtype=np.int64), np.asarray(codes, dtype=np.int64))
        self._plans[dtype] = plan
        return plan

    # --------------------------------------------------------------------------- inputs
    def slot_values(self, records: np.ndarray) -> np.ndarray | None:
        """``float64[n, n_slots]`` raw slot values (as :func:`captions.slot_values`), or
        ``None`` when the records lack a slot field."""
        n = len(records)
        plan = self._plan(records.dtype) if records.dtype.names else None
        out = np.empty((n, len(SLOTS)), dtype=np.float64)
        if plan is not None:
            buf = np.ascontiguousarray(records).view(np.uint8).reshape(n, records.dtype.itemsize)
            _gather(buf, plan[0], plan[1], out)
            return out
        names = records.dtype.names or ()
        if any(s.field not in names for s in SLOTS):
            return None
        for j, slot in enumerate(SLOTS):
            col = records[slot.field]
            out[:, j] = col if slot.index is None else col.reshape(n, -1)[:, slot.index]
        return out

    def rounded_values(self, values: np.ndarray) -> np.ndarray:
        """Slot values rounded exactly as the caption text rounds them (module doc)."""
        rounded = np.empty_like(values)
        exact = np.empty(values.shape, dtype=np.bool_)
        if _round_slots(values, self.template.kind, rounded, exact):
            for i, j in zip(*np.nonzero(~exact), strict=True):
                r = float(f"{values[i, j]:.1f}")
                rounded[i, j] = 0.0 if r == 0.0 else r
        return rounded

    def encode(self, records: np.ndarray) -> EncodedCaptions:
        """The tokens the text path gives these records' captions (for checks and tests)."""
        if not self.net.uses_captions:
            raise ValueError("a numeric_only scorer reads no captions")
        values = self.slot_values(records)
        if values is None:
            raise ValueError("records lack caption fields")
        t = self.template
        ids, vals, lengths = _encode_kernel(self.rounded_values(values), tuple(t), t.max_length)
        width = max(int(lengths.max(initial=0)), 1)
        mask = np.arange(width)[None, :] < lengths[:, None]
        return EncodedCaptions(ids[:, :width], vals[:, :width], mask, lengths)

    # ---------------------------------------------------------------------------- score
    def scores(self, records: np.ndarray, heads: bool = False) -> np.ndarray | None:
        """Scores of ``records`` on the compiled path.

        Args:
            records: ``structured[n]`` records (checked by the caller).
            heads: Return the per-head scores ``float64[n, n_heads]`` instead of the combined
                ``float64[n]``.

        Returns:
            The scores, or ``None`` when these records need the torch path (a slot field is
            missing, or a value the caption or ``x(o)`` requires is not finite).
        """
        n = len(records)
        plan = self._plan(records.dtype) if n else None
        given = plan is None
        if plan is None:
            values = self.slot_values(records) if n else None
            if values is None:
                return None
            rounded = self.rounded_values(values) if self.net.uses_captions else values
            buf, offsets, codes = _NO_BYTES, _NO_PLAN, _NO_PLAN
        else:
            records = np.ascontiguousarray(records)
            # the records' bytes (a buffer view: cheaper than .view(), which checks the fields)
            buf = np.ndarray((n, records.dtype.itemsize), np.uint8, records)
            offsets, codes = plan
            values = np.empty((n, len(SLOTS)), dtype=np.float64)  # _prepare fills both
            rounded = np.empty((n, len(SLOTS)), dtype=np.float64)
        numerics = self.numeric.transform(records) if self._given_numerics else _NO_NUMERICS
        out_heads = np.empty((n, self.n_heads), dtype=np.float32)
        out = np.empty(n, dtype=np.float32)
        net, tpl, enc, num = self._structs
        for _ in range(2):
            status = _prepare(
                buf,
                offsets,
                codes,
                given,
                values,
                rounded,
                self.template.kind,
                self.template.optional,
                num,
                self._captions,
                self._numerics,
            )
            if status != UNSURE_ROUNDING:
                break
            rounded = self.rounded_values(values)  # values were read: round them in Python
            given = True
        if status == NOT_FINITE:
            return None
        _score_kernel(values, rounded, numerics, net, tpl, enc, num, out_heads, out)
        return (out_heads if heads else out).astype(np.float64)


__all__ = [
    "LANES",
    "MAX_WINDOW",
    "TEMPLATE_VARIANTS",
    "CaptionLayouts",
    "CaptionTemplate",
    "CompiledScorer",
    "FrozenNet",
    "NumericPlan",
    "unsupported_reason",
]
