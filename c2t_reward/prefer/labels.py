"""The label store and the preference set D_pref (paper eq. ``Dpref``).

Label store
-----------
:class:`LabelStore` is one SQLite file in WAL mode. A label is the judge's verdict on one
*ordered* question ``(caption_1, caption_2)``, keyed by the sha256 of (prompt sha256, judge name,
judge model_id, caption-schema hash, caption_1, caption_2): asking ``(c1, c2)`` and ``(c2, c1)``
are two labels. Verdicts are stored as ``1``, ``2`` or ``0`` (undecided). Each batch of answers is
written in one ``INSERT OR IGNORE`` transaction, so:

* a rerun never asks a stored question again;
* a labelling process killed at any moment loses at most the batch it was judging (asked again
  on the next run) and never leaves a partial or duplicate label (SQLite transactions are atomic
  and the key is the primary key);
* several processes may write at once (WAL mode, a busy timeout, ``BEGIN IMMEDIATE``); two that
  answer the same question keep the first answer.

Sharding and merging
--------------------
``label_pairs(..., shard=(k, n))`` labels only the pairs of shard ``k`` of ``n``
(:func:`shard_of`: a sha256 of the pair's two captions, sorted, so both orders of a pair, and
every judge and labeller, put it in the same shard). N labellers on N machines each take one
shard, into one shared store or into N stores; :func:`merge_stores` joins N stores into a new
one, resolving duplicates by key (the key already names the prompt, judge, model and settings,
so equal keys are the same question put to the same judge configuration):

* same key, same verdict: one row is kept (the earliest answer);
* same key, different verdicts (a judge sampling above temperature 0, or two labellers of the
  same shard racing in separate stores), by ``on_conflict``: ``first`` (default) keeps the
  earliest answer, as a shared store does when two labellers answer at once; ``undecided``
  stores 0, so that neither answer makes the pair decisive; ``error`` refuses to merge.

Each run of :func:`label_pairs` appends its throughput and cost counters (questions asked,
judge calls, prompt and completion tokens where the server reports usage, labels/s, the
shard) to the store's ``runs`` table (:meth:`LabelStore.runs`); a merge copies them.

Preference set
--------------
:func:`label_pairs` asks every sampled pair ``(a, b)`` as ``(c_a, c_b)`` and, by default, also as
``(c_b, c_a)``. A pair is **decisive** when both orders agree on the same observation (the first
says 1 and the second 2, or the reverse): the position-bias guard. With one order only, any
answer 1 or 2 is decisive. In the :class:`LabelSet`, label 1 means observation ``a`` is preferred.
The rule and the statistics are :mod:`c2t_reward.prefer.verdicts`' (shared with
:mod:`c2t_reward.prefer.judges.debias`).

Statistics (:class:`LabelStats`): the decisive rate (decisive pairs / pairs), the order agreement
(among pairs answered 1 or 2 in both orders, the share whose two answers name the same
observation) and the balance (share of answer 1 among the first-order answers; pairs are
oriented at random, so an unbiased judge gives about 0.5 and a judge that answers by position
gives about 0 or 1). :meth:`LabelStore.statistics` gives the same per judge over the whole store.

Template weights
----------------
The paper weighs each decisive pair by ``w ∝ 1 / nu(tpl(c1, c2))``, with ``nu`` the number of
occurrences of the pair's rendering template. Our captions always render the same 19 slots, so
what varies in the rendering, apart from digits, is the signature of each caption
(:func:`caption_signature`): the phase, how many approaches have a queue (0-4), the TTC state
(``none``: no closing pair, ``low``: under 1.5 s, ``ok``), the red-light flag, whether any harsh
brake occurred, and whether a nearest vehicle exists. The template of a pair is the unordered
pair of its two signatures (:func:`pair_template`); ``nu`` counts templates over the decisive
labels of the set, and the weights are normalised to mean 1 (:func:`template_weights`).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import secrets
import socket
import sqlite3
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from c2t_reward._sqlite import open_store
from c2t_reward.observe.buffer import ObservationBuffer
from c2t_reward.observe.captions import cached_parse
from c2t_reward.prefer.judges.base import Judge, Verdict
from c2t_reward.prefer.pairs import PairSet
from c2t_reward.prefer.prompts import Prompt, load_prompt
from c2t_reward.prefer.verdicts import balance, decisive, order_agreement
from c2t_reward.records import RewardError

#: Version of the store's table layout (kept in its ``meta`` table).
STORE_VERSION = "1"

#: Format tag of a saved :class:`LabelSet`.
LABELSET_FORMAT = "c2t-labelset/1"

#: TTC P10 (s) under which a caption's signature says ``low``.
TEMPLATE_TTC_LOW = 1.5

_COLUMNS = (
    "key",
    "pair_key",
    "prompt_sha256",
    "prompt_name",
    "judge",
    "model_id",
    "schema_hash",
    "caption_1",
    "caption_2",
    "verdict",
    "created",
)

_SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS labels (
    key TEXT PRIMARY KEY,          -- sha256 of the ordered question (see label_key)
    pair_key TEXT NOT NULL,        -- sha256 of the unordered question: links both orders
    prompt_sha256 TEXT NOT NULL,
    prompt_name TEXT NOT NULL,
    judge TEXT NOT NULL,
    model_id TEXT NOT NULL,
    schema_hash TEXT NOT NULL,
    caption_1 TEXT NOT NULL,
    caption_2 TEXT NOT NULL,
    verdict INTEGER NOT NULL CHECK (verdict IN (0, 1, 2)),  -- 0 = undecided
    created REAL NOT NULL          -- unix time of the answer
);
CREATE INDEX IF NOT EXISTS labels_pair_key ON labels (pair_key);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (  -- one row per labelling run: throughput and cost counters
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    started REAL NOT NULL,         -- unix time
    counters TEXT NOT NULL         -- JSON: see label_pairs (calls, tokens, labels/s, shard, ...)
);
CREATE TABLE IF NOT EXISTS in_flight (  -- questions a labeller is asking now (see claim)
    key TEXT PRIMARY KEY,
    owner TEXT NOT NULL,           -- host:pid:random of the labeller
    claimed REAL NOT NULL          -- unix time of the claim
);
"""

#: Seconds after which another labeller's claim on a question counts as abandoned (its
#: process died): the question is asked again.
CLAIM_TIMEOUT_S = 600.0


class LabelError(RewardError):
    """A label store, label set or labelling input is invalid (names the file or value)."""


def label_key(
    prompt_sha256: str,
    judge_name: str,
    model_id: str,
    schema_hash: str,
    caption_1: str,
    caption_2: str,
) -> str:
    """The store key of the ordered question ``(caption_1, caption_2)``: a sha256 hex digest.

    The digest covers the length-prefixed UTF-8 parts ``len:part;`` of (prompt sha256, judge
    name, model_id, schema hash, caption_1, caption_2).
    """
    # Length-prefixed parts: an unambiguous encoding, whatever characters the parts hold.
    parts = (prompt_sha256, judge_name, model_id, schema_hash, caption_1, caption_2)
    text = "".join(f"{len(p)}:{p};" for p in parts)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def pair_key(
    prompt_sha256: str,
    judge_name: str,
    model_id: str,
    schema_hash: str,
    caption_1: str,
    caption_2: str,
) -> str:
    """The key shared by both orders of a question (its captions sorted)."""
    lo, hi = sorted((caption_1, caption_2))
    return label_key(prompt_sha256, judge_name, model_id, schema_hash, lo, hi)


def parse_shard(text: str) -> tuple[int, int]:
    """``"K/N"`` as ``(k, n)``: shard ``k`` (0-based) of ``n``.

    Raises:
        LabelError: Not two integers with ``0 <= k < n``.
    """
    k_text, sep, n_text = str(text).partition("/")
    try:
        k, n = int(k_text), int(n_text)
    except ValueError:
        k, n = -1, 0
    if not sep or not 0 <= k < n:
        raise LabelError(f"--shard {text}: expected K/N with 0 <= K < N, e.g. 0/4 ... 3/4")
    return k, n


def shard_of(caption_1: str, caption_2: str, n: int) -> int:
    """The shard (``0 .. n-1``) of the pair of ``caption_1`` and ``caption_2``.

    A sha256 of the two captions, sorted and length-prefixed: the same for both orders, for
    every judge and prompt, and on every machine.
    """
    lo, hi = sorted((caption_1, caption_2))
    digest = hashlib.sha256(f"{len(lo)}:{lo};{len(hi)}:{hi};".encode()).digest()
    return int.from_bytes(digest[:8], "big") % int(n)


SQL_CHUNK = 500  # keys per ``IN (...)`` query, below SQLite's host-parameter limit


def select_in(db: sqlite3.Connection, sql: str, keys: Sequence[str]) -> Iterable[tuple]:
    """The rows of ``sql`` (a query ending in ``IN``) for ``keys``, asked SQL_CHUNK at a time."""
    for i in range(0, len(keys), SQL_CHUNK):
        part = keys[i : i + SQL_CHUNK]
        yield from db.execute(f"{sql} ({','.join('?' * len(part))})", part)


def insert_or_ignore(
    db: sqlite3.Connection,
    table: str,
    columns: Sequence[str],
    values: list[tuple],
    after: Callable[[sqlite3.Cursor], None] | None = None,
) -> int:
    """Insert ``values`` (tuples over ``columns``) into ``table`` in one transaction, keeping
    the rows whose key exists; ``after(cursor)`` runs in the same transaction. Returns the rows
    inserted (the label store and the LLM controller's answer cache write this way)."""
    if not values:
        return 0
    marks = ",".join("?" * len(columns))
    cur = db.cursor()
    cur.execute("BEGIN IMMEDIATE")
    try:
        before = db.total_changes
        cur.executemany(
            f"INSERT OR IGNORE INTO {table} ({','.join(columns)}) VALUES ({marks})", values
        )
        inserted = db.total_changes - before
        if after is not None:
            after(cur)
        cur.execute("COMMIT")
    except BaseException:
        cur.execute("ROLLBACK")
        raise
    return int(inserted)


@dataclass(frozen=True)
class LabelRow:
    """One stored label (see the store's columns)."""

    key: str
    pair_key: str
    prompt_sha256: str
    prompt_name: str
    judge: str
    model_id: str
    schema_hash: str
    caption_1: str
    caption_2: str
    verdict: int
    created: float


class LabelStore:
    """The SQLite label store (WAL mode; safe across processes and kills).

    Args:
        path: The database file (created with its folder if missing).
        timeout: Seconds a writer waits for another one's lock before failing.

    Raises:
        LabelError: The file cannot be opened or is not a label store.
    """

    def __init__(self, path: str | os.PathLike, *, timeout: float = 60.0) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db, version, columns = open_store(
                self.path,
                timeout=timeout,
                schema_sql=_SCHEMA_SQL,
                meta_key="store_version",
                version=STORE_VERSION,
                table="labels",
            )
        except sqlite3.DatabaseError as exc:
            raise LabelError(f"{self.path}: not a usable label store (SQLite: {exc})") from None
        except OSError as exc:
            raise LabelError(f"{self.path}: cannot open the label store: {exc}") from None
        if version != STORE_VERSION or tuple(columns) != _COLUMNS:
            self._db.close()
            raise LabelError(
                f"{self.path}: label store version {version!r} with columns {columns}, expected "
                f"version {STORE_VERSION!r}"
            )
        try:
            verdict = self.integrity_check()
        except sqlite3.DatabaseError as exc:
            verdict = str(exc)
        if verdict != "ok":
            self._db.close()
            raise LabelError(
                f"{self.path}: the label store is damaged (SQLite integrity check: "
                f"{verdict[:300]}); restore a copy, or rebuild it with sqlite3's .recover"
            )
        #: Who this connection's claims belong to (see :meth:`claim`).
        self.owner = f"{socket.gethostname()}:{os.getpid()}:{secrets.token_hex(4)}"

    # ------------------------------------------------------------------ basics
    def close(self) -> None:
        """Close the connection."""
        self._db.close()

    def __enter__(self) -> LabelStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM labels").fetchone()[0])

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` result (``"ok"`` for a sound file)."""
        return str(self._db.execute("PRAGMA integrity_check").fetchone()[0])

    # ------------------------------------------------------------------ read / write
    def get_many(self, keys: Sequence[str]) -> dict[str, Verdict]:
        """The stored verdicts of ``keys`` (keys never asked are absent; undecided -> None)."""
        out: dict[str, Verdict] = {}
        sql = "SELECT key, verdict FROM labels WHERE key IN"
        for key, verdict in select_in(self._db, sql, list(keys)):
            out[key] = int(verdict) if verdict in (1, 2) else None
        return out

    def put_many(self, rows: Iterable[LabelRow]) -> int:
        """Insert labels in one transaction (existing keys are kept); returns rows inserted."""
        values = [tuple(getattr(r, c) for c in _COLUMNS) for r in rows]

        def release(cur: sqlite3.Cursor) -> None:  # the questions are no longer in flight
            cur.executemany("DELETE FROM in_flight WHERE key = ?", [(v[0],) for v in values])

        return insert_or_ignore(self._db, "labels", _COLUMNS, values, release)

    def claim(self, keys: Sequence[str], timeout_s: float = CLAIM_TIMEOUT_S) -> list[str]:
        """Claim the questions of ``keys`` that are neither answered nor being asked by another
        labeller (a claim older than ``timeout_s`` is an abandoned one), in one transaction.

        Labellers sharing a store claim a batch before asking it, so each question is asked
        once. Returns the claimed keys, in order.
        """
        keys = list(dict.fromkeys(keys))
        if not keys:
            return []
        now = time.time()
        cur = self._db.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            taken: set[str] = set()
            for i in range(0, len(keys), 400):
                part = keys[i : i + 400]
                marks = ",".join("?" * len(part))
                sql = f"SELECT key FROM labels WHERE key IN ({marks})"
                taken.update(k for (k,) in cur.execute(sql, part))
                sql = (
                    f"SELECT key, owner FROM in_flight WHERE key IN ({marks}) AND owner != ? "
                    "AND claimed > ?"
                )
                rows = cur.execute(sql, [*part, self.owner, now - timeout_s]).fetchall()
                taken.update(k for k, owner in rows if _alive(owner))
            mine = [k for k in keys if k not in taken]
            cur.executemany(
                "INSERT OR REPLACE INTO in_flight (key, owner, claimed) VALUES (?, ?, ?)",
                [(k, self.owner, now) for k in mine],
            )
            cur.execute("COMMIT")
        except BaseException:
            cur.execute("ROLLBACK")
            raise
        return mine

    def release(self) -> None:
        """Drop this connection's claims (questions it did not get to answer)."""
        self._db.execute("DELETE FROM in_flight WHERE owner = ?", (self.owner,))

    def rows(self) -> list[LabelRow]:
        """Every stored label, in insertion order."""
        cols = ",".join(_COLUMNS)
        return [LabelRow(*r) for r in self._db.execute(f"SELECT {cols} FROM labels ORDER BY rowid")]

    def record_run(self, counters: dict[str, Any]) -> None:
        """Append one labelling run's counters (JSON-serialisable) to the ``runs`` table."""
        started = float(counters.get("started", time.time()))
        self._db.execute(
            "INSERT INTO runs (started, counters) VALUES (?, ?)",
            (started, json.dumps(counters, sort_keys=True)),
        )

    def runs(self) -> list[dict[str, Any]]:
        """The counters of every labelling run recorded in this store, oldest first."""
        sql = "SELECT counters FROM runs ORDER BY started, id"
        return [json.loads(text) for (text,) in self._db.execute(sql)]

    # ------------------------------------------------------------------ export
    def _table(self) -> Any:
        import pyarrow as pa

        cols = ",".join(_COLUMNS)
        data = self._db.execute(f"SELECT {cols} FROM labels ORDER BY rowid").fetchall()
        arrays = list(zip(*data, strict=True)) if data else [[] for _ in _COLUMNS]
        types = [pa.string()] * 9 + [pa.int8(), pa.float64()]
        return pa.table(
            {c: pa.array(list(a), type=t) for c, a, t in zip(_COLUMNS, arrays, types, strict=True)}
        )

    def export_parquet(self, path: str | os.PathLike) -> Path:
        """Write every label to a Parquet file (columns as in the store; verdict 0 = undecided)."""
        import pyarrow.parquet as pq

        path = Path(path)
        try:
            pq.write_table(self._table(), path)
        except OSError as exc:
            raise LabelError(f"{path}: cannot write the Parquet export: {exc}") from None
        return path

    def export_csv(self, path: str | os.PathLike) -> Path:
        """Write every label to a CSV file with a header row (verdict 0 = undecided)."""
        path = Path(path)
        cols = ",".join(_COLUMNS)
        try:
            with open(path, "w", newline="", encoding="utf-8") as fh:
                writer = csv.writer(fh)
                writer.writerow(_COLUMNS)
                writer.writerows(self._db.execute(f"SELECT {cols} FROM labels ORDER BY rowid"))
        except OSError as exc:
            raise LabelError(f"{path}: cannot write the CSV export: {exc}") from None
        return path

    # ------------------------------------------------------------------ statistics
    def statistics(self) -> list[dict[str, Any]]:
        """Label statistics per (judge, model_id, prompt, schema) over the whole store.

        Each dict: ``judge``, ``model_id``, ``prompt_name``, ``prompt_sha256``, ``schema_hash``,
        ``questions``, ``answered_rate`` (share answered 1 or 2), ``share_1`` (share of 1 among
        answered: :func:`c2t_reward.prefer.verdicts.balance` of every stored answer),
        ``both_orders``
        (questions whose reverse is stored too, counted as pairs), ``decisive`` (such pairs
        whose answers agree: :func:`c2t_reward.prefer.verdicts.decisive`), ``order_agreement``
        (:func:`c2t_reward.prefer.verdicts.order_agreement` of those pairs).

        The definitions are :mod:`c2t_reward.prefer.verdicts`', written as one SQL aggregate: a
        store
        holds every answer of every labelling run, each row with its two captions, which SQLite
        counts in place where Python would first load every row. A pair's two rows share its
        ``pair_key``; with verdicts coded 0, 1, 2, "both answered and naming the same
        observation" is ``MIN(verdict) > 0 AND SUM(verdict) = 3``, as in
        :func:`~c2t_reward.prefer.verdicts.agreed_labels` (the tests check the two agree on a
        store).
        """
        groups = self._db.execute(
            """
            SELECT judge, model_id, prompt_name, prompt_sha256, schema_hash, COUNT(*),
                   SUM(verdict > 0), SUM(verdict = 1)
            FROM labels GROUP BY judge, model_id, prompt_sha256, prompt_name, schema_hash
            ORDER BY judge, model_id, prompt_name
            """
        ).fetchall()
        pairs = self._db.execute(
            """
            SELECT judge, model_id, prompt_sha256, schema_hash, COUNT(*),
                   SUM(both_answered), SUM(agree)
            FROM (
                SELECT judge, model_id, prompt_sha256, schema_hash,
                       MIN(verdict) > 0 AS both_answered,
                       (MIN(verdict) > 0 AND SUM(verdict) = 3) AS agree
                FROM labels GROUP BY pair_key HAVING COUNT(*) = 2
            ) GROUP BY judge, model_id, prompt_sha256, schema_hash
            """
        ).fetchall()
        by_group = {tuple(r[:4]): r[4:] for r in pairs}
        out = []
        for judge, model_id, pname, psha, schema, n, answered, ones in groups:
            n_pairs, both, agree = by_group.get((judge, model_id, psha, schema), (0, 0, 0))
            answered = int(answered or 0)
            out.append(
                {
                    "judge": judge,
                    "model_id": model_id,
                    "prompt_name": pname,
                    "prompt_sha256": psha,
                    "schema_hash": schema,
                    "questions": int(n),
                    "answered_rate": answered / n if n else math.nan,
                    "share_1": int(ones or 0) / answered if answered else math.nan,
                    "both_orders": int(n_pairs),
                    "decisive": int(agree or 0),
                    "order_agreement": int(agree or 0) / int(both) if both else math.nan,
                }
            )
        return out


# ---------------------------------------------------------------------------- templates
def caption_signature(caption: str | dict[str, Any]) -> str:
    """The coarse rendering signature of one caption (see the module docstring)."""
    c = cached_parse(caption) if isinstance(caption, str) else caption
    ttc = c["ttc_p10"]
    ttc_state = "none" if math.isnan(ttc) else ("low" if ttc < TEMPLATE_TTC_LOW else "ok")
    queued = sum(1 for q in c["queue"] if q > 0)
    return (
        f"phase={int(c['phase'])};queued={queued};ttc={ttc_state};"
        f"red={'yes' if c['red_light_risk'] else 'no'};"
        f"harsh={'yes' if c['harsh_brakes'] > 0 else 'no'};"
        f"near={'none' if math.isnan(c['near_speed']) else 'yes'}"
    )


def pair_template(signature_1: str, signature_2: str) -> str:
    """The template of a caption pair: its two signatures, unordered."""
    lo, hi = sorted((signature_1, signature_2))
    return f"{lo} | {hi}"


def template_weights(templates: Sequence[str]) -> np.ndarray:
    """``w ∝ 1 / nu(template)``, normalised to mean 1 (``float64[len(templates)]``)."""
    if len(templates) == 0:
        return np.zeros(0)
    counts = Counter(templates)
    w = np.array([1.0 / counts[t] for t in templates])
    return w / w.mean()


# ---------------------------------------------------------------------------- label sets
@dataclass
class LabelStats:
    """Statistics of one labelling run (see the module docstring).

    Attributes:
        judge: Judge name.
        model_id: Judge model id.
        prompt: Prompt name.
        pairs: Pairs labelled.
        questions: Distinct ordered questions.
        asked: Questions this labeller asked (the others came from the store, answered
            before or meanwhile by another labeller).
        cached: Questions answered from the store.
        decisive: Decisive pairs.
        decisive_rate: ``decisive / pairs``.
        order_agreement: Among pairs answered 1 or 2 in both orders, the share that agree
            (NaN with one order or no such pair).
        balance: Share of answer 1 among the first-order answers 1 or 2 (NaN if none).
        answered_rate: Share of the questions answered 1 or 2.
        both_orders: Whether both orders were asked.
    """

    judge: str
    model_id: str
    prompt: str
    pairs: int
    questions: int
    asked: int
    cached: int
    decisive: int
    decisive_rate: float
    order_agreement: float
    balance: float
    answered_rate: float
    both_orders: bool


def _labelset_arrays() -> tuple[str, ...]:
    return (
        "a_idx",
        "b_idx",
        "label",
        "weight",
        "template",
        "pair_a",
        "pair_b",
        "verdict_1",
        "verdict_2",
        "metadata",
    )


@dataclass
class LabelSet:
    """The decisive preferences D_pref over an observation buffer, ready for a scorer.

    Attributes:
        a_idx: ``int64[m]`` buffer index of observation a (caption 1 in the first order).
        b_idx: ``int64[m]`` buffer index of observation b.
        label: ``int8[m]``: 1 if a is preferred, 2 if b is.
        weight: ``float64[m]`` template-frequency weight (mean 1).
        template: ``str[m]`` the pair's template.
        pair_a: ``int64[n]`` every labelled pair's a (decisive or not).
        pair_b: ``int64[n]`` every labelled pair's b.
        verdict_1: ``int8[n]`` answer to ``(c_a, c_b)``: 1, 2 or 0 (undecided).
        verdict_2: ``int8[n]`` answer to ``(c_b, c_a)`` (0 when not asked or undecided).
        metadata: Prompt, judge, schema, buffer and pairing facts, and the statistics.
    """

    a_idx: np.ndarray
    b_idx: np.ndarray
    label: np.ndarray
    weight: np.ndarray
    template: np.ndarray
    pair_a: np.ndarray
    pair_b: np.ndarray
    verdict_1: np.ndarray
    verdict_2: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.a_idx)

    @property
    def preferred(self) -> np.ndarray:
        """``int64[m]`` buffer index of the preferred observation of each decisive pair."""
        return np.where(self.label == 1, self.a_idx, self.b_idx)

    @property
    def rejected(self) -> np.ndarray:
        """``int64[m]`` buffer index of the other observation."""
        return np.where(self.label == 1, self.b_idx, self.a_idx)

    @property
    def stats(self) -> LabelStats | None:
        """The statistics of the run that made the set (``None`` if unknown)."""
        s = self.metadata.get("stats")
        return LabelStats(**s) if isinstance(s, dict) else None

    def save(self, path: str | os.PathLike) -> Path:
        """Write the set to an ``.npz`` (temporary file, then renamed).

        Raises:
            LabelError: The file cannot be written.
        """
        path = Path(path)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        arrays = {k: getattr(self, k) for k in _labelset_arrays() if k != "metadata"}
        meta = dict(self.metadata, format=LABELSET_FORMAT)
        try:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays, metadata=np.asarray(json.dumps(meta)))
            os.replace(tmp, path)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise LabelError(f"{path}: cannot write the label set: {exc.strerror or exc}") from None
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> LabelSet:
        """Read a set written by :meth:`save`.

        Raises:
            LabelError: The file is missing, not a label set, or inconsistent.
        """
        path = Path(path)
        if not path.is_file():
            raise LabelError(f"{path}: no such label-set file")
        try:
            with np.load(path, allow_pickle=False) as npz:
                missing = [k for k in _labelset_arrays() if k not in npz.files]
                if missing:
                    raise LabelError(f"{path}: not a label set: lacks {', '.join(missing)}")
                arrays = {k: npz[k] for k in _labelset_arrays()}
            meta = json.loads(str(arrays.pop("metadata")))
        except (OSError, ValueError, EOFError) as exc:
            raise LabelError(f"{path}: not a readable label set: {exc}") from None
        if not isinstance(meta, dict) or meta.get("format") != LABELSET_FORMAT:
            raise LabelError(f"{path}: not a label set of format {LABELSET_FORMAT!r}")
        m = len(arrays["a_idx"])
        n = len(arrays["pair_a"])
        bad = [k for k in ("b_idx", "label", "weight", "template") if len(arrays[k]) != m]
        bad += [k for k in ("pair_b", "verdict_1", "verdict_2") if len(arrays[k]) != n]
        if bad:
            raise LabelError(f"{path}: label-set arrays of inconsistent length: {', '.join(bad)}")
        if m and not np.isin(arrays["label"], (1, 2)).all():
            raise LabelError(f"{path}: labels must be 1 or 2")
        return cls(**arrays, metadata=meta)


def _verdict_code(value: Any, judge: Judge) -> int:
    if value is None:
        return 0
    if isinstance(value, int | np.integer) and int(value) in (1, 2):
        return int(value)
    raise LabelError(f"judge {judge.name!r} answered {value!r}; a verdict is 1, 2 or None")


def label_pairs(
    buffer: ObservationBuffer,
    pairs: PairSet,
    judge: Judge,
    prompt: Prompt | str,
    store: LabelStore | str | os.PathLike,
    both_orders: bool = True,
    progress: bool = True,
    *,
    batch_size: int = 32,
    claim_timeout_s: float = CLAIM_TIMEOUT_S,
    poll_s: float = 0.5,
    shard: tuple[int, int] | None = None,
) -> LabelSet:
    """Label ``pairs`` with ``judge`` under ``prompt``, through the store (resumable).

    Args:
        buffer: The observation buffer the pairs index.
        pairs: The sampled pairs.
        judge: The judge.
        prompt: A :class:`Prompt`, or a prompt name or file for :func:`load_prompt`.
        store: A :class:`LabelStore` or its file.
        both_orders: Ask every pair in both orders (a label is decisive only if they agree).
        progress: Show a tqdm bar on stderr.
        batch_size: Questions per ``judge_many`` call and per store transaction.
        claim_timeout_s: Labellers sharing the store claim each batch before asking it
            (:meth:`LabelStore.claim`), so each question is asked once; a claim older than
            this is taken to be a dead labeller's, and its questions are asked again.
        poll_s: Seconds between two looks at the store while the questions left are being
            asked by another labeller.
        shard: ``(k, n)``: label only the pairs of shard ``k`` of ``n`` (:func:`shard_of`).

    Returns:
        The :class:`LabelSet` (decisive pairs, template weights, all answers and statistics);
        its ``metadata["throughput"]`` holds this run's counters, also appended to the
        store's ``runs`` table: ``questions_asked``, ``calls``, ``prompt_tokens``,
        ``completion_tokens`` and ``usage_reported`` (from the judge's ``counters()``, where
        it has them: the openai judge counts the server's ``usage``), ``wall_s`` (asking),
        ``labels_per_s`` (questions asked per second of it), ``shard``, ``host``, ``started``.

    Raises:
        LabelError: Pairs outside the buffer, a bad batch size or a bad judge answer.
    """
    if not (isinstance(batch_size, int) and batch_size >= 1):
        raise LabelError(f"batch_size: expected an integer >= 1, got {batch_size!r}")
    prompt = prompt if isinstance(prompt, Prompt) else load_prompt(prompt)
    own_store = not isinstance(store, LabelStore)
    store = LabelStore(store) if own_store else store
    try:
        a = np.asarray(pairs.a, dtype=np.int64)
        b = np.asarray(pairs.b, dtype=np.int64)
        n = len(buffer)
        if len(a) and (min(a.min(), b.min()) < 0 or max(a.max(), b.max()) >= n):
            raise LabelError(f"pairs index observations outside the buffer (size {n})")
        schema = buffer.schema_hash
        ident = (prompt.sha256, judge.name, judge.model_id, schema)
        cap = buffer.captions
        if shard is not None:
            k_shard, n_shard = shard
            if not 0 <= int(k_shard) < int(n_shard):
                raise LabelError(f"shard: expected (k, n) with 0 <= k < n, got {shard!r}")
            mine = [
                shard_of(str(cap[i]), str(cap[j]), n_shard) == k_shard
                for i, j in zip(a.tolist(), b.tolist(), strict=True)
            ]
            a, b = a[np.asarray(mine, dtype=bool)], b[np.asarray(mine, dtype=bool)]
        questions: dict[str, tuple[str, str]] = {}
        first_keys, second_keys = [], []
        for i, j in zip(a.tolist(), b.tolist(), strict=True):
            ca, cb = str(cap[i]), str(cap[j])
            k1 = label_key(*ident, ca, cb)
            questions.setdefault(k1, (ca, cb))
            first_keys.append(k1)
            if both_orders:
                k2 = label_key(*ident, cb, ca)
                questions.setdefault(k2, (cb, ca))
                second_keys.append(k2)
        known = store.get_many(list(questions))
        todo = [k for k in questions if k not in known]
        bar = None
        if progress and todo:
            from tqdm import tqdm

            bar = tqdm(
                total=len(todo), unit="q", desc=f"label ({judge.name})", leave=False, disable=None
            )
        pending = list(todo)
        asked_total = 0
        started = time.time()
        t_ask = time.perf_counter()
        before = _judge_counters(judge)
        try:
            while pending:
                asked = 0
                for start in range(0, len(pending), batch_size):
                    keys = store.claim(pending[start : start + batch_size], claim_timeout_s)
                    if keys:
                        store.put_many(_ask(keys, questions, judge, prompt, ident, schema))
                        asked += len(keys)
                        if bar is not None:
                            bar.update(len(keys))
                answered = store.get_many(pending)
                left = [k for k in pending if k not in answered]
                if bar is not None:  # the questions other labellers answered meanwhile
                    bar.update(len(pending) - len(left) - asked)
                asked_total += asked
                if left and not asked:
                    time.sleep(poll_s)  # all being asked by others: wait for their answers
                pending = left
        finally:
            store.release()
            if bar is not None:
                bar.close()
        wall_s = time.perf_counter() - t_ask
        after = _judge_counters(judge)
        throughput: dict[str, Any] = {
            k: after.get(k, 0) - before.get(k, 0)
            for k in ("calls", "prompt_tokens", "completion_tokens", "usage_reported")
        }
        throughput |= {
            "questions_asked": asked_total,
            "wall_s": wall_s,
            "labels_per_s": asked_total / wall_s if asked_total and wall_s > 0 else 0.0,
            "shard": None if shard is None else f"{shard[0]}/{shard[1]}",
            "judge": judge.name,
            "model_id": judge.model_id,
            "prompt": prompt.name,
            "host": socket.gethostname(),
            "started": started,
        }
        store.record_run(throughput)
        # Another process may have answered first: the store's answer is the one that counts.
        final = store.get_many(list(questions))
    finally:
        if own_store:
            store.close()

    v1 = np.array([final.get(k) or 0 for k in first_keys], dtype=np.int8)
    if both_orders:
        v2 = np.array([final.get(k) or 0 for k in second_keys], dtype=np.int8)
        kept = decisive(v1, v2)
        agreement = order_agreement(v1, v2)
    else:
        v2 = np.zeros(len(v1), dtype=np.int8)
        kept = decisive(v1)
        agreement = math.nan
    answered_all = sum(1 for k in questions if final.get(k) is not None)
    idx = np.flatnonzero(kept)
    signatures: dict[int, str] = {}

    def signature(i: int) -> str:
        if i not in signatures:
            signatures[i] = caption_signature(str(cap[i]))
        return signatures[i]

    templates = [pair_template(signature(int(a[k])), signature(int(b[k]))) for k in idx]
    stats = LabelStats(
        judge=judge.name,
        model_id=judge.model_id,
        prompt=prompt.name,
        pairs=len(a),
        questions=len(questions),
        asked=asked_total,
        cached=len(questions) - asked_total,
        decisive=len(idx),
        decisive_rate=len(idx) / len(a) if len(a) else math.nan,
        order_agreement=agreement,
        balance=balance(v1),
        answered_rate=answered_all / len(questions) if questions else math.nan,
        both_orders=bool(both_orders),
    )
    meta = {
        "format": LABELSET_FORMAT,
        "prompt": prompt.name,
        "prompt_sha256": prompt.sha256,
        "prompt_focus": prompt.focus,
        "judge": judge.name,
        "model_id": judge.model_id,
        "schema_hash": schema,
        "buffer": {
            k: buffer.metadata.get(k)
            for k in ("scenario", "controller", "episodes", "seconds", "seeds", "created")
        },
        "n_observations": len(buffer),
        "buffer_sha256": buffer.fingerprint,
        "pairs": pairs.describe(),
        "shard": None if shard is None else [int(shard[0]), int(shard[1])],
        "stats": asdict(stats),
        "throughput": throughput,
    }
    return LabelSet(
        a_idx=a[idx],
        b_idx=b[idx],
        label=v1[idx].astype(np.int8),
        weight=template_weights(templates),
        template=np.asarray(templates, dtype=str),
        pair_a=a,
        pair_b=b,
        verdict_1=v1,
        verdict_2=v2,
        metadata=meta,
    )


def _alive(owner: str) -> bool:
    """Whether the labeller ``host:pid:token`` may still be running (a process of this host
    that is gone has abandoned its claims; another host's are trusted until they time out)."""
    host, _, rest = owner.partition(":")
    pid = rest.partition(":")[0]
    if host != socket.gethostname() or not pid.isdigit():
        return True
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True


def _judge_counters(judge: Judge) -> dict[str, int]:
    """The judge's running call and token counters (none for judges that keep none)."""
    counters = getattr(judge, "counters", None)
    return dict(counters()) if callable(counters) else {}


#: The values of :func:`merge_stores`' ``on_conflict``.
ON_CONFLICT = ("first", "undecided", "error")


def merge_stores(
    out: str | os.PathLike, inputs: Sequence[str | os.PathLike], on_conflict: str = "first"
) -> dict[str, Any]:
    """Merge label stores into the new store ``out`` (see "Sharding and merging" above).

    Args:
        out: The merged store; must not exist yet.
        inputs: The stores to merge (at least one).
        on_conflict: What a key answered differently in two stores gets: ``first`` (the
            earliest answer; on equal times the earlier input's), ``undecided`` (0) or ``error``.

    Returns:
        ``{"inputs", "rows_read", "labels", "duplicates", "conflicts", "runs"}``: rows read
        from all inputs, labels written, duplicate rows with the same verdict dropped, keys
        with differing verdicts, and run records copied.

    Raises:
        LabelError: ``out`` exists or is one of the inputs, no input, a missing input, an
            unknown ``on_conflict``, or a conflict with ``on_conflict="error"`` (naming the
            key, its captions' judge and the stores).
    """
    if on_conflict not in ON_CONFLICT:
        raise LabelError(
            f"on_conflict: expected one of {', '.join(ON_CONFLICT)}, got {on_conflict!r}"
        )
    out = Path(out)
    paths = [Path(p) for p in inputs]
    if not paths:
        raise LabelError("merge: no input label store given")
    if out.exists():
        raise LabelError(f"{out}: exists; merge writes a new store (pass an existing one as input)")
    for path in paths:
        if not path.is_file():
            raise LabelError(f"{path}: no such label store")
    chosen: dict[str, tuple[LabelRow, int]] = {}  # key -> (row, index of its input)
    conflicts: dict[str, set[int]] = {}
    rows_read = duplicates = 0
    runs: list[dict[str, Any]] = []
    for index, path in enumerate(paths):
        with LabelStore(path) as store:
            rows = store.rows()
            runs.extend(store.runs())
        rows_read += len(rows)
        for row in rows:
            seen = chosen.get(row.key)
            if seen is None:
                chosen[row.key] = (row, index)
                continue
            kept, kept_index = seen
            if kept.verdict == row.verdict:
                duplicates += 1
            else:
                conflicts.setdefault(row.key, {kept.verdict}).add(row.verdict)
                if on_conflict == "error":
                    raise LabelError(
                        f"merge: key {row.key[:12]}... (judge {row.judge}, {row.model_id}) has "
                        f"verdict {kept.verdict} in {paths[kept_index]} and {row.verdict} in "
                        f"{path}; merge with on_conflict first or undecided"
                    )
            if row.created < kept.created:
                chosen[row.key] = (row, index)
    merged = []
    for key, (row, _) in chosen.items():
        if key in conflicts and on_conflict == "undecided":
            row = LabelRow(**{**asdict(row), "verdict": 0})
        merged.append(row)
    merged.sort(key=lambda r: (r.created, r.key))
    with LabelStore(out) as store:
        store.put_many(merged)
        for run in sorted(runs, key=lambda r: r.get("started", 0.0)):
            store.record_run(run)
    return {
        "inputs": [str(p) for p in paths],
        "rows_read": rows_read,
        "labels": len(merged),
        "duplicates": duplicates,
        "conflicts": len(conflicts),
        "runs": len(runs),
    }


def _ask(keys, questions, judge, prompt, ident, schema) -> list[LabelRow]:
    """The judge's answers to the claimed questions ``keys``, as store rows."""
    batch = [questions[k] for k in keys]
    answers = judge.judge_many(prompt.text, batch)
    if len(answers) != len(batch):
        raise LabelError(
            f"judge {judge.name!r} gave {len(answers)} answers to {len(batch)} questions"
        )
    now = time.time()
    rows = []
    for key, (c1, c2), v in zip(keys, batch, answers, strict=True):
        code = _verdict_code(v, judge)
        rows.append(
            LabelRow(
                key=key,
                pair_key=pair_key(*ident, c1, c2),
                prompt_sha256=prompt.sha256,
                prompt_name=prompt.name,
                judge=judge.name,
                model_id=judge.model_id,
                schema_hash=schema,
                caption_1=c1,
                caption_2=c2,
                verdict=code,
                created=now,
            )
        )
    return rows


__all__ = [
    "LABELSET_FORMAT",
    "ON_CONFLICT",
    "STORE_VERSION",
    "TEMPLATE_TTC_LOW",
    "LabelError",
    "LabelRow",
    "LabelSet",
    "LabelStats",
    "LabelStore",
    "caption_signature",
    "label_key",
    "label_pairs",
    "merge_stores",
    "pair_key",
    "pair_template",
    "parse_shard",
    "shard_of",
    "template_weights",
]
