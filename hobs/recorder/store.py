"""The run recording: one SQLite database in WAL mode, written in batches, read by reports.

Tables (vectors are ``n`` little-endian float64 in a BLOB; times ``t`` are simulated
seconds, ``wall`` Unix seconds):

==============  =================================================================
``meta``        ``key``, ``value``: the config's text, swarm, mode, speed, start
``truth``       ``k`` (sample index, key), ``t``, ``x``: the true state
``estimates``   ``j``, ``agent`` (key), ``t = j T``, ``x = x_i(t_j)``, ``wall``
``graph``       ``version`` (key), ``at``, ``neighbors`` (JSON lists), ``absent``, ``reason``
``membership``  ``wall``, ``t``, ``role``, ``id``, ``alive`` (1 joined, 0 left)
``faults``      ``wall``, ``t``, ``kind``, ``detail``: injected faults and runtime changes
==============  =================================================================

Each batch is one transaction, and with WAL a killed writer loses at most the batch in
flight: what was committed stays readable. A restarted recorder appends.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS truth (k INTEGER PRIMARY KEY, t REAL NOT NULL, x BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS estimates (
    j INTEGER NOT NULL, agent INTEGER NOT NULL, t REAL NOT NULL, x BLOB NOT NULL, wall REAL,
    PRIMARY KEY (j, agent));
CREATE TABLE IF NOT EXISTS graph (
    version INTEGER PRIMARY KEY, at REAL NOT NULL, neighbors TEXT NOT NULL, absent TEXT, reason TEXT);
CREATE TABLE IF NOT EXISTS membership (
    wall REAL NOT NULL, t REAL, role TEXT NOT NULL, id INTEGER NOT NULL, alive INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS faults (wall REAL NOT NULL, t REAL, kind TEXT NOT NULL, detail TEXT);
"""

INSERTS = {
    "truth": "INSERT OR REPLACE INTO truth VALUES (?, ?, ?)",
    "estimates": "INSERT OR REPLACE INTO estimates VALUES (?, ?, ?, ?, ?)",
    "graph": "INSERT OR REPLACE INTO graph VALUES (?, ?, ?, ?, ?)",
    "membership": "INSERT INTO membership VALUES (?, ?, ?, ?, ?)",
    "faults": "INSERT INTO faults VALUES (?, ?, ?, ?)",
    "meta": "INSERT OR REPLACE INTO meta VALUES (?, ?)",
}

FILENAME = "recording.db"


def connect(path: str | Path) -> sqlite3.Connection:
    conn = sqlite3.connect(str(path), timeout=10.0)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=NORMAL")
    conn.executescript(SCHEMA)
    return conn


class Store:
    """Rows are queued with ``add`` and written by ``flush``, one transaction per batch."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.conn = connect(self.path)
        self.pending: dict[str, list[tuple]] = {}
        self.written = 0

    def add(self, table: str, row: tuple) -> None:
        self.pending.setdefault(table, []).append(row)

    def __len__(self) -> int:
        return sum(len(rows) for rows in self.pending.values())

    def flush(self) -> int:
        if not self.pending:
            return 0
        batch, self.pending = self.pending, {}
        count = 0
        with self.conn:
            for table, rows in batch.items():
                self.conn.executemany(INSERTS[table], rows)
                count += len(rows)
        self.written += count
        return count

    def close(self) -> None:
        self.flush()
        self.conn.close()


def vector(x: np.ndarray) -> bytes:
    return np.ascontiguousarray(x, dtype="<f8").tobytes()


class Recording:
    """A recording read back (also while it is still being written)."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        if path.is_dir():
            path = path / FILENAME
        if not path.exists():
            raise FileNotFoundError(path)
        self.path = path
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10.0)
        try:
            self.meta = dict(conn.execute("SELECT key, value FROM meta"))
            truth = conn.execute("SELECT k, t, x FROM truth ORDER BY k").fetchall()
            self.truth_k = np.array([r[0] for r in truth], dtype=int)
            self.truth_t = np.array([r[1] for r in truth], dtype=float)
            self.truth_x = np.array([np.frombuffer(r[2], "<f8") for r in truth])
            self.estimates = conn.execute(
                "SELECT j, agent, t, x FROM estimates ORDER BY j, agent"
            ).fetchall()
            self.graph = [
                {
                    "version": v,
                    "at": at,
                    "neighbors": json.loads(nb),
                    "absent": json.loads(ab or "[]"),
                    "reason": reason,
                }
                for v, at, nb, ab, reason in conn.execute("SELECT * FROM graph ORDER BY version")
            ]
            self.membership = conn.execute("SELECT * FROM membership ORDER BY wall").fetchall()
            self.faults = conn.execute("SELECT * FROM faults ORDER BY wall").fetchall()
        finally:
            conn.close()

    def counts(self) -> dict[str, Any]:
        return {
            "truth": len(self.truth_k),
            "estimates": len(self.estimates),
            "graph": len(self.graph),
            "membership": len(self.membership),
            "faults": len(self.faults),
        }


def recent_faults(path: str | Path, count: int = 4) -> list[tuple[float, str, str]]:
    """The last ``count`` faults and graph changes of a recording, ``(t, kind, detail)``,
    oldest first (cheap: for a view that joins a running swarm)."""
    path = Path(path)
    if path.is_dir():
        path = path / FILENAME
    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=2.0)
    except sqlite3.Error:
        return []
    try:
        rows = conn.execute(
            "SELECT t, kind, detail FROM faults ORDER BY wall DESC LIMIT ?", (count,)
        ).fetchall()
    except sqlite3.Error:
        return []
    finally:
        conn.close()
    return list(reversed(rows))
