"""The topology controller's journal: what it published and accepted, for its successor.

A controller killed and started again (``hobs swarm restart topology``, a scripted
``restart``, or ``hobs topology CONFIG`` by hand into a running swarm) must go on from the
graph the swarm runs on, not from the config's: the agents hold versions it published
(numbered from 1; an agent ignores a number it already has), consider the graph final up to
its horizon, and commands it answered ``ok`` may not have taken effect yet. So before it
publishes a version or a horizon, and before it answers a command ``ok``, the controller
appends what it is about to say to ``RUN/topology.journal``, one ``Entry`` (JSON) a line; its
successor replays the file (``read``) and goes on from there.

A line is appended with one ``write`` and no ``fsync``: the failure this guards against is
the controller's death, not the machine's, and the kernel keeps what was written. A last line
cut short by a kill is ignored; any other line that does not read is a ``JournalError``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from hobs.errors import HobsError
from hobs.protocol import schema
from hobs.protocol.codec import Rejected
from hobs.protocol.messages import GraphVersion

FILENAME = "topology.journal"


@dataclass(frozen=True)
class JournaledChange:
    """A change the controller accepted (``hobs.topology.controller.Change``), with the words
    its status keeps for it."""

    at: float
    seq: int
    op: str
    agent: int
    neighbors: list[int] | None
    text: str


@dataclass(frozen=True)
class Entry:
    """One line of the journal: exactly one of its fields is set."""

    version: GraphVersion | None = None
    """A version about to be published."""
    horizon: float | None = None
    """The horizon about to be published."""
    change: JournaledChange | None = None
    """A change about to be answered ``ok``."""
    removed: list[int] | None = None
    """The agents the controller took out of the graph because they died (they are put back
    when they come again)."""
    alive: list[int] | None = None
    """The agents whose liveliness token was alive, at a change of it."""


class JournalError(HobsError):
    """A journal that cannot be read back: the line and why."""


class Journal:
    """Appends ``Entry`` lines to ``path``; raises ``OSError`` when the disk refuses."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    def append(self, *entries: Entry) -> None:
        if not entries:
            return
        if self._fd is None:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        text = "".join(json.dumps(schema.pack(e), separators=(",", ":")) + "\n" for e in entries)
        data = text.encode()
        written = os.write(self._fd, data)
        if written != len(data):
            raise OSError(28, "No space left on device")

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read(path: Path) -> list[Entry]:
    """Every entry of the journal at ``path`` (none if there is no file); raises
    ``JournalError`` naming the line that does not read."""
    try:
        lines = path.read_bytes().split(b"\n")
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise JournalError(f"{path}: cannot read it: {exc.strerror}") from None
    entries = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            entries.append(schema.unpack(Entry, json.loads(line)))
        except (ValueError, Rejected) as exc:
            if number == len(lines):  # no newline: being written when its writer was killed
                break
            raise JournalError(f"{path}, line {number}: {exc}") from None
    return entries
