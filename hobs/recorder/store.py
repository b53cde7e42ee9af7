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

Every row ends with ``crc``, its checksum (``checksum``: CRC-32 of the table's name and the
row's values, canonically encoded), which ``Recording`` verifies: SQLite keeps none of
its own, and a flipped bit in an estimate is read as a number like any other. A recording
without the column (written by an older hobs) is read, as ``unverified``.

Each batch is one transaction, and with WAL a killed writer loses at most the batch in
flight: what was committed stays readable. A restarted recorder appends. A batch the disk
refuses stays queued for the next write; a file that cannot be read back is a
``RecordingError`` naming the path and the reason.
"""

from __future__ import annotations

import contextlib
import json
import math
import sqlite3
import struct
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hobs.errors import RecordingError

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT, crc INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS truth (
    k INTEGER PRIMARY KEY, t REAL NOT NULL, x BLOB NOT NULL, crc INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS estimates (
    j INTEGER NOT NULL, agent INTEGER NOT NULL, t REAL NOT NULL, x BLOB NOT NULL, wall REAL,
    crc INTEGER NOT NULL, PRIMARY KEY (j, agent));
CREATE TABLE IF NOT EXISTS graph (
    version INTEGER PRIMARY KEY, at REAL NOT NULL, neighbors TEXT NOT NULL, absent TEXT,
    reason TEXT, crc INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS membership (
    wall REAL NOT NULL, t REAL, role TEXT NOT NULL, id INTEGER NOT NULL, alive INTEGER NOT NULL,
    crc INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS faults (
    wall REAL NOT NULL, t REAL, kind TEXT NOT NULL, detail TEXT, crc INTEGER NOT NULL);
"""

COLUMNS: dict[str, tuple[tuple[str, str], ...]] = {
    "meta": (("key", "text"), ("value", "text")),
    "truth": (("k", "int"), ("t", "real"), ("x", "blob")),
    "estimates": (("j", "int"), ("agent", "int"), ("t", "real"), ("x", "blob"), ("wall", "real")),
    "graph": (
        ("version", "int"),
        ("at", "real"),
        ("neighbors", "text"),
        ("absent", "text"),
        ("reason", "text"),
    ),
    "membership": (
        ("wall", "real"),
        ("t", "real"),
        ("role", "text"),
        ("id", "int"),
        ("alive", "int"),
    ),
    "faults": (("wall", "real"), ("t", "real"), ("kind", "text"), ("detail", "text")),
}
"""Each table's columns before ``crc``, and the kind of value each holds."""

KEYS = {"meta": ("key",), "truth": ("k",), "estimates": ("j", "agent"), "graph": ("version",)}
"""The columns that name a row of each table in an error (the others: its rowid)."""

VERB = {"membership": "", "faults": "", "graph": "OR IGNORE "}
"""How a row whose key is already there is taken: a version of the graph stays as first
recorded (a restarted controller announces it again); the other keyed rows are replaced."""

INSERTS = {
    table: f"INSERT {VERB.get(table, 'OR REPLACE ')}INTO {table} "
    f"VALUES ({', '.join('?' * (len(columns) + 1))})"
    for table, columns in COLUMNS.items()
}

FILENAME = "recording.db"


NULL_LENGTH = 0xFFFF_FFFF
"""The length a NULL text or blob is encoded with (no value has it)."""


def _codec_source(kinds: tuple[str, ...]) -> str:
    """The source of one table's ``checksum(row)`` and ``sealed(row)`` (see ``checksum``),
    written out for its columns: as generic loops they cost four times as much, about what
    SQLite takes to insert the row."""
    names = [f"v{i}" for i in range(len(kinds))]
    unpack = f"    {', '.join(names)}, = row"
    numbers = [
        f"NAN if {n} is None else {n}" if k == "real" else n
        for n, k in zip(names, kinds, strict=True)
        if k in ("int", "real")
    ]
    lines = [
        "def checksum(row):",
        unpack,
        "    try:",
        f"        crc = crc32(PACK({', '.join(numbers)}), SEED)",
        "    except struct.error as exc:",
        "        raise ValueError(str(exc)) from None",
    ]
    for n, k in zip(names, kinds, strict=True):
        if k not in ("text", "blob"):
            continue
        kind = "str" if k == "text" else "bytes"
        data = f"{n}.encode()" if k == "text" else n
        lines += [
            f"    if {n} is None:",
            "        crc = crc32(NULL, crc)",
            f"    elif isinstance({n}, {kind}):",
            f"        d = {data}",
            "        crc = crc32(d, crc32(LENGTH(len(d)), crc))",
            "    else:",
            f"        raise ValueError(type({n}).__name__ + ' where {k} belongs')",
        ]
    lines += ["    return crc", "", "def sealed(row):", unpack]
    for n, k in zip(names, kinds, strict=True):
        if k == "real":
            lines += [
                f"    if {n} is not None:",
                f"        {n} = float({n})",
                f"        {n} = None if {n} != {n} else {n} + 0.0",  # NaN; -0.0 + 0.0 is 0.0
            ]
    lines.append(f"    return ({', '.join(names)}, checksum(({', '.join(names)},)))")
    return "\n".join(lines) + "\n"


class RowCodec:
    """How the rows of one table are made canonical and checksummed (see ``checksum``):
    ``checksum(row)`` of a row as SQLite gives it back (``ValueError`` for a value of
    another kind than its column's), and ``sealed(row)``, the row as it is written, its
    values as they will be read back (a ``real`` column returns a float, an int put there
    too, NULL for NaN and 0.0 for -0.0), then its checksum."""

    def __init__(self, table: str, kinds: tuple[str, ...]) -> None:
        self.source = _codec_source(kinds)
        numbers = "".join({"int": "q", "real": "d"}.get(k, "") for k in kinds)
        scope: dict[str, Any] = {
            "crc32": zlib.crc32,
            "struct": struct,
            "PACK": struct.Struct("<" + numbers).pack,
            "LENGTH": struct.Struct("<I").pack,
            "NULL": struct.Struct("<I").pack(NULL_LENGTH),
            "NAN": math.nan,
            "SEED": zlib.crc32(table.encode() + b"\0"),
        }
        exec(compile(self.source, f"<checksum of {table}>", "exec"), scope)
        self.checksum: Callable[[tuple], int] = scope["checksum"]
        self.sealed: Callable[[tuple], tuple] = scope["sealed"]


CODECS = {t: RowCodec(t, tuple(k for _, k in columns)) for t, columns in COLUMNS.items()}


def checksum(table: str, row: tuple) -> int:
    """The ``crc`` of ``row`` (its values as SQLite gives them back) in ``table``: CRC-32
    of the table's name and a zero byte, then the row's numbers (integers as 8 bytes, reals
    as IEEE 754 doubles, little-endian, in column order; a NULL real as NaN, which no
    stored real is), then each text (UTF-8) and blob, in column order, after its length in
    4 bytes (``NULL_LENGTH`` for NULL). CRC-32 because it is cheap (``zlib.crc32``, in C,
    over some 70 bytes a row) and sure to catch any flipped bit, and any burst of up to 32;
    it is no seal against forgery: whoever edits a row can compute its checksum."""
    return CODECS[table].checksum(row)


def sealed(table: str, row: tuple) -> tuple:
    """``row`` as it is written: its values as they will be read back, then its checksum."""
    return CODECS[table].sealed(row)


def connect(path: str | Path) -> sqlite3.Connection:
    """Open (or create) a recording for writing, in WAL mode, with its tables. Raises
    ``sqlite3.DatabaseError`` for a recording an older hobs wrote, without checksums:
    rows appended to it could not be told from its unverified ones."""
    conn = sqlite3.connect(str(path), timeout=10.0)
    try:
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.executescript(SCHEMA)
        if unverified_tables(conn):
            raise sqlite3.DatabaseError(
                "written by an older hobs, without checksums: hobs appends only to a recording "
                "with them"
            )
    except BaseException:
        conn.close()
        raise
    return conn


def unverified_tables(conn: sqlite3.Connection) -> list[str]:
    """The tables of the recording on ``conn`` without a ``crc`` column."""
    return [
        table
        for table in COLUMNS
        if "crc" not in {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}
    ]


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

    def recorded_graph(self) -> dict[int, tuple]:
        """The graph versions already in the file, ``version -> row`` (a restarted recorder
        records each once)."""
        columns = ", ".join(name for name, _ in COLUMNS["graph"])
        rows = self.conn.execute(f"SELECT {columns} FROM graph")
        return {int(row[0]): tuple(row) for row in rows}

    def recorded_faults(self) -> set[tuple]:
        """The faults already in the file, as ``(wall, kind, detail)`` (a restarted recorder
        that asks the launcher for every fault records each once)."""
        return {tuple(row) for row in self.conn.execute("SELECT wall, kind, detail FROM faults")}

    def latest_wall(self) -> float | None:
        """The latest wall time of a row in the file (None: none)."""
        walls = [
            self.conn.execute(f"SELECT max(wall) FROM {table}").fetchone()[0]
            for table in ("estimates", "membership", "faults")
        ]
        return max((w for w in walls if w is not None), default=None)

    def recorded_until(self) -> float:
        """The latest simulated time in the file (0 for a new one): where a restarted
        recorder's clock stands until it hears the swarm's."""
        latest = 0.0
        for table in ("truth", "estimates", "membership", "faults"):
            (t,) = self.conn.execute(f"SELECT max(t) FROM {table}").fetchone()
            latest = max(latest, float(t)) if t is not None else latest
        return latest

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
                    self.conn.executemany(INSERTS[table], map(CODECS[table].sealed, rows))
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


def mismatch(table: str, rowid: int, values: dict[str, Any]) -> str:
    """Why a row is refused: ``estimates row j = 6, agent = 2 does not match its checksum
    ...``; a row of a table without a key is named by its rowid."""
    keys = KEYS.get(table)
    which = ", ".join(f"{k} = {values[k]!r}" for k in keys) if keys else f"{rowid} (by rowid)"
    return (
        f"{table} row {which} does not match its checksum: it was changed after it was "
        "written, by a flipped bit or an edit"
    )


def unreadable(exc: sqlite3.Error) -> str:
    """Why SQLite cannot read a file, in words: ``file is not a database``."""
    text = str(exc)
    if "malformed" in text:
        text += ": truncated or corrupt"
    return text


class Recording:
    """A recording read back (also while it is still being written), every row checked
    against its checksum.

    Raises ``FileNotFoundError`` if there is none, and ``RecordingError`` (one line: the path
    and why) if the file is not a database, is truncated or corrupt, lacks the tables,
    rows or vectors a recorder writes, or holds a row that does not match its checksum
    (naming the table and the row). ``unverified`` lists the tables without checksums (a
    recording of an older hobs: read as it is).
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

    def _rows(self, conn: sqlite3.Connection, table: str, order: str) -> list[tuple]:
        """The rows of ``table`` (its ``COLUMNS``) in ``order``, each checked against its
        checksum unless the table has none."""
        names = [name for name, _ in COLUMNS[table]]
        if table in self.unverified:
            return conn.execute(
                f"SELECT {', '.join(names)} FROM {table} ORDER BY {order}"
            ).fetchall()
        found = conn.execute(
            f"SELECT rowid, {', '.join(names)}, crc FROM {table} ORDER BY {order}"
        ).fetchall()
        check = CODECS[table].checksum
        for rowid, *values, crc in found:
            try:
                same = crc == check(tuple(values))
            except ValueError:  # a value of another kind than the column's
                same = False
            if not same:
                raise RecordingError(
                    self.path, mismatch(table, rowid, dict(zip(names, values, strict=True)))
                )
        return [tuple(r[1:-1]) for r in found]

    def _read(self, conn: sqlite3.Connection) -> None:
        tables = {name for (name,) in conn.execute("SELECT name FROM sqlite_master")}
        missing = [t for t in TABLES if t not in tables]
        if missing:
            plural = "s" if len(missing) > 1 else ""
            raise RecordingError(
                self.path, f"no table{plural} {', '.join(missing)}: not a hobs recording"
            )
        self.unverified = unverified_tables(conn)
        """Tables without checksums (written by an older hobs), whose rows are not checked."""
        rows = {
            table: self._rows(conn, table, order)
            for table, order in (
                ("meta", "rowid"),
                ("truth", "k"),
                ("estimates", "j, agent"),
                ("graph", "version"),
                ("membership", "wall"),
                ("faults", "wall"),
            )
        }
        self.meta = dict(rows["meta"])
        if not self.meta:
            raise RecordingError(self.path, "no meta rows: the recorder never wrote a batch")
        truth = rows["truth"]
        self.truth_k = np.array([r[0] for r in truth], dtype=int)
        self.truth_t = np.array([r[1] for r in truth], dtype=float)
        self.truth_x = np.array([np.frombuffer(r[2], "<f8") for r in truth])
        self.estimates = []
        self.estimate_wall: list[float | None] = []
        """When each of ``estimates`` was recorded (Unix seconds; None: a simulator's)."""
        for j, agent, t, x, wall in rows["estimates"]:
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
            for v, at, nb, ab, reason in rows["graph"]
        ]
        self.membership = rows["membership"]
        self.faults = rows["faults"]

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
