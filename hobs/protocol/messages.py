"""The swarm's messages: one small class per kind, and ``Wire`` to pack and check them.

``Wire`` knows the swarm's dimensions (``n``, ``m``, each ``s_i``, ``q``), so a decoded
message has the right shapes and finite numbers, and its sender, event and iteration
agree with the key it came on. Everything else raises ``codec.Rejected``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hobs.protocol import codec
from hobs.protocol.codec import Rejected
from hobs.protocol.keys import Keys

MAX_BLOCK = 100_000
"""Most samples one ``y`` message may carry."""


@dataclass(frozen=True)
class Samples:
    """``y_i`` at samples ``k0, k0 + 1, ...`` (rows of ``y``)."""

    agent: int
    k0: int
    y: np.ndarray


@dataclass(frozen=True)
class Truth:
    k: int
    t: float
    x: np.ndarray


@dataclass(frozen=True)
class Clock:
    """The plant's progress: sample ``k`` is out. ``wall0`` is the wall time of t = 0 (realtime)."""

    k: int
    t: float
    mode: str
    speed: float
    wall0: float
    end: bool = False
    members: list[int] = field(default_factory=list)
    """The agents alive when the stream started: they take part from event 1."""


@dataclass(frozen=True)
class Z:
    agent: int
    j: int
    k: int
    t: float
    z: np.ndarray


@dataclass(frozen=True)
class Estimate:
    agent: int
    j: int
    t: float
    x: np.ndarray


@dataclass(frozen=True)
class GraphVersion:
    """``neighbors[i-1]`` is ``N_i`` from ``at`` on; ``absent`` agents are out of the graph.

    An absent agent appears in no other agent's list, and its own list is just itself.
    """

    version: int
    at: float
    neighbors: list[list[int]]
    absent: list[int]
    reason: str


@dataclass(frozen=True)
class GraphUpdate:
    """New versions (ordered by ``at``) and the horizon: no version with ``at <= horizon`` is to come."""

    versions: list[GraphVersion] = field(default_factory=list)
    horizon: float = 0.0


@dataclass(frozen=True)
class Command:
    """A runtime change for the topology controller: ``set``, ``remove`` or ``add``."""

    op: str
    agent: int
    neighbors: list[int] | None
    at: float | None
    force: bool


def encode_command(swarm: str, cmd: Command) -> bytes:
    """A command as the CLI sends it (no design needed to encode one)."""
    return codec.encode(
        "command",
        swarm,
        "cli/0",
        0.0,
        op=cmd.op,
        agent=cmd.agent,
        neighbors=cmd.neighbors,
        at=cmd.at,
        force=cmd.force,
    )


class Wire:
    """Encoder and checking decoder for one swarm."""

    def __init__(self, swarm: str, n: int, outputs: list[int], q: int, events: int) -> None:
        self.keys = Keys(swarm)
        self.swarm = swarm
        self.n = n
        self.m = len(outputs)
        self.outputs = outputs
        self.q = q
        self.events = events

    # -- plant ---------------------------------------------------------------------------
    def samples(self, agent: int, k0: int, t: float, y: np.ndarray) -> bytes:
        return codec.encode("y", self.swarm, "plant/0", t, k0=k0, y=y)

    def read_samples(self, agent: int, payload: bytes) -> Samples:
        body = codec.decode(payload, "y", self.swarm, "plant/0")
        k0 = codec.integer(body, "k0")
        y = codec.unpack_array(body, "y", (None, self.outputs[agent - 1]))
        if not 1 <= y.shape[0] <= MAX_BLOCK:
            raise Rejected("shape", f"{y.shape[0]} samples in one message")
        return Samples(agent, k0, y)

    def truth(self, k: int, t: float, x: np.ndarray) -> bytes:
        return codec.encode("truth", self.swarm, "plant/0", t, k=k, x=x)

    def read_truth(self, payload: bytes) -> Truth:
        body = codec.decode(payload, "truth", self.swarm, "plant/0")
        return Truth(codec.integer(body, "k"), body["t"], codec.unpack_array(body, "x", (self.n,)))

    def clock(self, c: Clock) -> bytes:
        return codec.encode(
            "clock",
            self.swarm,
            "plant/0",
            c.t,
            k=c.k,
            mode=c.mode,
            speed=c.speed,
            wall0=c.wall0,
            end=c.end,
            members=c.members,
        )

    def read_clock(self, payload: bytes) -> Clock:
        body = codec.decode(payload, "clock", self.swarm, "plant/0")
        mode = body.get("mode")
        if mode not in ("lockstep", "realtime") or not isinstance(body.get("end"), bool):
            raise Rejected("malformed", "clock mode or end")
        members = codec.neighbor_table([body.get("members")] * self.m, self.m)[0]
        return Clock(
            codec.integer(body, "k"),
            body["t"],
            mode,
            codec.real(body, "speed"),
            codec.real(body, "wall0"),
            body["end"],
            members,
        )

    # -- agents --------------------------------------------------------------------------
    def z(self, agent: int, j: int, k: int, t: float, z: np.ndarray) -> bytes:
        return codec.encode("z", self.swarm, f"agent/{agent}", t, j=j, k=k, z=z)

    def read_z(self, chunks: tuple[str, ...], payload: bytes) -> Z:
        """A ``z`` from key chunks ``agent/<i>/z/<j>/<k>``."""
        if len(chunks) != 5 or not all(c.isdigit() for c in (chunks[1], chunks[3], chunks[4])):
            raise Rejected("sender", "/".join(chunks))
        agent, j, k = int(chunks[1]), int(chunks[3]), int(chunks[4])
        if not 1 <= agent <= self.m:
            raise Rejected("sender", f"agent {agent}")
        body = codec.decode(payload, "z", self.swarm, f"agent/{agent}")
        if codec.integer(body, "j") != j or codec.integer(body, "k") != k:
            raise Rejected(
                "sender", f"event/iteration {body.get('j')}/{body.get('k')} on key {j}/{k}"
            )
        if not 0 <= k < self.q:
            raise Rejected("future", f"iteration {k} (q = {self.q})")
        if not 1 <= j <= self.events:
            raise Rejected("future", f"event {j} (the run has {self.events})")
        return Z(agent, j, k, body["t"], codec.unpack_array(body, "z", (self.n,)))

    def estimate(self, agent: int, j: int, t: float, x: np.ndarray) -> bytes:
        return codec.encode("estimate", self.swarm, f"agent/{agent}", t, j=j, x=x)

    def read_estimate(self, agent: int, payload: bytes) -> Estimate:
        body = codec.decode(payload, "estimate", self.swarm, f"agent/{agent}")
        j = codec.integer(body, "j", 1, self.events)
        return Estimate(agent, j, body["t"], codec.unpack_array(body, "x", (self.n,)))

    # -- topology ------------------------------------------------------------------------
    def graph(self, update: GraphUpdate) -> bytes:
        versions = [
            {
                "version": v.version,
                "at": v.at,
                "neighbors": v.neighbors,
                "absent": v.absent,
                "reason": v.reason,
            }
            for v in update.versions
        ]
        return codec.encode(
            "graph",
            self.swarm,
            "topology/0",
            update.horizon,
            versions=versions,
            horizon=update.horizon,
        )

    def read_graph(self, payload: bytes) -> GraphUpdate:
        body = codec.decode(payload, "graph", self.swarm, "topology/0")
        raw = body.get("versions")
        if not isinstance(raw, list):
            raise Rejected("malformed", "versions")
        versions = []
        for item in raw:
            if not isinstance(item, dict) or not isinstance(item.get("reason"), str):
                raise Rejected("malformed", "graph version")
            versions.append(
                GraphVersion(
                    codec.integer(item, "version"),
                    codec.real(item, "at"),
                    codec.neighbor_table(item.get("neighbors"), self.m),
                    codec.neighbor_table([item.get("absent")] * self.m, self.m)[0],
                    item["reason"],
                )
            )
        return GraphUpdate(versions, codec.real(body, "horizon"))

    def read_command(self, payload: bytes) -> Command:
        body = codec.decode(payload, "command", self.swarm)
        op = body.get("op")
        if op not in ("set", "remove", "add"):
            raise Rejected("malformed", f"operation {op!r}")
        agent = codec.integer(body, "agent", 1, self.m)
        neighbors = body.get("neighbors")
        if neighbors is not None:
            codec.neighbor_table([neighbors] * self.m, self.m)
        at = None if body.get("at") is None else codec.real(body, "at")
        return Command(op, agent, neighbors, at, bool(body.get("force", False)))
