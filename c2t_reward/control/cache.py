"""The LLM controller's answer cache: one SQLite file, keyed by the content of each question.

Built like the label store (:class:`c2t_reward.prefer.labels.LabelStore`): WAL mode, a busy
timeout, and one ``BEGIN IMMEDIATE ... INSERT OR IGNORE ... COMMIT`` transaction per batch of
answers. An answer's key is the sha256 of the length-prefixed parts (back end model id, prompt
template sha256, sampling settings as canonical JSON, prompt text) (:func:`answer_key`), so:

* a rerun of an episode asks the back end nothing it answered before (the engine is
  deterministic, so the same decisions give the same prompts again);
* a run killed at any moment (a crash, Ctrl-C) loses at most the batch being asked; the next run
  replays what was stored and asks from there on (resumable);
* several processes may share one file; two that answer the same question keep the first.

The raw reply is stored, not the parsed phase: a change of the parser needs no new calls.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from c2t_reward._sqlite import open_store
from c2t_reward.prefer.labels import insert_or_ignore, select_in
from c2t_reward.records import RewardError

#: Version of the cache's table layout (kept in its ``meta`` table).
CACHE_VERSION = "1"

_COLUMNS = ("key", "model_id", "template_sha256", "settings", "prompt", "answer", "created")

_SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS answers (
    key TEXT PRIMARY KEY,          -- sha256 of the question (see answer_key)
    model_id TEXT NOT NULL,        -- the back end's model id
    template_sha256 TEXT NOT NULL, -- sha256 of the prompt template file
    settings TEXT NOT NULL,        -- sampling settings, canonical JSON
    prompt TEXT NOT NULL,          -- the filled prompt
    answer TEXT NOT NULL,          -- the raw reply
    created REAL NOT NULL          -- unix time of the answer
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class AnswerCacheError(RewardError):
    """The answer cache file cannot be opened or is not an answer cache."""


def canonical_settings(settings: Mapping[str, Any]) -> str:
    """Sampling settings as canonical JSON (sorted keys, no spaces): part of every key."""
    return json.dumps(dict(settings), sort_keys=True, separators=(",", ":"))


def answer_key(model_id: str, template_sha256: str, settings: str, prompt: str) -> str:
    """The cache key of one question: sha256 hex digest of its length-prefixed parts."""
    parts = (model_id, template_sha256, settings, prompt)
    text = "".join(f"{len(p)}:{p};" for p in parts)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class AnswerRow:
    """One stored answer (see the table's columns)."""

    key: str
    model_id: str
    template_sha256: str
    settings: str
    prompt: str
    answer: str
    created: float


class AnswerCache:
    """The SQLite answer cache (WAL mode; safe across processes and kills).

    Args:
        path: The database file (created with its folder if missing), or ``":memory:"`` for a
            cache that lives as long as the object (nothing written to disk).
        timeout: Seconds a writer waits for another one's lock before failing.

    Raises:
        AnswerCacheError: The file cannot be opened or is not an answer cache.
    """

    def __init__(self, path: str | os.PathLike, *, timeout: float = 60.0) -> None:
        self.path = str(path)
        memory = self.path == ":memory:"
        try:
            if not memory:
                Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            # check_same_thread=False: the OpenAI back end answers from worker threads, but only
            # the controller's thread touches the connection
            self._db, version, columns = open_store(
                self.path,
                timeout=timeout,
                schema_sql=_SCHEMA_SQL,
                meta_key="cache_version",
                version=CACHE_VERSION,
                table="answers",
                wal=not memory,
                check_same_thread=False,
            )
        except sqlite3.DatabaseError as exc:
            raise AnswerCacheError(
                f"{self.path}: not a usable LLM answer cache (SQLite: {exc})"
            ) from None
        except OSError as exc:
            raise AnswerCacheError(
                f"{self.path}: cannot open the LLM answer cache: {exc}"
            ) from None
        if version != CACHE_VERSION or tuple(columns) != _COLUMNS:
            self._db.close()
            raise AnswerCacheError(
                f"{self.path}: not an LLM answer cache of version {CACHE_VERSION!r} (found "
                f"version {version!r}, columns {columns}); give another file"
            )

    def close(self) -> None:
        """Close the connection."""
        self._db.close()

    def __enter__(self) -> AnswerCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM answers").fetchone()[0])

    def get_many(self, keys: Sequence[str]) -> dict[str, str]:
        """The stored answers of ``keys`` (keys never answered are absent)."""
        sql = "SELECT key, answer FROM answers WHERE key IN"
        return dict(select_in(self._db, sql, list(dict.fromkeys(keys))))

    def put_many(self, rows: Iterable[AnswerRow]) -> int:
        """Insert answers in one transaction (existing keys are kept); returns rows inserted."""
        values = [tuple(getattr(r, c) for c in _COLUMNS) for r in rows]
        return insert_or_ignore(self._db, "answers", _COLUMNS, values)

    def rows(self) -> list[AnswerRow]:
        """Every stored answer, in insertion order."""
        cols = ",".join(_COLUMNS)
        sql = f"SELECT {cols} FROM answers ORDER BY rowid"
        return [AnswerRow(*r) for r in self._db.execute(sql)]


def new_row(
    model_id: str, template_sha256: str, settings: str, prompt: str, answer: str
) -> AnswerRow:
    """The row of a fresh answer (its key computed, stamped now)."""
    key = answer_key(model_id, template_sha256, settings, prompt)
    return AnswerRow(key, model_id, template_sha256, settings, prompt, answer, time.time())


__all__ = [
    "CACHE_VERSION",
    "AnswerCache",
    "AnswerCacheError",
    "AnswerRow",
    "answer_key",
    "canonical_settings",
    "new_row",
]
