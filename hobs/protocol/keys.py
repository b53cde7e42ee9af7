"""The swarm's Zenoh key space: every key hobs publishes, subscribes or queries is built here.

Every key lies below ``hobs/<swarm>/``, one subtree per writer (``plant/``, ``agent/<i>/``,
``topology/``, ``control/``), plus ``alive/<role>/<id>`` (liveliness tokens) and
``status/<role>/<id>`` (status queryables). Who writes and who reads each key is the table
of ``hobs.protocol.access``, from which the access policy is made; the README shows both.

Roles are ``plant``, ``agent``, ``topology``, ``recorder``, ``launcher`` and ``cli``; ids are
agent labels (1..m) for agents and 0 for the others (a command's pid for ``cli``).
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

ROOT = "hobs"
ROLES = ("plant", "agent", "topology", "recorder", "launcher", "router", "cli")
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_swarm(name: str) -> str:
    """A swarm name is one key chunk: letters, digits, ``-`` and ``_``."""
    if not _NAME.match(name):
        raise ValueError(f"swarm name {name!r} must be 1 to 64 letters, digits, '-' or '_'")
    return name


@dataclass(frozen=True)
class Keys:
    """The keys of one swarm."""

    swarm: str

    def __post_init__(self) -> None:
        check_swarm(self.swarm)

    @functools.cached_property
    def prefix(self) -> str:
        return f"{ROOT}/{self.swarm}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def y(self, agent: int) -> str:
        return f"{self.prefix}/plant/y/{agent}"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/plant/truth"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/plant/clock"

    def z(self, agent: int, event: int, iteration: int) -> str:
        return f"{self.prefix}/agent/{agent}/z/{event}/{iteration}"

    def z_of(self, agent: int) -> str:
        """Every z of one agent: what a neighbour subscribes to."""
        return f"{self.prefix}/agent/{agent}/z/*/*"

    def joined(self, agent: int) -> str:
        """Where agent ``agent`` says, joining, from which event it sends its z."""
        return f"{self.prefix}/agent/{agent}/joined"

    @property
    def joins(self) -> str:
        return f"{self.prefix}/agent/*/joined"

    def estimate(self, agent: int) -> str:
        return f"{self.prefix}/agent/{agent}/estimate"

    @property
    def estimates(self) -> str:
        return f"{self.prefix}/agent/*/estimate"

    @property
    def graph(self) -> str:
        return f"{self.prefix}/topology/graph"

    @property
    def command(self) -> str:
        return f"{self.prefix}/topology/command"

    def alive(self, role: str, ident: int = 0) -> str:
        return f"{self.prefix}/alive/{role}/{ident}"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/*/*"

    def status(self, role: str, ident: int = 0) -> str:
        return f"{self.prefix}/status/{role}/{ident}"

    @property
    def all_status(self) -> str:
        return f"{self.prefix}/status/*/*"

    @property
    def fault(self) -> str:
        return f"{self.prefix}/fault"

    @property
    def network(self) -> str:
        return f"{self.prefix}/control/network"

    @property
    def launcher(self) -> str:
        return f"{self.prefix}/control/launcher"

    @property
    def hold(self) -> str:
        return f"{self.prefix}/control/plant"

    def pattern(self, key: str) -> str:
        """The documented key ``key`` is an instance of: a ``z`` key without its event and
        iteration (``hobs/<swarm>/agent/2/z/*/*``), every other key as it is."""
        chunks = self.parse(key)
        if chunks and len(chunks) == 5 and chunks[0] == "agent" and chunks[2] == "z":
            return f"{self.prefix}/agent/{chunks[1]}/z/*/*"
        return key

    def parse(self, key: str) -> tuple[str, ...] | None:
        """The chunks of ``key`` after ``hobs/<swarm>/``, or None if it is not this swarm's."""
        head = self.prefix + "/"
        if not key.startswith(head):
            return None
        return tuple(key[len(head) :].split("/"))


def member(key_chunks: tuple[str, ...]) -> tuple[str, int] | None:
    """``(role, id)`` of an ``alive/<role>/<id>`` or ``status/<role>/<id>`` key, if well formed."""
    ident = key_chunks[2] if len(key_chunks) == 3 else ""
    if (
        len(key_chunks) != 3
        or key_chunks[1] not in ROLES
        or not (ident.isascii() and ident.isdigit())
    ):
        return None
    return key_chunks[1], int(key_chunks[2])
