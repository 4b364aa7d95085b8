"""Opening the package's SQLite stores (the label store, the LLM answer cache) alike."""

from __future__ import annotations

import os
import sqlite3
import time


def open_store(
    path: str | os.PathLike,
    *,
    timeout: float,
    schema_sql: str,
    meta_key: str,
    version: str,
    table: str,
    wal: bool = True,
    check_same_thread: bool = True,
) -> tuple[sqlite3.Connection, str, list[str]]:
    """Connect to ``path`` (autocommit: transactions are explicit), switch it to WAL mode
    (``wal``), create the schema where missing and record ``version`` under ``meta_key`` of
    its ``meta`` table if none is there. Returns the connection, the version found and the
    columns of ``table``.

    Processes opening a new file at the same instant can get "database is locked" at once,
    without SQLite's busy handler (the WAL switch and the schema of a file another connection
    is creating); such an open is retried until ``timeout`` seconds have passed.

    Raises:
        sqlite3.DatabaseError: The file is not a database, stays locked, or refuses WAL mode.
        OSError: The file cannot be opened.
    """
    deadline = time.monotonic() + timeout
    while True:
        db = sqlite3.connect(
            path, timeout=timeout, isolation_level=None, check_same_thread=check_same_thread
        )
        try:  # connect's timeout is SQLite's busy timeout
            if wal:
                mode = db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                if str(mode).lower() != "wal":
                    raise sqlite3.DatabaseError(f"cannot switch to WAL mode (it is {mode})")
                # In WAL mode NORMAL loses no committed transaction when the process dies.
                db.execute("PRAGMA synchronous = NORMAL")
            db.executescript(schema_sql)
            db.execute("INSERT OR IGNORE INTO meta (key, value) VALUES (?, ?)", (meta_key, version))
            found = db.execute("SELECT value FROM meta WHERE key = ?", (meta_key,)).fetchone()[0]
            columns = [r[1] for r in db.execute(f"PRAGMA table_info({table})")]
            return db, found, columns
        except sqlite3.OperationalError as exc:
            db.close()
            transient = "locked" in str(exc) or "busy" in str(exc)
            if not transient or time.monotonic() > deadline:
                raise
            time.sleep(0.05)
        except BaseException:
            db.close()
            raise
