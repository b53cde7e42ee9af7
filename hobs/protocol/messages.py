"""The swarm's messages: one small class per kind, and ``Wire`` to pack and check them.

``Wire`` knows the swarm's dimensions (``n``, ``m``, each ``s_i``, ``q``), so a decoded
message has the right shapes and finite numbers, and its sender, event and iteration
agree with the key it came on. Everything else raises ``codec.Rejected``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgpack
import numpy as np

from hobs.protocol import codec, schema
from hobs.protocol.codec import Rejected
from hobs.protocol.control import STATUS_OF_ROLE, Joined, ProcessStatus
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


class Z(NamedTuple):
    """``z_agent(k)`` of event ``j``, sent for iteration time ``t``. A named tuple, not a
    frozen dataclass like the others: one is built for every z received, and a frozen
    dataclass takes four times as long to build (1.3 us against 0.3)."""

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


class ControlWire:
    """Encoder and checking decoder of one swarm's control plane (a tool that knows no
    design uses it: then the kinds' checks against the swarm's size are left out)."""

    def __init__(self, swarm: str, m: int | None = None) -> None:
        self.keys = Keys(swarm)
        self.swarm = swarm
        self.m = m

    # -- the control plane ---------------------------------------------------------------
    def control(self, msg: Any, sender: str, seq: int | None = None, t: float = 0.0) -> bytes:
        """A control-plane message (``hobs.protocol.control``) from ``sender``: its fields
        in the envelope's ``body`` map; a ``CONTROL`` kind needs its sender's next sequence
        number ``seq``."""
        fields: dict[str, Any] = {"body": schema.pack(msg)}
        if getattr(msg, "CONTROL", False):
            if seq is None:
                raise ValueError(f"a {msg.KIND} message needs a sequence number")
            fields["seq"] = seq
        return codec.encode(msg.KIND, self.swarm, sender, t, **fields)

    def read_control(
        self, kinds: type | tuple[type, ...], payload: bytes, sender: str | None = None
    ) -> Envelope:
        """One of ``kinds`` from a sender its kind allows (``sender`` exactly, when the key
        names one), checked field by field and against the swarm's size."""
        kinds = kinds if isinstance(kinds, tuple) else (kinds,)
        body = codec.decode(payload, None, self.swarm, sender)
        kind = body.get("kind")
        cls = next((k for k in kinds if k.KIND == kind), None)
        if cls is None:
            raise Rejected("kind", f"{kind!r} where {', '.join(k.KIND for k in kinds)} is expected")
        source = body.get("from")
        if not isinstance(source, str) or not allowed(cls, source):
            raise Rejected("sender", f"{cls.KIND} from {source!r}")
        seq = None
        if getattr(cls, "CONTROL", False):
            seq = codec.integer(body, "seq")
        msg = schema.unpack(cls, body.get("body"), cls.KIND)
        if self.m is not None and hasattr(msg, "check"):
            msg.check(self.m)
        if hasattr(msg, "check_sender"):
            msg.check_sender(source)
        return Envelope(msg, source, seq, body["t"])

    def encode(self, msg: Any, sender: str, next_seq: Callable[[], int], t: float = 0.0) -> bytes:
        """Any message of this wire's plane from ``sender`` (``next_seq``: its numbering)."""
        if not hasattr(msg, "KIND"):
            raise TypeError(f"{type(msg).__name__} is not a control-plane message")
        return self.control(msg, sender, next_seq() if getattr(msg, "CONTROL", False) else None, t)

    def reader(self, kinds: type | tuple[type, ...]) -> Callable[[str, bytes], Any] | None:
        """A quicker decoder of ``kinds`` messages than ``decode`` (None: there is none)."""
        return None

    def decode(self, kinds: type | tuple[type, ...], key: str, payload: bytes) -> Envelope:
        """The message on ``key``: one of ``kinds``, checked; raises ``Rejected``."""
        if kinds in STATUS_CLASSES:
            status = self.read_status(key, payload)
            return Envelope(status, f"{status.role}/{status.id}", None, 0.0)
        if kinds is GraphUpdate:
            return Envelope(self.read_graph(payload), "topology/0", None, 0.0)
        return self.read_control(kinds, payload)

    def read_graph(self, payload: bytes) -> GraphUpdate:
        """Graph versions and the horizon (sized by the swarm, or by the table itself)."""
        body = codec.decode(payload, "graph", self.swarm, "topology/0", 64 * codec.MAX_BYTES)
        raw = body.get("versions")
        if not isinstance(raw, list):
            raise Rejected("malformed", "versions")
        m = self.m
        if m is None:  # a tool without the design: the table's own size
            first = raw[0].get("neighbors") if raw and isinstance(raw[0], dict) else None
            m = len(first) if isinstance(first, list) and first else 0
        versions = []
        for item in raw:
            if not isinstance(item, dict) or not isinstance(item.get("reason"), str):
                raise Rejected("malformed", "graph version")
            versions.append(
                GraphVersion(
                    codec.integer(item, "version"),
                    codec.real(item, "at"),
                    codec.neighbor_table(item.get("neighbors"), m),
                    codec.neighbor_table([item.get("absent")] * m, m)[0],
                    item["reason"],
                )
            )
        return GraphUpdate(versions, codec.real(body, "horizon"))

    def read_status(self, key: str, payload: bytes) -> ProcessStatus:
        """A status reply on ``status/<role>/<id>``, in its role's schema, from that member."""
        chunks = self.keys.parse(key) or ()
        if len(chunks) != 3 or chunks[0] != "status" or chunks[1] not in STATUS_OF_ROLE:
            raise Rejected("sender", key)
        return self.read_control(
            STATUS_OF_ROLE[chunks[1]], payload, f"{chunks[1]}/{chunks[2]}"
        ).message


class Wire(ControlWire):
    """Encoder and checking decoder for one swarm, data plane and control plane."""

    def __init__(self, swarm: str, n: int, outputs: list[int], q: int, events: int) -> None:
        super().__init__(swarm, len(outputs))
        self.n = n
        self.outputs = outputs
        self.q = q
        self.events = events
        self._z_from = [f"agent/{i}" for i in range(len(outputs) + 1)]
        self._z_shape = [n]
        self._small = 1024 + 16 * n
        """The most bytes a z, an estimate or a true state may have (about 150 for n = 4)."""

    @classmethod
    def of(cls, swarm: str, design: Any) -> Wire:
        """The wire of a swarm running ``design``."""
        return cls(swarm, design.n, [a.s_i for a in design.agents], design.q, design.events)

    def encode(self, msg: Any, sender: str, next_seq: Callable[[], int], t: float = 0.0) -> bytes:
        kind = type(msg)
        if kind is Z:
            return self.z(msg.agent, msg.j, msg.k, msg.t, msg.z)
        if kind is Samples:
            return self.samples(msg.agent, msg.k0, t, msg.y)
        if kind is Estimate:
            return self.estimate(msg.agent, msg.j, msg.t, msg.x)
        if kind is Truth:
            return self.truth(msg.k, msg.t, msg.x)
        if kind is Clock:
            return self.clock(msg)
        if kind is GraphUpdate:
            return self.graph(msg)
        return super().encode(msg, sender, next_seq, t)

    def reader(self, kinds: type | tuple[type, ...]) -> Callable[[str, bytes], Any] | None:
        """A decoder of ``kinds`` messages straight to the message, for kinds without a
        sequence number where that is quicker than ``decode`` (z: the hot path); None
        for the others."""
        if kinds is Z:
            keys = self.keys
            return lambda key, payload: self.read_z(keys.parse(key) or (), payload)
        return None

    def decode(self, kinds: type | tuple[type, ...], key: str, payload: bytes) -> Envelope:
        if kinds is Z:
            msg = self.read_z(self.keys.parse(key) or (), payload)
            return Envelope(msg, f"agent/{msg.agent}", None, msg.t)
        if kinds is Samples:
            msg = self.read_samples(self._label(key, ("plant", "y", None)), payload)
            return Envelope(msg, "plant/0", None, 0.0)
        if kinds is Estimate:
            msg = self.read_estimate(self._label(key, ("agent", None, "estimate")), payload)
            return Envelope(msg, f"agent/{msg.agent}", None, msg.t)
        if kinds is Truth:
            msg = self.read_truth(payload)
            return Envelope(msg, "plant/0", None, msg.t)
        if kinds is Clock:
            msg = self.read_clock(payload)
            return Envelope(msg, "plant/0", None, msg.t)
        if kinds is GraphUpdate:
            return Envelope(self.read_graph(payload), "topology/0", None, 0.0)
        if kinds is Joined:  # from the agent its key names, and no other
            agent = self._label(key, ("agent", None, "joined"))
            return self.read_control(Joined, payload, f"agent/{agent}")
        return super().decode(kinds, key, payload)

    def _label(self, key: str, pattern: tuple[str | None, ...]) -> int:
        """The agent label in ``key`` where ``pattern`` has None (``agent/<i>/estimate``)."""
        chunks = self.keys.parse(key) or ()
        if len(chunks) != len(pattern) or any(
            p is not None and c != p for c, p in zip(chunks, pattern, strict=True)
        ):
            raise Rejected("sender", key)
        label = chunks[pattern.index(None)]
        if not _digits(label) or not 1 <= int(label) <= self.m:
            raise Rejected("sender", key)
        return int(label)

    # -- plant ---------------------------------------------------------------------------
    def samples(self, agent: int, k0: int, t: float, y: np.ndarray) -> bytes:
        return codec.encode("y", self.swarm, "plant/0", t, k0=k0, y=y)

    def read_samples(self, agent: int, payload: bytes) -> Samples:
        body = codec.decode(payload, "y", self.swarm, "plant/0", 64 * codec.MAX_BYTES)
        k0 = codec.integer(body, "k0")
        y = codec.unpack_array(body, "y", (None, self.outputs[agent - 1]))
        if not 1 <= y.shape[0] <= MAX_BLOCK:
            raise Rejected("shape", f"{y.shape[0]} samples in one message")
        return Samples(agent, k0, y)

    def truth(self, k: int, t: float, x: np.ndarray) -> bytes:
        return codec.encode("truth", self.swarm, "plant/0", t, k=k, x=x)

    def read_truth(self, payload: bytes) -> Truth:
        body = codec.decode(payload, "truth", self.swarm, "plant/0", self._small)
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
        """The same map ``codec.encode`` makes, built in one step (the hot path)."""
        data = z.tobytes() if z.dtype == np.float64 and z.flags.c_contiguous else None
        if data is None or z.ndim != 1:
            return codec.encode("z", self.swarm, f"agent/{agent}", t, j=j, k=k, z=z)
        body = {"v": codec.VERSION, "kind": "z", "swarm": self.swarm, "from": f"agent/{agent}"}
        body |= {"t": float(t), "j": j, "k": k}
        body["z"] = {"dtype": codec.FLOAT, "shape": [z.shape[0]], "data": data}
        return msgpack.packb(body, use_bin_type=True)

    def read_z(self, chunks: tuple[str, ...], payload: bytes) -> Z:
        """A ``z`` from key chunks ``agent/<i>/z/<j>/<k>``."""
        fast = self._well_formed_z(chunks, payload)
        return fast if fast is not None else self._checked_z(chunks, payload)

    def _checked_z(self, chunks: tuple[str, ...], payload: bytes) -> Z:
        """``read_z``, one check at a time, raising ``Rejected`` with the first that fails."""
        if len(chunks) != 5 or not all(_digits(c) for c in (chunks[1], chunks[3], chunks[4])):
            raise Rejected("sender", "/".join(chunks))
        agent, j, k = int(chunks[1]), int(chunks[3]), int(chunks[4])
        if not 1 <= agent <= self.m:
            raise Rejected("sender", f"agent {agent}")
        body = codec.decode(payload, "z", self.swarm, f"agent/{agent}", self._small)
        if codec.integer(body, "j") != j or codec.integer(body, "k") != k:
            raise Rejected(
                "sender", f"event/iteration {body.get('j')}/{body.get('k')} on key {j}/{k}"
            )
        if not 0 <= k < self.q:
            raise Rejected("future", f"iteration {k} (q = {self.q})")
        if not 1 <= j <= self.events:
            raise Rejected("future", f"event {j} (the run has {self.events})")
        return Z(agent, j, k, body["t"], codec.unpack_array(body, "z", (self.n,)))

    def _well_formed_z(self, chunks: tuple[str, ...], payload: bytes) -> Z | None:
        """A ``z`` that passes every check of ``read_z``, in a few steps; None for anything
        else, which ``read_z`` then checks one by one to say what is wrong with it."""
        try:
            if len(chunks) != 5 or len(payload) > self._small:
                return None
            _, label, _, event, iteration = chunks
            digits = label + event + iteration  # each nonempty, or int() below raises
            if not (digits.isascii() and digits.isdigit()):
                return None
            agent, j, k = int(label), int(event), int(iteration)
            body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
            field, t, bj, bk = body["z"], body["t"], body["j"], body["k"]
            data = field["data"]
            if not (
                1 <= agent <= self.m
                and body["v"] == codec.VERSION
                and body["kind"] == "z"
                and body["swarm"] == self.swarm
                and body["from"] == self._z_from[agent]
                and type(bj) is int
                and type(bk) is int
                and bj == j
                and bk == k
                and 0 <= k < self.q
                and 1 <= j <= self.events
                and type(t) is float
                and field["dtype"] == codec.FLOAT
                and field["shape"] == self._z_shape
                and type(data) is bytes
                and len(data) == 8 * self.n
            ):
                return None
            z = np.frombuffer(data, dtype=codec.FLOAT)
            if not (math.isfinite(t) and math.isfinite(z.dot(z))):  # else: which one, below
                return None
        except Exception:  # garbage of any shape: the checks below say what is wrong
            return None
        return Z(agent, j, k, t, z)

    def estimate(self, agent: int, j: int, t: float, x: np.ndarray) -> bytes:
        return codec.encode("estimate", self.swarm, f"agent/{agent}", t, j=j, x=x)

    def read_estimate(self, agent: int, payload: bytes) -> Estimate:
        body = codec.decode(payload, "estimate", self.swarm, f"agent/{agent}", self._small)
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


@dataclass(frozen=True)
class Envelope:
    """A checked control message with who sent it, its sequence number and its time."""

    message: Any
    sender: str
    seq: int | None
    t: float


def allowed(cls: type, sender: str) -> bool:
    """Whether ``sender`` (``role/id``) may send a ``cls`` message."""
    role, _, ident = sender.partition("/")
    if not _digits(ident):
        return False
    return any(s == sender or s == role for s in cls.SENDERS)


STATUS_CLASSES = frozenset(STATUS_OF_ROLE.values())


class Sequences:
    """The newest sequence number taken from each sender, per kind: a ``CONTROL`` message
    that is not newer than it is ``stale`` (a replay, or one overtaken by a newer one)."""

    def __init__(self) -> None:
        self.newest: dict[tuple[str, str], int] = {}

    def take(self, envelope: Envelope) -> None:
        if envelope.seq is None:
            return
        key = (envelope.sender, envelope.message.KIND)
        last = self.newest.get(key)
        if last is not None and envelope.seq <= last:
            raise Rejected("stale", f"{key[1]} number {envelope.seq} from {key[0]} (had {last})")
        self.newest[key] = envelope.seq


class Numbering:
    """A sender's sequence numbers: from its start's wall clock in nanoseconds, so that a
    sender that starts again (or a new command-line process) goes on above the old ones."""

    def __init__(self) -> None:
        import time

        self.last = time.time_ns()

    def next(self) -> int:
        self.last += 1
        return self.last


def _digits(chunk: str) -> bool:
    """A key chunk of ASCII digits only (``str.isdigit`` also takes ``'²'``, which ``int`` refuses)."""
    return chunk.isascii() and chunk.isdigit()
