"""Compiled inference of a frozen scorer: records -> caption tokens -> ``r_phi``, with no text.

The reward wrapper calls :meth:`c2t_reward.scorer.Scorer.score` at every decision step. The
reference path renders each record's caption as text (:mod:`c2t_reward.captions`), tokenizes it
(:mod:`c2t_reward.tokenizer`) and runs the torch model; for a batch of 12 records that is about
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
* The network (:class:`c2t_reward.scorer.RewardNet` without attention blocks, the default) is
  small enough that a plain loop over tokens and the 32-wide hidden vectors beats torch's
  per-operation overhead by an order of magnitude at these batch sizes.

The results equal the torch path's up to float32 rounding (the sums run in another order; the
tests bound the difference). A record's score does not depend on the rest of its batch.

Supported: scorer variants ``fusion``, ``caption_only`` and ``numeric_only``, with caption
variants ``full``, ``caption_only`` and ``numeric_only``, and no transformer blocks
(``n_layers = 0``). Anything else (``shuffled_no_units`` captions, ``n_layers >= 1``) runs on
the torch path: :func:`compile_scorer` returns ``None`` and says why in :func:`unsupported_reason`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from c2t_reward.captions import NONE_TEXT, SLOT_SEPARATOR, SLOTS
from c2t_reward.tokenizer import N_BUCKETS, EncodedCaptions, caption_pieces, number_value

if TYPE_CHECKING:  # pragma: no cover
    from c2t_reward.scorer import Scorer

#: Caption variants whose token sequence is a fixed template.
TEMPLATE_VARIANTS: tuple[str, ...] = ("full", "caption_only", "numeric_only")

# Value kinds of a slot in the kernel.
_K_ROUND0 = 0  # int / fixed0: nearest integer
_K_ROUND1 = 1  # fixed1: nearest tenth
_K_FLAG_WORD = 2  # yes / no words
_K_FLAG_NUMBER = 3  # 1 / 0 numbers (numeric_only captions)


class CaptionTemplate:
    """The token template of a caption variant under one tokenizer's vocabulary.

    Attributes:
        prefix: ``int64[n_slots, P]`` token ids before each slot's value (padded with -1): the
            ``;`` of the previous slot and the label's words.
        suffix: ``int64[n_slots, S]`` token ids after a present value (the unit), padded -1.
        kind: ``int64[n_slots]`` how the value becomes a token (module constants).
        optional: ``bool[n_slots]`` whether a missing value reads ``none``.
        none_id: Id of the word ``none``; ``yes_id``, ``no_id``: the flag words; ``words``
            the three as ``int64[3]``.
        zero_id, pos_ids, neg_ids: Ids of the number buckets ``<num:0>``, ``<num:+k>``,
            ``<num:-k>``.
        max_tokens: Captions are truncated to this many tokens.
    """

    def __init__(self, variant: str, tokenizer) -> None:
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
        self.variant = variant
        self.prefix = _padded(prefixes)
        self.suffix = _padded(suffixes)
        self.kind = np.asarray(kinds, dtype=np.int64)
        self.optional = _OPTIONAL
        self.none_id = index.get(NONE_TEXT, 1)
        self.yes_id = index.get("yes", 1)
        self.no_id = index.get("no", 1)
        self.zero_id = index["<num:0>"]
        self.pos_ids = np.asarray([index[f"<num:+{k}>"] for k in range(N_BUCKETS)], np.int64)
        self.neg_ids = np.asarray([index[f"<num:-{k}>"] for k in range(N_BUCKETS)], np.int64)
        self.max_tokens = int(tokenizer.max_tokens)
        self.words = np.asarray([self.none_id, self.yes_id, self.no_id], dtype=np.int64)
        # Tokens of the longest caption before truncation (every value present).
        self.max_length = int((self.prefix >= 0).sum() + (self.suffix >= 0).sum() + len(SLOTS))


#: ``bool[n_slots]``: the slots whose missing value reads ``none``.
_OPTIONAL = np.asarray([s.optional for s in SLOTS], dtype=np.bool_)


def _f32(t) -> np.ndarray:
    """A torch tensor as a C-contiguous float32 array."""
    return np.ascontiguousarray(t.detach().cpu().numpy().astype(np.float32))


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
def _tokens(
    rounded, prefix, suffix, kind, optional, words, zero_id, pos_ids, neg_ids, max_tokens, ids, vals
):
    """Token ids and value features of one record's caption (row of ``rounded``); its length."""
    n_slots = rounded.shape[0]
    length = 0
    for s in range(n_slots):
        v = rounded[s]
        length = _words(prefix[s], ids, vals, length)
        if optional[s] and not math.isfinite(v):
            length = _words(words[:1], ids, vals, length)
            continue
        if kind[s] == _K_FLAG_WORD:
            length = _words(words[1:2] if v != 0.0 else words[2:3], ids, vals, length)
        else:
            _number(v, zero_id, pos_ids, neg_ids, ids, vals, length)
            length += 1
        length = _words(suffix[s], ids, vals, length)
    return min(length, max_tokens)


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
def _encode_kernel(
    rounded, prefix, suffix, kind, optional, words, zero_id, pos_ids, neg_ids, max_tokens, width
):
    n = rounded.shape[0]
    ids = np.zeros((n, width), dtype=np.int64)
    vals = np.zeros((n, width, 3), dtype=np.float32)
    lengths = np.zeros(n, dtype=np.int64)
    for i in range(n):
        lengths[i] = _tokens(
            rounded[i],
            prefix,
            suffix,
            kind,
            optional,
            words,
            zero_id,
            pos_ids,
            neg_ids,
            max_tokens,
            ids[i],
            vals[i],
        )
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


#: Width of the kernel's per-token vectors: caption encoders up to this ``d_model`` are compiled,
#: their vectors zero-padded to it (a compile-time trip count lets LLVM unroll and vectorise the
#: per-token loops, which are the kernel's work).
LANES = 32
#: Widest token window (``conv_kernel``) of the compiled kernel; narrower ones read zero rows.
MAX_WINDOW = 5

#: Status codes of :func:`_score_kernel`.
OK, UNSURE_ROUNDING, NOT_FINITE = 0, 1, 2


@njit(cache=True, nogil=True)
def _prepare(
    buf,
    offsets,
    codes,
    given,
    values,
    rounded,
    kind,
    optional,
    use_captions,
    use_numerics,
    numerics_given,
    num_slot,
    num_missing,
    num_fill,
):
    """Read and round the slot values for :func:`_score_kernel`; returns a status.

    Unless ``given``, the slot values are read from the record bytes ``buf`` (:func:`_gather`)
    into ``values`` and rounded into ``rounded``. ``UNSURE_ROUNDING``: a value needs Python's
    decimal rounding (the caller rounds it and calls again with ``given``); ``NOT_FINITE``: a
    required caption value or numeric input is not finite (the caller's torch path raises the
    precise error).

    A function of its own, without fastmath: numba compiles the functions a kernel calls with
    the kernel's flags, and the exact rounding (:func:`_times_ten`) must not be reassociated.
    """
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
    if use_numerics and not numerics_given:
        for i in range(n):
            for k in range(num_slot.shape[0]):
                required = not num_missing[k] and math.isnan(num_fill[k])
                if required and not math.isfinite(values[i, num_slot[k]]):
                    return NOT_FINITE
    return OK


# fastmath without "nnan"/"ninf": the kernel tests for NaN (missing values) itself.
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, nogil=True, fastmath=_FAST, error_model="numpy")
def _score_kernel(
    values,
    rounded,
    numerics,
    numerics_given,
    num_slot,
    num_missing,
    num_fill,
    num_cap,
    num_mean,
    num_std,
    kind,
    opt_slots,
    words,
    zero_id,
    pos_ids,
    neg_ids,
    static,
    neighbour,
    token_slot,
    lengths,
    use_captions,
    use_numerics,
    dc,
    context,
    vocab,
    value_w,
    norm_w,
    norm_b,
    num_w,
    num_b,
    head1_w,
    head1_b,
    head2_w,
    head2_b,
    head_weights,
    out_heads,
    out,
):
    """``out[i] = r_phi(record i)`` and ``out_heads[i] =`` its head scores, from the slot
    values and their rounded forms (:func:`_prepare`).

    ``static[layout, t]`` is token ``t``'s pre-activation without its value tokens' terms (its
    position code, the value bias and the word tokens in its window), for the caption layout of
    a record (which optional slots read ``none``); ``neighbour[layout, t, k]`` is the k-th value
    token in the window of token ``t``, as ``slot * MAX_WINDOW + offset`` (-1: none), and
    ``token_slot[layout, t]`` the slot of token ``t`` when it is a value token. The caption
    vectors are :data:`LANES` wide (zero beyond ``dc``).
    """
    n, n_slots = values.shape
    d = head1_w.shape[0]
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
            scale = np.float32(1.0) / np.sqrt(var + np.float32(1e-5))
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
                x = num_b[c]
                for k in range(num_w.shape[1]):
                    x += num_w[c, k] * xnum[k]
                feat[dcap + c] = _silu(x)
        for c in range(d):
            x = head1_b[c]
            for k in range(width_in):
                x += head1_w[c, k] * feat[k]
            hidden[c] = _silu(x)
        total = np.float32(0.0)
        for h in range(n_heads):
            x = head2_b[h]
            for c in range(d):
                x += head2_w[h, c] * hidden[c]
            out_heads[i, h] = x
            total += x * head_weights[h]
        out[i] = total


# ------------------------------------------------------------------------------ scorer
def unsupported_reason(scorer: Scorer) -> str | None:
    """Why ``scorer`` has no compiled path (``None`` when it has one)."""
    cfg = scorer.config
    if cfg.uses_captions and cfg.caption_variant not in TEMPLATE_VARIANTS:
        return (
            f"caption variant {cfg.caption_variant!r} has no fixed token template "
            f"(compiled: {', '.join(TEMPLATE_VARIANTS)})"
        )
    if cfg.uses_captions and cfg.n_layers:
        return f"n_layers={cfg.n_layers}: attention blocks run on the torch path"
    if cfg.uses_captions and cfg.conv_kernel > MAX_WINDOW:
        return f"conv_kernel={cfg.conv_kernel} is wider than the compiled kernel's {MAX_WINDOW}"
    if cfg.uses_captions and cfg.d_model > LANES:
        return f"d_model={cfg.d_model} is wider than the compiled kernel's {LANES} lanes"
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
    """The compiled inference path of one frozen :class:`~c2t_reward.scorer.Scorer`.

    Built by :func:`compile_scorer`; :meth:`score` and :meth:`score_heads` take the same record
    arrays as the scorer's own methods. Records it cannot read directly (a missing field, a
    required value that is not finite, fields of other types) go to the scorer's torch path,
    which gives the same scores or raises its precise error.
    """

    def __init__(self, scorer: Scorer) -> None:
        reason = unsupported_reason(scorer)
        if reason:
            raise ValueError(f"scorer has no compiled path: {reason}")
        self.scorer = scorer
        cfg = scorer.config
        net = scorer.net
        self.use_captions = cfg.uses_captions
        self.use_numerics = cfg.uses_numerics
        self.optional = _OPTIONAL
        self.opt_slots = np.flatnonzero(_OPTIONAL).astype(np.int64)
        head1, head2 = net.head[0], net.head[-1]
        self.head1_w, self.head1_b = _f32(head1.weight), _f32(head1.bias)
        self.head2_w, self.head2_b = _f32(head2.weight), _f32(head2.bias)
        self.head_weights = _f32(net.head_weights)
        self.n_heads = len(self.head2_b)
        if self.use_captions:
            self.template = CaptionTemplate(cfg.caption_variant, scorer.tokenizer)
            self.kind = self.template.kind
            self.vocab = len(scorer.tokenizer)
            self.dc = cfg.d_model
            table = _lanes(_f32(net.context.weight))
            self.context = np.concatenate([table, np.zeros((1, LANES), np.float32)])
            self.value_w = _lanes(_f32(net.value_proj.weight).T)
            self.norm_w, self.norm_b = _f32(net.norm.weight), _f32(net.norm.bias)
            self._build_layouts(
                int(net.window),
                _lanes(_f32(net.position.weight)),
                _lanes(_f32(net.value_proj.bias)),
            )
        else:
            self.template = None
            self.kind = np.zeros(len(SLOTS), dtype=np.int64)
            self.vocab = 1
            self.dc = 1
            self.context = np.zeros((1, LANES), np.float32)  # only the zero row
            self.value_w = np.zeros((3, LANES), np.float32)
            self.norm_w = self.norm_b = np.zeros(1, np.float32)
            self.static = np.zeros((1, 1, LANES), np.float32)
            self.neighbour = np.full((1, 1, 2), -1, np.int64)
            self.token_slot = np.full((1, 1), -1, np.int64)
            self.lengths = np.zeros(1, np.int64)
        t = self.template
        self.words = t.words if t else np.zeros(3, np.int64)
        self.zero_id = t.zero_id if t else 0
        self.pos_ids = t.pos_ids if t else np.zeros(N_BUCKETS, np.int64)
        self.neg_ids = t.neg_ids if t else np.zeros(N_BUCKETS, np.int64)
        self._build_numerics(net)
        self._plans: dict[np.dtype, tuple[np.ndarray, np.ndarray] | None] = {}

    # ------------------------------------------------------------------------- building
    def _build_layouts(self, window: int, position: np.ndarray, value_b: np.ndarray) -> None:
        """Per caption layout (which optional slots read ``none``): tokens, their static
        pre-activations and where the value tokens sit (see :func:`_score_kernel`)."""
        t = self.template
        half = window // 2
        n_layouts = 1 << len(self.opt_slots)
        width = min(t.max_length, t.max_tokens)
        static = np.zeros((n_layouts, width, len(value_b)), dtype=np.float32)
        neighbour = np.full((n_layouts, width, MAX_WINDOW), -1, dtype=np.int64)
        token_slot = np.full((n_layouts, width), -1, dtype=np.int64)
        lengths = np.zeros(n_layouts, dtype=np.int64)
        vocab = self.vocab
        context = self.context.astype(np.float64)
        for layout in range(n_layouts):
            present = np.ones(len(SLOTS), dtype=bool)
            for k, s in enumerate(self.opt_slots):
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
                        pre = pre + context[o * vocab + tok]
                static[layout, pos] = pre
        # keep as many neighbour columns as some token needs (at least 2: the kernel reads 2)
        used = max(int((neighbour >= 0).sum(axis=2).max(initial=0)), 2)
        self.static, self.neighbour, self.token_slot, self.lengths = (
            static,
            np.ascontiguousarray(neighbour[:, :, :used]),
            token_slot,
            lengths,
        )

    def _build_numerics(self, net) -> None:
        """How each column of ``x(o)`` comes from a slot value (when every field is a slot's)."""
        from c2t_reward.scorer import _TTC_FIELDS, OPTIONAL_FIELDS, TTC_CAP

        self.num_slot = np.zeros(1, np.int64)
        self.num_missing = np.zeros(1, np.bool_)
        self.num_fill = self.num_cap = self.num_mean = self.num_std = np.zeros(1)
        self.numerics_from_slots = False
        if not self.use_numerics:
            self.num_w, self.num_b = np.zeros((1, 1), np.float32), np.zeros(1, np.float32)
            return
        lin = net.numeric[0]
        self.num_w, self.num_b = _f32(lin.weight), _f32(lin.bias)
        numeric = self.scorer.numeric
        where = {(s.field, s.index if s.index is not None else 0): j for j, s in enumerate(SLOTS)}
        slots, missing, fill, cap = [], [], [], []
        for fld, width in zip(numeric.fields, numeric.widths, strict=True):
            sources = [where.get((fld, k)) for k in range(width)]
            if any(j is None for j in sources) or (width > 1 and SLOTS[sources[0]].index is None):
                return  # a field that is no slot: x(o) comes from NumericFeatures
            optional = fld in OPTIONAL_FIELDS
            for j in sources:
                slots.append(j)
                missing.append(False)
                fill.append(OPTIONAL_FIELDS.get(fld, math.nan))
                cap.append(TTC_CAP if fld in _TTC_FIELDS else math.inf)
            if optional:
                for j in sources:
                    slots.append(j)
                    missing.append(True)
                    fill.append(math.nan)
                    cap.append(math.inf)
        self.num_slot = np.asarray(slots, dtype=np.int64)
        self.num_missing = np.asarray(missing, dtype=np.bool_)
        self.num_fill = np.asarray(fill, dtype=np.float64)
        self.num_cap = np.asarray(cap, dtype=np.float64)
        self.num_mean = np.asarray(numeric.mean, dtype=np.float64)
        self.num_std = np.asarray(numeric.std, dtype=np.float64)
        self.numerics_from_slots = True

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
        if _round_slots(values, self.kind, rounded, exact):
            for i, j in zip(*np.nonzero(~exact), strict=True):
                r = float(f"{values[i, j]:.1f}")
                rounded[i, j] = 0.0 if r == 0.0 else r
        return rounded

    def encode(self, records: np.ndarray) -> EncodedCaptions:
        """The tokens the text path gives these records' captions (for checks and tests)."""
        if self.template is None:
            raise ValueError("a numeric_only scorer reads no captions")
        t = self.template
        values = self.slot_values(records)
        if values is None:
            raise ValueError("records lack caption fields")
        ids, vals, lengths = _encode_kernel(
            self.rounded_values(values),
            t.prefix,
            t.suffix,
            t.kind,
            t.optional,
            t.words,
            t.zero_id,
            t.pos_ids,
            t.neg_ids,
            t.max_tokens,
            t.max_length,
        )
        width = max(int(lengths.max(initial=0)), 1)
        mask = np.arange(width)[None, :] < lengths[:, None]
        return EncodedCaptions(ids[:, :width], vals[:, :width], mask, lengths)

    # ---------------------------------------------------------------------------- score
    def _run(self, records: np.ndarray, heads: bool) -> np.ndarray:
        n = len(records)
        plan = self._plan(records.dtype) if n else None
        given = plan is None
        if plan is None:
            got = self.slot_values(records) if n else None
            if got is None:
                # The torch path scores what it can and raises its precise error otherwise.
                return self.scorer._score(records, None, heads, backend="torch")
            values = got
            rounded = self.rounded_values(values) if self.use_captions else values
            buf, offsets, codes = _NO_BYTES, _NO_PLAN, _NO_PLAN
        else:
            records = np.ascontiguousarray(records)
            buf = records.view(np.uint8).reshape(n, records.dtype.itemsize)
            offsets, codes = plan
            values = np.empty((n, len(SLOTS)), dtype=np.float64)  # _prepare fills both
            rounded = np.empty_like(values)
        numerics_given = self.use_numerics and not self.numerics_from_slots
        numerics = self.scorer.numeric.transform(records) if numerics_given else _NO_NUMERICS
        out_heads = np.empty((n, self.n_heads), dtype=np.float32)
        out = np.empty(n, dtype=np.float32)
        for _ in range(2):
            status = _prepare(
                buf,
                offsets,
                codes,
                given,
                values,
                rounded,
                self.kind,
                self.optional,
                self.use_captions,
                self.use_numerics,
                numerics_given,
                self.num_slot,
                self.num_missing,
                self.num_fill,
            )
            if status != UNSURE_ROUNDING:
                break
            rounded = self.rounded_values(values)  # values were read: round them in Python
            given = True
        if status == NOT_FINITE:
            return self.scorer._score(records, None, heads, backend="torch")
        _score_kernel(
            values,
            rounded,
            numerics,
            numerics_given,
            self.num_slot,
            self.num_missing,
            self.num_fill,
            self.num_cap,
            self.num_mean,
            self.num_std,
            self.kind,
            self.opt_slots,
            self.words,
            self.zero_id,
            self.pos_ids,
            self.neg_ids,
            self.static,
            self.neighbour,
            self.token_slot,
            self.lengths,
            self.use_captions,
            self.use_numerics,
            self.dc,
            self.context,
            self.vocab,
            self.value_w,
            self.norm_w,
            self.norm_b,
            self.num_w,
            self.num_b,
            self.head1_w,
            self.head1_b,
            self.head2_w,
            self.head2_b,
            self.head_weights,
            out_heads,
            out,
        )
        return (out_heads if heads else out).astype(np.float64)

    def score(self, records: np.ndarray) -> np.ndarray:
        """``float64[n]`` scores ``r_phi`` of ``records``."""
        return self._run(records, heads=False)

    def score_heads(self, records: np.ndarray) -> np.ndarray:
        """``float64[n, n_heads]`` per-head scores."""
        return self._run(records, heads=True)


def compile_scorer(scorer: Scorer) -> CompiledScorer | None:
    """The compiled path of ``scorer``, or ``None`` without one (see :func:`unsupported_reason`)."""
    if unsupported_reason(scorer) is not None:
        return None
    return CompiledScorer(scorer)


def inference_cost(
    scorer: Scorer, records: np.ndarray, batch: int = 12, calls: int = 200
) -> dict[str, float]:
    """Median microseconds per record of ``scorer.score`` on batches of ``batch`` records.

    Returns:
        ``{"torch": us, "compiled": us}`` (``compiled`` only when the scorer has that path).
    """
    import statistics
    import time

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
    "TEMPLATE_VARIANTS",
    "CaptionTemplate",
    "CompiledScorer",
    "compile_scorer",
    "inference_cost",
    "unsupported_reason",
]
