"""The control plane's messages: one frozen dataclass per kind, checked like the data plane.

Every kind names its wire ``KIND`` and who may send it (``SENDERS``: roles, or a single
``role/id``). Kinds marked ``CONTROL`` change what a process does (a partition, a hold, a
command, a fault): they carry a per-sender sequence number, and a receiver turns away one
that is not newer than the last it took from that sender as ``stale`` (a replayed
command). ``check(m)`` is each kind's own validation against the swarm's size.

Status replies (``status/<role>/<id>``) are one schema per role, each a ``ProcessStatus``
with the fields every process has first.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from hobs.protocol.codec import Rejected
from hobs.protocol.keys import ROLES

LAUNCHER_OPS = ("kill", "restart", "stop", "cont")
COMMAND_OPS = ("set", "remove", "add")
OPERATORS = ("cli", "launcher")
"""Roles that may send commands and launcher requests."""


def check_labels(labels: list[int], m: int, what: str) -> None:
    if not all(1 <= j <= m for j in labels):
        raise Rejected("malformed", f"{what}: agent labels must be 1..{m}")


def check_member(name: str, m: int, what: str) -> None:
    """``role/id`` of a swarm member: an agent 1..m, or plant, topology, recorder 0."""
    role, _, ident = name.partition("/")
    if role not in ROLES or not (ident.isascii() and ident.isdigit()):
        raise Rejected("malformed", f"{what} {name!r} is not a member")
    if (role == "agent" and not 1 <= int(ident) <= m) or (role != "agent" and ident != "0"):
        raise Rejected("malformed", f"{what} {name!r} is not a member of this swarm")


# -- commands and requests ------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    """A runtime change for the topology controller: ``set``, ``remove`` or ``add``."""

    KIND: ClassVar[str] = "command"
    SENDERS: ClassVar[tuple[str, ...]] = OPERATORS
    CONTROL: ClassVar[bool] = True
    op: str
    agent: int
    neighbors: list[int] | None = None
    at: float | None = None
    force: bool = False

    def check(self, m: int) -> None:
        if self.op not in COMMAND_OPS:
            raise Rejected("malformed", f"operation {self.op!r}")
        check_labels([self.agent], m, "agent")
        if self.neighbors is not None:
            check_labels(self.neighbors, m, "neighbors")


@dataclass(frozen=True)
class CommandReply:
    """The topology controller's answer: accepted (from ``at`` on) or refused, and why
    (``at``: the time the command asked for, if it named one)."""

    KIND: ClassVar[str] = "command_reply"
    SENDERS: ClassVar[tuple[str, ...]] = ("topology/0",)
    ok: bool
    message: str
    at: float | None = None


@dataclass(frozen=True)
class LauncherRequest:
    """``control/launcher``: kill, restart, stop or cont a member (``who`` is ``role/id``)."""

    KIND: ClassVar[str] = "launcher_request"
    SENDERS: ClassVar[tuple[str, ...]] = ("cli",)
    CONTROL: ClassVar[bool] = True
    op: str
    who: str

    def check(self, m: int) -> None:
        if self.op not in LAUNCHER_OPS:
            raise Rejected("malformed", f"unknown operation {self.op!r}")
        check_member(self.who, m, "who")


@dataclass(frozen=True)
class LauncherReply:
    KIND: ClassVar[str] = "launcher_reply"
    SENDERS: ClassVar[tuple[str, ...]] = ("launcher/0",)
    ok: bool
    message: str


# -- from the launcher to the swarm ---------------------------------------------------
@dataclass(frozen=True)
class Partition:
    """``control/network``: the agents split into ``groups`` that hear only each other
    (``None``: the partition heals)."""

    KIND: ClassVar[str] = "partition"
    SENDERS: ClassVar[tuple[str, ...]] = ("launcher/0",)
    CONTROL: ClassVar[bool] = True
    groups: list[list[int]] | None

    def check(self, m: int) -> None:
        for g in self.groups or []:
            check_labels(g, m, "groups")
        if self.groups is not None:
            labels = [j for g in self.groups for j in g]
            if len(labels) != len(set(labels)):
                raise Rejected("malformed", "groups overlap")


@dataclass(frozen=True)
class HoldFor:
    """``control/plant``, lockstep: hold the stream until ``member`` (restarting) is alive."""

    KIND: ClassVar[str] = "hold_for"
    SENDERS: ClassVar[tuple[str, ...]] = ("launcher/0",)
    CONTROL: ClassVar[bool] = True
    member: str

    def check(self, m: int) -> None:
        check_member(self.member, m, "member")


@dataclass(frozen=True)
class Release:
    """``control/plant``, lockstep: the scripted hold before sample ``k`` is over."""

    KIND: ClassVar[str] = "release"
    SENDERS: ClassVar[tuple[str, ...]] = ("launcher/0",)
    CONTROL: ClassVar[bool] = True
    k: int

    def check(self, m: int) -> None:
        if self.k < 0:
            raise Rejected("malformed", f"release of sample {self.k}")


@dataclass(frozen=True)
class FaultRecord:
    """``fault``: a fault the launcher injected (for the recording and the live view);
    ``wall`` is when it acted (Unix seconds), ``t`` at what simulated time."""

    KIND: ClassVar[str] = "fault"
    SENDERS: ClassVar[tuple[str, ...]] = ("launcher/0",)
    CONTROL: ClassVar[bool] = True
    action: str
    target: str
    detail: str
    wall: float
    t: float | None = None
    """The simulated time it happened at (None: the receiver's own time)."""


@dataclass(frozen=True)
class MembershipSeen:
    """``fault`` (an answer to a query): a member's token coming or going as the launcher
    saw it, at ``wall`` (Unix seconds) and simulated time ``t``; for a recorder started
    again, which was not there to see what happened meanwhile (its own end, at least)."""

    KIND: ClassVar[str] = "membership_seen"
    SENDERS: ClassVar[tuple[str, ...]] = ("launcher/0",)
    CONTROL: ClassVar[bool] = True
    role: str
    ident: int
    alive: bool
    wall: float
    t: float


@dataclass(frozen=True)
class Joined:
    """``agent/<i>/joined``: a joining agent sends its own ``z`` from event ``sends_from`` on
    (wait for it from there). On a key only agent ``i`` may write: said as a query's
    payload, as it once was, it could be forged by anyone allowed to ask for a ``z`` (the
    observer switched every agent's neighbours off for the run with ``sends_from`` 10**6)."""

    KIND: ClassVar[str] = "joined"
    SENDERS: ClassVar[tuple[str, ...]] = ("agent",)
    agent: int
    sends_from: int

    def check(self, m: int) -> None:
        check_labels([self.agent], m, "agent")
        if self.sends_from < 1:
            raise Rejected("malformed", f"sends from event {self.sends_from}")

    def check_sender(self, sender: str) -> None:
        if sender != f"agent/{self.agent}":
            raise Rejected("sender", f"agent {self.agent} joined, said by {sender}")


# -- status ---------------------------------------------------------------------------
@dataclass(frozen=True)
class InboxStats:
    wakeups: int = 0
    delivered: int = 0
    dropped: int = 0


@dataclass(frozen=True)
class QueryStats:
    """The queries a process was asked (``hobs.node.port.QueryLimiter``): each asking Zenoh
    session has a rate; what it asks beyond it is refused unanswered."""

    admitted: int = 0
    """Queries taken up (answered, or turned away with a reason)."""
    refused: int = 0
    """Queries refused because their session asked faster than its rate."""
    status_builds: int = 0
    """Statuses built to answer status queries: each answers every query that came while
    it was due, so a flood costs one build per ``STATUS_EVERY``, not one per query."""
    sessions: int = 0
    """Asking sessions whose rate is kept now."""
    admitted_by: dict[str, int] = field(default_factory=dict)
    """Queries taken up, by asking session (the few that asked most)."""
    refused_by: dict[str, int] = field(default_factory=dict)
    """Queries refused, by asking session (the few refused most)."""


@dataclass(frozen=True)
class ProcessStatus:
    """What every process says about itself."""

    role: str
    id: int
    pid: int
    host: str
    started: float
    """Unix time the process started."""
    uptime_s: float
    mode: str
    rejected: dict[str, int]
    """Messages turned away, by reason (``codec.REASONS``)."""
    queryables: list[str]
    pauses: int
    """Times this process did not run for half a lease or more (stopped, or starved)."""
    paused_s: float
    inbox: InboxStats
    queries: QueryStats
    """The queries it was asked, admitted and refused (by asking session)."""
    cpu_s: float
    """CPU this process used so far: user and system time of all its threads."""
    rss_kb: int
    """Resident memory now, and at most (``peak_rss_kb``), in kB (0 where unknown)."""
    peak_rss_kb: int


@dataclass(frozen=True)
class ClockSeen:
    wall0: float
    speed: float


@dataclass(frozen=True)
class LastZ:
    j: int
    k: int
    z: list[float]


@dataclass(frozen=True)
class AgentStatus(ProcessStatus):
    KIND: ClassVar[str] = "status.agent"
    SENDERS: ClassVar[tuple[str, ...]] = ("agent",)
    event: int
    """The event ``j`` being worked on (the last one when finished)."""
    iteration: int
    """Iterations of that event done."""
    started_run: bool
    finished: bool
    quiescent_at: int | None
    """Lockstep: the sample before which this agent waits with nothing in flight."""
    awaiting_plant: bool
    partition: list[list[int]] | None
    sample: int
    """The next sample this agent expects."""
    neighbors: list[int]
    graph_version: int | None
    graph_latest: int | None
    horizon: float | None
    counts: dict[str, int]
    late: int
    missing: int
    iteration_period_s: dict[str, float]
    slot_lateness_s: dict[str, float]
    alive: dict[str, bool]
    """Every member this agent has seen, by ``role/id``: alive or not."""
    listening: list[int]
    network_faults: dict[str, int]
    first_event: dict[str, int]
    sends_from_event: int
    clock: ClockSeen | None
    estimate: list[float]
    last_z: LastZ | None
    cpu_per_iteration_s: float | None = None
    """Process CPU per iteration from the first iteration on (start-up excluded)."""
    missing_from: dict[str, int] = field(default_factory=dict)
    """Realtime: the ``z`` its iterations went without (``missing``), by neighbour."""


@dataclass(frozen=True)
class PlantStatus(ProcessStatus):
    KIND: ClassVar[str] = "status.plant"
    SENDERS: ClassVar[tuple[str, ...]] = ("plant/0",)
    sample: int
    """Samples streamed so far."""
    t: float
    total: int
    waiting_for: list[str]
    held_at: int | None


@dataclass(frozen=True)
class RouterStatus(ProcessStatus):
    """``status/router/<n>``: a Zenoh router of the swarm (what every process says)."""

    KIND: ClassVar[str] = "status.router"
    SENDERS: ClassVar[tuple[str, ...]] = ("router",)


@dataclass(frozen=True)
class TopologyStatus(ProcessStatus):
    """``status/topology/0``: the graph published so far and the changes taken."""

    KIND: ClassVar[str] = "status.topology"
    SENDERS: ClassVar[tuple[str, ...]] = ("topology/0",)
    t: float
    """The plant's clock as last heard (simulated seconds)."""
    horizon: float
    """No version taking effect at or before it is still to come."""
    versions: int
    graph_version: int | None
    """The latest version published, its ``neighbors`` and ``absent`` agents."""
    neighbors: list[list[int]] | None
    absent: list[int]
    changes: list[str]
    """Every accepted change (commands, agents that died or came back), in words."""
    refused: int
    """Commands refused (a malformed or replayed one is counted in ``rejected``)."""
    alive: list[int]
    """The agents whose liveliness token is alive."""
    taken_up: str | None = None
    """The journal this controller went on from (``hobs.topology.journal``; None: it
    started from the config)."""
    journal_error: str | None = None
    """Why its journal could not be written (a restarted controller would know less)."""


@dataclass(frozen=True)
class RecorderStatus(ProcessStatus):
    """``status/recorder/0``: what is written to the recording, and whether writes fail."""

    KIND: ClassVar[str] = "status.recorder"
    SENDERS: ClassVar[tuple[str, ...]] = ("recorder/0",)
    t: float
    """The latest simulated time heard (truth or clock)."""
    written: int
    """Rows written to ``path``."""
    pending: int
    """Rows queued for the next write."""
    path: str
    estimates: dict[str, int]
    """The last event recorded per agent label."""
    degraded: bool
    """The last write failed and rows wait (held in memory, retried)."""
    write_errors: int
    last_write_error: str | None
    unwritten: int
    """Rows waiting while writes fail (0 when not ``degraded``)."""
    lost: int
    """Rows refused because too many waited."""
    after_close: int
    """Messages that came after the recording was closed."""
    degraded_s: float = 0.0
    """Wall seconds writes failed in all, the rows waiting in memory meanwhile (0 when no
    write failed; a status of an older recorder has none)."""
    closed: bool = False
    """The recording is closed: the counts are final (the status a recorder leaves as it
    exits), and rows counted ``unwritten`` are not in the file and never will be."""


@dataclass(frozen=True)
class MemberState:
    """One member as its launcher sees it."""

    pid: int | None
    running: bool
    starts: int = 0
    """Processes started for it (a restart or a rejoin is one more)."""
    exit: int | None = None
    """Exit status of its last process, once it has ended (negative: killed by a signal)."""
    stopped: bool = False
    """Frozen (SIGSTOP) by the launcher right now."""
    alive: bool = False
    """Its liveliness token is seen now."""


@dataclass(frozen=True)
class LauncherStatus(ProcessStatus):
    KIND: ClassVar[str] = "status.launcher"
    SENDERS: ClassVar[tuple[str, ...]] = ("launcher/0",)
    t: float
    """Simulated time as the launcher places faults (the plant's clock)."""
    members: dict[str, MemberState]
    faults_done: list[str]
    released: list[int]
    """Lockstep: the samples whose scripted hold the launcher has released."""
    phase: str = "starting"
    """``starting`` (until every member's token is seen), ``running``, ``stopping``."""


STATUS_OF_ROLE: dict[str, type[ProcessStatus]] = {
    "agent": AgentStatus,
    "plant": PlantStatus,
    "topology": TopologyStatus,
    "recorder": RecorderStatus,
    "launcher": LauncherStatus,
    "router": RouterStatus,
}
