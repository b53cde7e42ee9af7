"""The run recording: one SQLite database in WAL mode, written in batches, read by reports.

Tables (vectors are ``n`` little-endian float64 in a BLOB; times ``t`` are simulated
seconds, ``wall`` Unix seconds):

==============  =================================================================
``meta``        ``key``, ``value``: the config's text, swarm, mode, speed, duration, start
``truth``       ``k`` (sample index, key), ``t``, ``x``: the true state
``estimates``   ``j``, ``agent`` (key), ``t = j T``, ``x = x_i(t_j)``, ``wall``
``graph``       ``version`` (key), ``at``, ``neighbors`` (JSON lists), ``absent``, ``reason``
``membership``  ``wall``, ``t``, ``role``, ``id``, ``alive`` (1 joined, 0 left)
``faults``      ``wall``, ``t``, ``kind``, ``detail``: injected faults and runtime changes
==============  =================================================================

Each batch is one transaction, and with WAL a killed writer loses at most the batch in
flight: what was committed stays readable. A restarted recorder appends. A batch the disk
refuses stays queued for the next write; a file that cannot be read back is a
``RecordingError`` naming the path and the reason.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np

from hobs.errors import RecordingError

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
    """Open (or create) a recording for writing, in WAL mode, with its tables."""
    conn = sqlite3.connect(str(path), timeout=10.0)
    try:
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.executescript(SCHEMA)
    except BaseException:
        conn.close()
        raise
    return conn


def describe(exc: BaseException) -> str:
    """The reason of a write error, for one log line: ``database or disk is full``."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__


MAX_ROWS = 100_000
"""Rows a store holds while it cannot write: a row is a few numbers and one vector of ``n``
float64, about 200 bytes in memory for ``n = 4``, so some 20 MB. Rows, not bytes, because
the status counts rows and counting them costs nothing; at the examples' rates (a few
thousand rows a second in lockstep) the recorder gives up on time long before this."""


class Store:
    """Rows are queued with ``add`` and written by ``flush``, one transaction per batch.

    A batch that cannot be written (disk full, I/O error) is rolled back and stays queued,
    ahead of the rows added since, so that the next ``flush`` writes every row in order. At
    most ``max_rows`` are held: rows beyond are refused and counted in ``lost``. After
    ``close`` nothing touches the database: rows are refused and counted in ``after_close``.
    """

    def __init__(self, path: str | Path, max_rows: int = MAX_ROWS) -> None:
        self.path = Path(path)
        self.conn = connect(self.path)
        self.max_rows = max_rows
        self.pending: dict[str, list[tuple]] = {}
        self.queued = 0
        self.written = 0
        self.write_errors = 0
        self.last_error: str | None = None
        self.failing = False
        self.lost = 0
        self.after_close = 0
        self.closed = False

    def recorded_estimates(self) -> dict[int, set[int]]:
        """The events of each agent's estimates already in the file (a restarted recorder
        goes on from there)."""
        out: dict[int, set[int]] = {}
        for j, agent in self.conn.execute("SELECT j, agent FROM estimates"):
            out.setdefault(int(agent), set()).add(int(j))
        return out

    def add(self, table: str, row: tuple) -> bool:
        """Queue ``row``; False if it was refused (closed, or ``max_rows`` already held)."""
        if self.closed:
            self.after_close += 1
            return False
        if self.queued >= self.max_rows:
            self.lost += 1
            return False
        self.pending.setdefault(table, []).append(row)
        self.queued += 1
        return True

    def __len__(self) -> int:
        return self.queued

    @property
    def degraded(self) -> bool:
        """Rows are waiting that the last write could not write."""
        return self.failing and self.queued > 0

    def flush(self) -> int:
        """Write the queued rows in one transaction and return how many.

        On ``sqlite3.Error`` or ``OSError`` the transaction is rolled back, the rows stay
        queued, ``write_errors`` and ``last_error`` say so, and the error is raised.
        """
        if self.closed or not self.pending:
            return 0
        batch, count = self.pending, self.queued
        self.pending, self.queued = {}, 0
        try:
            with self.conn:
                for table, rows in batch.items():
                    self.conn.executemany(INSERTS[table], rows)
        except (sqlite3.Error, OSError) as exc:
            for table, rows in self.pending.items():
                batch.setdefault(table, []).extend(rows)
            self.pending, self.queued = batch, count + self.queued
            self.failing = True
            self.write_errors += 1
            self.last_error = describe(exc)
            raise
        self.failing = False
        self.written += count
        return count

    def close(self) -> None:
        """Write what is queued, then close; raises like ``flush``, and is closed either way."""
        if self.closed:
            return
        try:
            self.flush()
        finally:
            self.closed = True
            with contextlib.suppress(sqlite3.Error):
                self.conn.close()


def vector(x: np.ndarray) -> bytes:
    return np.ascontiguousarray(x, dtype="<f8").tobytes()


TABLES = ("meta", "truth", "estimates", "graph", "membership", "faults")


def unreadable(exc: sqlite3.Error) -> str:
    """Why SQLite cannot read a file, in words: ``file is not a database``."""
    text = str(exc)
    if "malformed" in text:
        text += ": truncated or corrupt"
    return text


class Recording:
    """A recording read back (also while it is still being written).

    Raises ``FileNotFoundError`` if there is none, and ``RecordingError`` (one line: the path
    and why) if the file is not a database, is truncated or corrupt, or lacks the tables,
    rows or vectors a recorder writes.
    """

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        if path.is_dir():
            path = path / FILENAME
        if not path.exists():
            raise FileNotFoundError(path)
        self.path = path
        try:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10.0)
        except sqlite3.Error as exc:
            raise RecordingError(path, unreadable(exc)) from None
        try:
            self._read(conn)
        except sqlite3.Error as exc:
            raise RecordingError(path, unreadable(exc)) from None
        except (ValueError, TypeError) as exc:
            raise RecordingError(path, f"a row cannot be decoded: {exc}") from None
        finally:
            conn.close()

    def _read(self, conn: sqlite3.Connection) -> None:
        tables = {name for (name,) in conn.execute("SELECT name FROM sqlite_master")}
        missing = [t for t in TABLES if t not in tables]
        if missing:
            plural = "s" if len(missing) > 1 else ""
            raise RecordingError(
                self.path, f"no table{plural} {', '.join(missing)}: not a hobs recording"
            )
        self.meta = dict(conn.execute("SELECT key, value FROM meta"))
        if not self.meta:
            raise RecordingError(self.path, "no meta rows: the recorder never wrote a batch")
        truth = conn.execute("SELECT k, t, x FROM truth ORDER BY k").fetchall()
        self.truth_k = np.array([r[0] for r in truth], dtype=int)
        self.truth_t = np.array([r[1] for r in truth], dtype=float)
        self.truth_x = np.array([np.frombuffer(r[2], "<f8") for r in truth])
        rows = conn.execute("SELECT j, agent, t, x, wall FROM estimates ORDER BY j, agent")
        self.estimates = []
        self.estimate_wall: list[float | None] = []
        """When each of ``estimates`` was recorded (Unix seconds; None: a simulator's)."""
        for j, agent, t, x, wall in rows:
            self.estimates.append((j, agent, t, x))
            self.estimate_wall.append(wall)
        width = {len(r[2]) for r in truth} | {len(r[3]) for r in self.estimates}
        if len(width) > 1 or any(w % 8 for w in width):
            lengths = ", ".join(str(w) for w in sorted(width))
            raise RecordingError(self.path, f"vectors of {lengths} bytes: not all n float64")
        self.n = next(iter(width), 0) // 8
        """The state's dimension (0: no vector recorded)."""
        for j, agent, _, x in self.estimates:
            if not np.isfinite(np.frombuffer(x, "<f8")).all():  # never sent, never recorded
                raise RecordingError(
                    self.path, f"agent {agent}'s estimate of event {j} is not finite"
                )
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
