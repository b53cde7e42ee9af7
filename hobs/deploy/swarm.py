"""``hobs swarm up``'s members: laid out (``Plan``), then started, watched, faulted and stopped
(``Swarm``) as separate OS processes on this machine.

Each process listens on its own free port on 127.0.0.1 and connects to the processes started
before it (gossip completes the mesh), so two swarms never share a port. Children run in
their own session (a Ctrl-C reaches only the launcher, which then stops them in order) and
ask the kernel to SIGTERM them if the launcher dies; a guardian process ends those that
cannot act on it (stopped ones), so none is left behind. Stopping is SIGCONT and SIGTERM to
all, then SIGKILL to any still alive after the grace period. The run is over when the plant
and every agent are done, or by the deadlines of ``wait_finished``, whatever is frozen.

The launcher also carries out faults, scripted or asked for over ``control/launcher``:
kill (SIGKILL), stop and cont (SIGSTOP, SIGCONT), restart (kill if alive, then start again
on a fresh port), and network partitions (``Partition`` on ``control/network``); each is
published as a ``FaultRecord`` on ``fault`` for the recording. In lockstep a scripted fault
acts at its sample exactly (``run_faults``: the plant holds there, ``Release`` lets it go
on). A scripted ``topology`` fault is the ``Command`` ``hobs topology set|remove|add``
sends, asked of ``topology/0`` the same way (``hobs.topology.client``); the controller's
answer, accepted or refused and why, is what the fault did. An agent or the recorder that
exits with ``EXIT_REJOIN`` (it was cut off) is started again at once (in lockstep after a
``HoldFor`` it, so that the plant waits for it).

Processes are started through a ``Spawner``: ``ProcessSpawner`` (OS processes and the
guardian) in ``hobs swarm up``, an in-memory one in the launcher's unit tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from hobs import __version__
from hobs.agent.process import resume_file
from hobs.core.design import Design
from hobs.deploy import creds, designs, registry
from hobs.deploy.deployment import Deployment
from hobs.deploy.faults import Fault
from hobs.deploy.forkserver import Forked, ForkServer
from hobs.deploy.guardian import Guardian
from hobs.deploy.remote import RemoteChild, Ssh
from hobs.errors import HobsError
from hobs.files import write_atomic
from hobs.node import session
from hobs.node.port import Port, Request
from hobs.node.runtime import EXIT_CANNOT_WRITE, EXIT_REJOIN
from hobs.protocol import access
from hobs.protocol.control import (
    AgentStatus,
    FaultRecord,
    HoldFor,
    MembershipSeen,
    MemberState,
    Partition,
    PlantStatus,
    ProcessStatus,
    RecorderStatus,
    Release,
    TopologyStatus,
)
from hobs.protocol.keys import Keys
from hobs.topology import client

log = logging.getLogger("hobs")

STOP_GRACE = 1.5
"""Seconds between SIGTERM and SIGKILL when stopping (the whole stop stays within 2 s)."""
END_GRACE = 5.0
"""Seconds agents may go on after the plant's stream has ended, and the plant after every
agent has (a plant that has not ended by then is frozen or hung); also the most the
recorder is given to catch up at the end."""
ROUTERS_UP = 5.0
"""Seconds the routers are given to be up before the other members start."""
COLLECTED = (
    "recording.db",
    "recording.db-wal",
    "recording.db-shm",
    "logs/*.status.json",
)
"""What members leave in an ssh host's run directory that comes back at the end (an
agent's state for its successor stays there: the successor starts there too)."""
CATCH_UP_POLL = 0.05
"""Seconds between two looks at the recorder's status while it catches up at the end."""
HUB_FROM = 16
"""Agents from which a swarm on this machine is laid out as a hub (``Plan.links``) unless
told otherwise. The bare exchange (``bench/bench_speed.py``) through one router against
peer to peer: m = 3, 430 against 335 us a round; m = 10, 1.21 against 1.07 ms; m = 30,
3.77 against 5.3 ms, at half the CPU a round and a tenth of the idle CPU."""
REJOINERS = ("agent", "recorder")
"""The members that exit with ``EXIT_REJOIN`` when cut off, to be started again."""
STALL = 5.0
"""Lockstep: wall seconds without progress of the plant's clock (and no fault being carried
out) after which the run is over: something is frozen that the lease did not catch."""
DOWN_WAIT = 120.0
"""Lockstep: wall seconds the run may stand still while the plant (or a hub's router) has
exited (time stands still until it is started again: ``hobs swarm restart plant``) before
it is over. ``STALL`` gave an operator 5 s (soak seed 45: the operator's
restart came 6 s after its kill, and found the swarm gone)."""
START_TIMEOUT = 30.0
"""Wall seconds, once every member is up, within which the plant's first clock must come:
a plant still waiting for members then ends the run (``not_started``), naming whom."""
CHECK_EVERY = 0.5
"""Wall seconds between looks at the end conditions that are about time (deadlines, stalls);
exits and faults are looked at as they happen."""
SELF_PAUSE = 1.0
"""Seconds by which a look at the end conditions may come late before the launcher takes it
that it did not run meanwhile (SIGSTOP, a starved machine) and first catches up."""
CATCH_UP = 2.0
"""Seconds a launcher that did not run for a while waits at most for the exits of members
whose processes are gone to be reaped, before it judges the run by the clock."""
SETTLE_QUERY = 0.3
"""Seconds a status query waits for its answers (a frozen member never answers)."""
SETTLE_POLL = 0.01
"""Seconds between two status queries while waiting for the swarm to come to rest: statuses
are only asked for, never announced."""
SETTLE_TIMEOUT = 5.0
"""Lockstep: wall seconds the launcher waits at most for the swarm to come to rest before a
scripted fault, or to see its effect after it (then it goes on, and logs a warning)."""
RESTART_WAIT = 2.0
"""Seconds a restart waits for the killed process to be gone (and its token with it)
before starting the new one."""
RESTART_UP = 30.0
"""Seconds a restart waits at most for the new process's token (as long as a member has to
come up at the start); meanwhile the fault is under way, so no stall is declared."""
COMMAND_TIMEOUT = 2.0
"""Seconds a scripted ``topology`` command waits for the controller's answer (it answers at
once; none by then: the fault was not carried out)."""
COMMANDS = {
    "recorder": "record",
    "topology": "topology",
    "agent": "agent",
    "plant": "plant",
    "router": "router",
}


class Running(Protocol):
    """A started member as the launcher holds it: an OS process, or a unit test's fake."""

    @property
    def pid(self) -> int | None: ...

    @property
    def returncode(self) -> int | None: ...

    async def wait(self) -> int: ...

    def send_signal(self, sig: int) -> None: ...

    def gone(self) -> bool:
        """Whether it has exited though its exit has not been reaped yet."""
        ...


class Spawner(Protocol):
    """How members are started (the seam that lets the launcher run without processes)."""

    async def start(self, member: Member, argv: list[str]) -> Running: ...

    def close(self) -> None:
        """Every member has been stopped: release what starting them took."""


@dataclass
class Member:
    role: str
    ident: int
    endpoint: str | None
    """Where it listens; None: nowhere, a client of the hub (``Plan.links``)."""
    log: Path
    handle: Running | None = None
    exit_code: int | None = None
    starts: int = 0
    stopped: bool = False
    """SIGSTOPped (frozen) right now."""
    cut: bool = False
    """On a host whose link is down (``cut_host``): it runs, heard by nobody."""
    stopped_at_end: bool = False
    """Still stopped by a fault when the swarm was stopped: how it exited says nothing."""
    prefix: list[str] = field(default_factory=list)
    """What its command line starts with to run on its host (``ip netns exec NS``)."""
    host: str = "local"
    also: list[str] = field(default_factory=list)
    """More endpoints it listens on (a router's legs on other subnets)."""
    remote: Ssh | None = None
    """Started over ssh (``hobs.deploy.remote``): how, and its run directory there."""

    @property
    def pidfile(self) -> str:
        """Over ssh: where the member's pid is left there."""
        assert self.remote is not None
        return self.remote.path("logs", f"{self.role}-{self.ident}.pid")

    @property
    def endpoints(self) -> list[str]:
        return [self.endpoint, *self.also] if self.endpoint is not None else []

    @property
    def name(self) -> str:
        return f"{self.role}/{self.ident}"

    @property
    def pid(self) -> int | None:
        return self.handle.pid if self.handle is not None else None

    @property
    def process(self) -> str:
        """Its process as a fault line names it: ``pid N``, or for a member over ssh the
        local ssh's pid and the host (the member's own pid is in its status)."""
        if self.remote is not None:
            return f"on {self.host}, ssh pid {self.pid}"
        return f"pid {self.pid}"

    @property
    def running(self) -> bool:
        return self.handle is not None and self.handle.returncode is None


# -- the real processes ---------------------------------------------------------------
class Child:
    """A member's OS process (started, or forked by the fork server); the guardian forgets
    it once it has exited."""

    def __init__(self, process: asyncio.subprocess.Process | Forked, guardian: Guardian) -> None:
        self.process = process
        self.guardian = guardian
        self._forgotten = False

    @property
    def pid(self) -> int | None:
        return self.process.pid

    @property
    def returncode(self) -> int | None:
        return self.process.returncode

    async def wait(self) -> int:
        code = await self.process.wait()
        if not self._forgotten:
            self._forgotten = True
            self.guardian.remove(self.process.pid)
        return code

    def gone(self) -> bool:
        return _gone(self.pid)

    def send_signal(self, sig: int) -> None:
        if self.process.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.process.pid, sig)


class ProcessSpawner:
    """Members as OS processes in their own session, each known to the guardian, their
    output in their log file. Those that run here as plain ``python -m hobs`` are forked
    by ``forks`` (``hobs.deploy.forkserver``) when there is one."""

    def __init__(self, forks: ForkServer | None = None) -> None:
        self.guardian = Guardian()
        self.forks = forks

    async def start(self, member: Member, argv: list[str]) -> Running:
        """Start ``argv``; a member over ssh gets a pipe on its stdin, which it watches (it
        ends when the pipe closes: the launcher is gone)."""
        if self.forks is not None and argv[:3] == [sys.executable, "-m", "hobs"]:
            try:
                forked = await self.forks.fork(argv[3:], member.log, append=member.starts > 0)
            except RuntimeError as exc:
                log.warning("the fork server: %s; members start as new processes", exc)
                self.forks = None
            else:
                self.guardian.add(forked.pid)
                return Child(forked, self.guardian)
        with open(member.log, "ab" if member.starts else "wb") as logf:
            process = await asyncio.create_subprocess_exec(
                *argv,
                stdout=logf,
                stderr=asyncio.subprocess.STDOUT,
                start_new_session=True,
                stdin=asyncio.subprocess.PIPE if member.remote else asyncio.subprocess.DEVNULL,
            )
        self.guardian.add(process.pid)
        child = Child(process, self.guardian)
        if member.remote is not None:
            return RemoteChild(child, member.remote, member.pidfile)
        return child

    def close(self) -> None:
        if self.forks is not None:
            self.forks.close()
        self.guardian.close()


# -- the layout -----------------------------------------------------------------------
def router_count(deployment: Deployment | None, links: str) -> int:
    """The Zenoh routers of a swarm laid out so: a deployment's (``router = true`` hosts),
    one for a hub (``Plan.links``), none for a mesh on this machine."""
    if deployment is not None:
        return deployment.routers
    return 1 if links == "hub" else 0


@dataclass
class Plan:
    """What runs where: the run directory, each member's endpoint and command line, the
    scripted faults. Laid out by ``prepare`` before the launcher joins (it listens on
    ``launcher_endpoint`` and connects to ``endpoints``)."""

    config: Path
    design: Design
    swarm: str
    mode: str
    speed: float
    out: Path
    network: dict[str, Any] = field(default_factory=dict)
    scripted: list[Fault] = field(default_factory=list)
    members: dict[str, Member] = field(default_factory=dict)
    launcher_endpoint: str = ""
    secure: bool = True
    """Mutual TLS and the access policy (``hobs.deploy.creds``); False: plain TCP, open."""
    deployment: Deployment | None = None
    """Which host runs which member (``hobs.deploy.deployment``); None: all on 127.0.0.1."""
    foxglove: tuple[str, int] | None = None
    """``(host, port)`` where the recorder serves the run live (``hobs.recorder.live``)."""
    links: str = "mesh"
    """How the members of a swarm on this machine reach each other: ``mesh``, every one a
    Zenoh peer linked to every other; ``hub``, every one a client of one Zenoh router
    (``router/0``): one link each instead of one to every other member, whose keep-alives
    and routing state cost each process about 1 ms of CPU a second per peer."""

    identity: tuple[int, int] | None = None
    """``(device, inode)`` of the run directory as laid out (``gone``)."""

    @property
    def endpoints(self) -> list[str]:
        return [e for m in self.members.values() for e in m.endpoints]

    def gone(self) -> bool:
        """Whether the run directory was deleted (or replaced) since it was laid out: what
        the members write then goes nowhere."""
        if self.identity is None:
            return False
        try:
            st = os.stat(self.out)
        except FileNotFoundError:
            return True
        except OSError:
            return False
        return (st.st_dev, st.st_ino) != self.identity

    @property
    def keys(self) -> Keys:
        return Keys(self.swarm)

    def prepare(self) -> None:
        """Lay out the run directory (the config and the design, ``hobs.deploy.designs``)
        and every member (raises ``OSError``)."""
        out = self.out
        (out / "logs").mkdir(parents=True, exist_ok=True)
        st = os.stat(out)
        self.identity = (st.st_dev, st.st_ino)
        for stale in (
            "recording.db",
            "recording.db-wal",
            "recording.db-shm",
            "summary.json",
            "topology.journal",  # a previous run's graph, which no controller of this one takes up
        ):
            (out / stale).unlink(missing_ok=True)
        # a previous run's last statuses are not this run's (a recorder started again goes on
        # from the account its predecessor left there)
        for stale in [*(out / "logs").glob("*.status.json"), *(out / "logs").glob(".*.reserve")]:
            stale.unlink(missing_ok=True)
        designs.write(self.design, self.config.read_text(), out)
        d = self.deployment
        hosts = (*creds.HOSTS, *(d.addresses if d else ()))
        routers = router_count(d, self.links)
        if self.secure and not creds.usable(out, self.swarm, self.design.m, hosts, routers):
            creds.init(out, self.swarm, self.design.m, hosts, force=True, routers=routers)
        roles = (
            [("router", n) for n in range(routers)]
            + [("recorder", 0), ("topology", 0)]
            + [("agent", a.id) for a in self.design.agents]
            + [("plant", 0)]
        )
        if d is None:
            ports = session.free_ports(len(roles) + 1)
            self.launcher_endpoint = self.endpoint(ports[-1])
            for (role, ident), port in zip(roles, ports, strict=False):
                listens = routers == 0 or role == "router"
                self.members[f"{role}/{ident}"] = Member(
                    role,
                    ident,
                    self.endpoint(port) if listens else None,
                    out / "logs" / f"{role}-{ident}.log",
                )
            return
        self.launcher_endpoint = self.endpoint(session.free_ports(1, d.launcher)[0], d.launcher)
        where = d.where()
        used: dict[str, int] = {}
        for role, ident in roles:
            host, address = where[f"{role}/{ident}"]
            if host.start == "local":
                port = session.free_ports(1, address)[0]
            else:  # the host's ports, one per member there, from its first
                port = host.port + used.get(host.name, 0)
                used[host.name] = used.get(host.name, 0) + 1
            self.members[f"{role}/{ident}"] = Member(
                role,
                ident,
                self.endpoint(port, address),
                out / "logs" / f"{role}-{ident}.log",
                prefix=host.prefix(),
                host=host.name,
                remote=host.remote(self.swarm),
            )
        self.push()

    def push(self) -> None:
        """Copy to each ssh host what its members need: the config, the design and, over
        TLS, the identity of each member there; and check it runs this version of hobs
        (raises ``HobsError``)."""
        hosts: dict[str, tuple[Ssh, list[Member]]] = {}
        for m in self.members.values():
            if m.remote is not None:
                hosts.setdefault(m.host, (m.remote, []))[1].append(m)
        for remote, there_members in hosts.values():
            files = [designs.CONFIG, designs.DESIGN]
            if self.secure:
                files += [
                    str(Path(creds.DIRECTORY) / access.subject_of(m.role, m.ident))
                    for m in there_members
                ]
            there = remote.push(self.out, files)
            if there != f"hobs {__version__}":
                raise HobsError(
                    f"{remote.target}: {' '.join(remote.hobs)} --version says {there!r}, "
                    f"but this is hobs {__version__} (the hosts of a swarm run the same one)"
                )

    def collect(self) -> list[str]:
        """Copy back from each ssh host what its members left there (``COLLECTED``);
        returns one line per host it could not reach (what stays there)."""
        problems = []
        seen: set[str] = set()
        for m in self.members.values():
            if m.remote is None or m.host in seen:
                continue
            seen.add(m.host)
            try:
                m.remote.pull(self.out, COLLECTED)
            except HobsError as exc:
                problems.append(f"{exc}; its files stay in {m.remote.target}:{m.remote.run_dir}")
        return problems

    def endpoint(self, port: int, host: str = "127.0.0.1") -> str:
        return session.endpoint(port, host, secure=self.secure)

    def argv(self, member: Member, now: float = 0.0) -> list[str]:
        """The command line of ``member``: it connects to the launcher (which listens before
        any member starts, so that the first link forms as the member opens, not at the
        launcher's next retry) and to every member listed before it (at first start) or to
        all the others (when it comes back, at simulated time ``now``). A router connects
        only to the routers before it (the first one to the launcher): a router linked to a
        peer behind another router keeps that side's liveliness tokens from the peers on
        its own (measured: two subnets, the right router also linked to the launcher, and
        the plant saw the right agents' tokens once in four runs; linked only to routers, in
        fifteen of fifteen). A client of the hub connects to the router only."""
        remote = member.remote
        out = Path(remote.run_dir) if remote is not None else self.out
        argv = [
            COMMANDS[member.role],
            str(out / designs.CONFIG),
            "--swarm",
            self.swarm,
            "--mode",
            self.mode,
            "--speed",
            repr(self.speed),
            *(w for e in member.endpoints for w in ("--listen", e)),
            "--run",
            str(out),
            "--duration",
            repr(self.design.duration),
            *(["--until-stdin-closes"] if remote else ["--parent", str(os.getpid())]),
        ]
        if member.endpoint is None:  # a client of the hub: the router is all it knows
            hub = self.members["router/0"].endpoints
            argv += ["--client", *(w for e in hub for w in ("--connect", e))]
        else:
            names = list(self.members)
            others = (
                names[: names.index(member.name)]
                if member.starts == 0
                else [n for n in names if n != member.name]
            )
            if member.role == "router":
                others = [n for n in others if self.members[n].role == "router"]
            for other in [e for n in others for e in self.members[n].endpoints]:
                argv += ["--connect", other]
            if member.role != "router" or not others:
                argv += ["--connect", self.launcher_endpoint]
        if member.role == "router":
            argv += ["--id", str(member.ident)]
        if member.role == "agent":
            argv += ["--id", str(member.ident), "--network", json.dumps(self.network)]
            carried = out / resume_file(member.ident)
            if member.starts > 0 and self.mode == "realtime" and (remote or carried.exists()):
                argv += ["--resume", str(carried)]
        elif member.role == "recorder":
            argv += ["--out", str(out)]
            if self.foxglove is not None:
                from hobs.recorder.live import hostport

                argv += ["--foxglove", hostport(*self.foxglove)]
        elif member.role == "plant":
            if member.starts == 0:
                argv += ["--expect-recorder"]
            holds = self.holds(None if member.starts == 0 else now)
            if holds:
                argv += ["--hold-at", ",".join(repr(t) for t in holds)]
        if remote is not None:
            return remote.member(argv, member.pidfile)
        return [*member.prefix, sys.executable, "-m", "hobs", *argv]

    def holds(self, after: float | None = None) -> list[float]:
        """Lockstep: the times the plant stops at for scripted faults (those after
        ``after`` for a plant that starts again)."""
        if self.mode != "lockstep":
            return []
        times = {f.at for f in self.scripted if f.at <= self.design.duration}
        return sorted(t for t in times if after is None or t > after)

    def register(self) -> None:
        """The swarm's entry in the local registry (what later commands find it by)."""
        registry.register(
            self.swarm,
            {
                "swarm": self.swarm,
                "pid": os.getpid(),
                "endpoints": self.endpoints,
                "members": {n: m.endpoint for n, m in self.members.items() if m.endpoint}
                | {"launcher": self.launcher_endpoint},
                "links": self.links,
                "pids": {name: m.pid for name, m in self.members.items()},
                "run": str(self.out.resolve()),
                "config": str((self.out / designs.CONFIG).resolve()),
                "duration": self.design.duration,
                "agents": self.design.m,
                "mode": self.mode,
                "speed": self.speed,
                "secure": self.secure,
                "started": time.time(),
            },
        )

    def failed_early(self) -> list[Member]:
        """Members whose first process exited with an error of its own."""
        return [
            m
            for m in self.members.values()
            if m.starts == 1 and m.exit_code not in (None, 0, -9, EXIT_REJOIN)
        ]

    def tail(self, member: Member, lines: int = 5) -> str:
        try:
            text = member.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def write_manifest(self) -> None:
        """``RUN/processes.json``, atomically (raises ``OSError``)."""
        write_atomic(
            self.out / "processes.json",
            json.dumps(
                {
                    name: {
                        "pid": m.pid,
                        "endpoint": m.endpoint,
                        "exit": m.exit_code,
                        "starts": m.starts,
                        "log": str(m.log),
                        **({"stopped_at_end": True} if m.stopped_at_end else {}),
                    }
                    for name, m in self.members.items()
                },
                indent=1,
            ),
        )


# -- the running swarm ----------------------------------------------------------------
class Changes:
    """Wakes whoever waits for the swarm to change: a member comes, goes or exits, a fault
    is done, the run is interrupted. ``next()`` is the event the next change sets; take it
    before looking, then wait on it (no change between the look and the wait is missed)."""

    def __init__(self) -> None:
        self._event = asyncio.Event()

    def next(self) -> asyncio.Event:
        return self._event

    def notify(self) -> None:
        self._event.set()
        self._event = asyncio.Event()


async def wait_event(event: asyncio.Event, timeout: float | None) -> None:
    """Until ``event`` is set or ``timeout`` seconds have passed (``asyncio.timeout``, not
    ``wait_for``: in Python 3.11 ``wait_for`` loses a cancellation that comes as its
    awaitable finishes)."""
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(timeout):
            await event.wait()


@dataclass(frozen=True)
class Acted:
    """What a fault did (``ok``), or why it did nothing."""

    ok: bool
    detail: str


class Swarm:
    """The members of a ``Plan`` while they run, seen and steered through the launcher's
    ``port``: started by ``spawner``, watched, faulted, stopped."""

    def __init__(self, plan: Plan, port: Port, spawner: Spawner) -> None:
        self.plan = plan
        self.port = port
        self.spawner = spawner
        self.design = plan.design
        self.mode = plan.mode
        self.members = plan.members
        self.keys = port.keys
        self.clock = FaultClock(plan.mode, plan.speed)
        """Simulated time for scripted faults and for what is recorded of every fault."""
        self.changes = Changes()
        self.seen: set[str] = set()
        """Members whose liveliness token has been seen (at any time)."""
        self.alive: dict[str, bool] = {}
        """Members whose token is alive now."""
        self.sim_time = 0.0
        self.faults_done: list[str] = []
        self.fault_records: list[FaultRecord] = []
        """Every ``FaultRecord`` published, for a recorder that asks (``on_fault_query``)."""
        self.membership_seen: list[MembershipSeen] = []
        """Every token that came or went, as seen here, for a recorder that asks."""
        self.pending_restart = False
        """A scripted restart of the plant is still to come: the run is not over while the
        plant is down."""
        self.acting = 0
        """Faults being carried out right now (the clock may stand still meanwhile)."""
        self.warnings: list[dict[str, Any]] = []
        """What the launcher saw that makes the run's numbers mean less than they seem."""
        self.stopping = False
        self.phase = "starting"
        """``starting`` until every member is up (the launcher says), ``running``, ``stopping``."""
        self.released: list[int] = []
        """Lockstep: the scripted holds released so far (in the launcher's status)."""
        self._iterations: dict[str, int] = {}
        self._tasks: set[asyncio.Task] = set()
        self.unheard: list[FaultRecord] | None = None
        """A hub whose router a fault took down: the fault records made since, which nobody
        could hear; sent once the recorder is heard again (None: the hub is up)."""
        self._deadline_caught_up = False

    # -- what the port delivers ----------------------------------------------------------
    def on_member(self, role: str, ident: int, alive: bool) -> None:
        """A member's liveliness token came or went (``port.watch``)."""
        name = f"{role}/{ident}"
        if alive:
            self.seen.add(name)
        self.alive[name] = alive
        self.membership_seen.append(MembershipSeen(role, ident, alive, time.time(), self.clock.t))
        if alive and name == "recorder/0":
            self._hub_back()
        self.changes.notify()

    def is_up(self) -> bool:
        """Every member has been seen (or is done already: a short run can be over before
        the launcher saw every token)."""
        done = {m.name for m in self.members.values() if m.exit_code == 0}
        return set(self.members) <= self.seen | done

    # -- starting ------------------------------------------------------------------------
    async def start(self) -> None:
        """Start the routers, wait until they are up (at most ``ROUTERS_UP`` seconds), then
        everyone else: a member that starts before the routers are linked to each other
        misses what they relay (its first queries go unanswered, and Zenoh does not always
        bring it the tokens declared beyond them once the link is there)."""
        routers = [m for m in self.members.values() if m.role == "router"]
        for member in routers:
            await self.spawn(member)
        deadline = time.monotonic() + ROUTERS_UP
        while routers and time.monotonic() < deadline:
            change = self.changes.next()
            if all(self.alive.get(m.name) for m in routers):
                break
            await wait_event(change, deadline - time.monotonic())
        for member in self.members.values():
            if member.role != "router":
                await self.spawn(member)
        self.plan.register()

    def warn(self, kind: str, message: str, t: float | None = None) -> None:
        """Note for the summary (printed with it at the end of the run)."""
        self.warnings.append({"kind": kind, "t": t, "message": message})
        log.debug("%s", message)

    async def spawn(self, member: Member) -> None:
        hub = member.role == "router" and self.plan.deployment is None
        if member.starts and self.plan.deployment is None and member.endpoint and not hub:
            # a deployed one keeps its port, and the hub the one its clients know; a client
            # has none
            member.endpoint = self.plan.endpoint(session.free_ports(1)[0])
        handle = await self.spawner.start(member, self.plan.argv(member, self.clock.t))
        member.handle = handle
        member.starts += 1
        member.exit_code = None
        member.stopped = False
        self._keep(self._reap(member, handle))

    def _keep(self, coro: Coroutine[Any, Any, None]) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _reap(self, member: Member, handle: Running) -> None:
        code = await handle.wait()
        if member.handle is handle:
            member.exit_code = code
            if code == EXIT_REJOIN and member.role in REJOINERS and not self.stopping:
                self._keep(self._start_again(member))
        self.changes.notify()
        self.clock.poke()  # a fault may wait for this (a restart of the plant in lockstep)

    def hold_for(self, member: Member) -> None:
        """Lockstep: the plant holds its stream until ``member``, starting again, is alive."""
        if self.mode == "lockstep":
            self.port.publish(self.keys.hold, HoldFor(member.name), t=self.clock.t)

    async def _start_again(self, member: Member) -> None:
        """A member that was cut off exited for this: it joins again as a new process."""
        self.acting += 1
        try:
            if self.stopping:
                return
            self.hold_for(member)
            await self.spawn(member)
            self.plan.register()
            t = self.clock.t
            done = f"start {member.name} again: it was cut off ({member.process})"
            self.publish_fault(Fault(t, "rejoin", member.name), done, time.time())
            self.faults_done.append(f"t = {t:.6g} s: {done}")
        finally:
            self.acting -= 1
            self.changes.notify()

    def running(self, role: str | None = None) -> list[Member]:
        return [m for m in self.members.values() if m.running and (role is None or m.role == role)]

    def failed_early(self) -> list[Member]:
        return self.plan.failed_early()

    def member_states(self) -> dict[str, MemberState]:
        """Each member as the launcher's status shows it."""
        return {
            name: MemberState(
                m.pid, m.running, m.starts, m.exit_code, m.stopped, bool(self.alive.get(name))
            )
            for name, m in self.members.items()
        }

    # -- the end -------------------------------------------------------------------------
    async def wait_finished(self, interrupted: asyncio.Event | None = None) -> str | None:
        """Until the run is over; returns why it ended before its end (None: it did not).

        Once the plant has streamed everything, agents still running get ``END_GRACE``
        seconds (one restarted too late to join has nothing left to do); once every agent is
        done, so does the plant. In realtime the run is over ``END_GRACE`` after its end by
        the wall clock whatever is frozen; in lockstep, after ``STALL`` seconds without
        progress. A recorder that cannot write ends the run (it exits with
        ``EXIT_CANNOT_WRITE``): ``"cannot_write"``; a run directory deleted under it:
        ``"run_dir_gone"``; ``interrupted`` set: ``"interrupted"``."""
        over_since: float | None = None
        up_at = looked = time.monotonic()
        while self.running("plant") or self.running("agent") or self.pending_restart:
            change = self.changes.next()
            if time.monotonic() - looked > CHECK_EVERY + SELF_PAUSE:
                # this launcher did not run meanwhile (stopped, or starved): what the members
                # did meanwhile (exits, clocks) is still on its way in; judge by it, not by
                # the time that passed
                await self._catch_up()
                looked = time.monotonic()
                continue
            looked = time.monotonic()
            if interrupted is not None and interrupted.is_set():
                return "interrupted"
            if self.plan.gone():
                self.warn(
                    "run_dir_gone",
                    f"the run directory {self.plan.out} was deleted while the swarm ran (at "
                    f"t = {self.clock.t:.6g} s): its recording, logs and credentials went with "
                    "it; the swarm was stopped",
                    self.clock.t,
                )
                return "run_dir_gone"
            recorder = self.members["recorder/0"]
            if recorder.exit_code not in (None, 0) and not recorder.running:
                if recorder.exit_code == EXIT_CANNOT_WRITE:
                    return "cannot_write"
            plant = self.members["plant/0"]
            streamed = not plant.running and plant.exit_code == 0
            agents_done = not self.running("agent")
            now = time.monotonic()
            if (streamed or agents_done) and not self.pending_restart and not self.acting:
                if over_since is None and self.mode == "lockstep" and streamed:
                    await self._iterating()  # where each agent is as the grace begins
                over_since = over_since or now
                left = self.running("agent") + self.running("plant")
                if (
                    now - over_since >= END_GRACE
                    and self.mode == "lockstep"
                    and streamed
                    and await self._iterating()
                ):
                    over_since = now  # slow, not hung: lockstep runs to its end (a stall ends it)
                    continue
                if now - over_since >= END_GRACE or all(m.stopped for m in left):
                    ended = "stream" if streamed else "last agent"
                    for member in left:
                        if member.stopped:  # it cannot finish: waiting for it is no use
                            self.warn_stopped(member, f"when the {ended} ended", self.clock.t)
                            continue
                        self.warn(
                            "member_hung",
                            f"{member.name} was still running {END_GRACE:g} s after the "
                            f"{ended} ended (frozen or hung): stopped",
                            self.clock.t,
                        )
                    return None
            else:
                over_since = None
            late = await self.overdue(in_grace=over_since is not None) or await self.unstarted(
                up_at
            )
            if late:
                return late
            await wait_event(change, CHECK_EVERY)
        return "interrupted" if interrupted is not None and interrupted.is_set() else None

    async def _catch_up(self) -> None:
        """After a pause of the launcher itself: until every member whose process is gone
        has been reaped (at most ``CATCH_UP`` seconds), and the stall clock starts again."""
        deadline = time.monotonic() + CATCH_UP
        while time.monotonic() < deadline:
            change = self.changes.next()
            if not [m for m in self.running() if m.handle is not None and m.handle.gone()]:
                break
            await wait_event(change, CATCH_UP_POLL)
        if self.clock.moved_at is not None:
            self.clock.moved_at = time.monotonic()

    async def recorder_caught_up(self, timeout: float | None = None) -> bool:
        """At a normal end: until the recorder has taken everything the run sent (the
        plant's last clock, every finished agent's last estimate, nothing pending), at most
        ``timeout`` seconds (``END_GRACE``). A recorder still working through its backlog is
        not stopped in the middle of it (under load it lags behind a lockstep run). The
        plant's last clock is at the run's end, though a realtime fault clock that waited
        for a fault at the very end reads a little past it."""
        recorder = self.members["recorder/0"]
        finished = [
            m.ident
            for m in self.members.values()
            if m.role == "agent" and m.exit_code == 0 and self._sent_last_estimate(m)
        ]
        deadline = time.monotonic() + (END_GRACE if timeout is None else timeout)
        while recorder.running and time.monotonic() < deadline:
            status = await self.port.status_of("recorder/0", SETTLE_QUERY)
            if (
                isinstance(status, RecorderStatus)
                and status.t >= min(self.clock.t, self.design.duration)
                and status.pending == 0
                and all(status.estimates.get(str(i)) == self.design.events for i in finished)
            ):
                return True
            await asyncio.sleep(CATCH_UP_POLL)  # a status is asked for, never announced
        return not recorder.running

    def _sent_last_estimate(self, agent: Member) -> bool:
        """Whether an agent that exited normally sent its estimate of the run's last event:
        one restarted after the last window opened exits with nothing to do (its last
        status says so; without one, it is taken to have)."""
        from hobs.deploy.member import final_status_file

        try:
            status = json.loads(final_status_file(self.plan.out, "agent", agent.ident).read_text())
            return status["counts"].get("events", 0) > 0 and status["event"] == self.design.events
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return True

    async def overdue(self, in_grace: bool = False) -> str | None:
        """Whether the run is past its end by the clock: ``"deadline"`` in realtime,
        ``"stalled"`` in lockstep (neither the clock nor any agent's iterations moved).
        ``in_grace``: the stream or the agents are done and the others' ``END_GRACE`` is
        running; it ends the run, naming who hung (the deadline would cut it short by as
        long as the last agent took after the end: once in CI, the summary then said
        "deadline" instead of "the plant hung"; and a lockstep run whose stream was over
        was called stalled, with exit status 1, for an agent a fault had stopped)."""
        clock = self.clock
        if self.acting or self.pending_restart:
            return None
        duration = self.design.duration
        if self.mode == "realtime" and clock.wall0 is not None and not in_grace:
            end = clock.wall0 + duration / self.plan.speed + END_GRACE
            if time.time() > end:
                if not self._deadline_caught_up:  # exits may still be on their way in
                    self._deadline_caught_up = True
                    await self._catch_up()
                    return None
                names = ", ".join(m.name for m in self.running()) or "nobody"
                self.warn(
                    "deadline",
                    f"the run was not over {END_GRACE:g} s after its end by the wall clock "
                    f"(still running: {names}): stopped",
                    duration,
                )
                for member in self.running():
                    if member.stopped:  # as at the end of the stream: it could not finish
                        self.warn_stopped(member, "at the deadline", duration)
                return "deadline"
        if self.mode == "lockstep" and clock.moved_at is not None and not in_grace:
            idle = time.monotonic() - clock.moved_at
            if idle > STALL / 2 and await self._iterating():
                return None
            down = self._holders_down()
            if idle > STALL and down and idle <= DOWN_WAIT:
                return None
            if idle > STALL:
                stopped = [m.name for m in self.members.values() if m.running and m.stopped]
                why = f"no progress for {STALL:g} s"
                if down:
                    why = f"{' and '.join(down)} down for {DOWN_WAIT:g} s, not started again"
                if stopped:
                    why += f" ({', '.join(stopped)} stopped)"
                self.warn(
                    "stalled", f"the run stalled at t = {clock.t:.6g} s: {why}; stopped", clock.t
                )
                return "stalled"
        return None

    def _holders_down(self) -> list[str]:
        """The members without which lockstep time stands still (the plant, a hub's router)
        that have exited (killed): a restart brings them back. A frozen one is a stall."""
        names = ["plant/0"] + [n for n in self.members if self._hub_router(n)]
        return [n for n in names if n in self.members and not self.members[n].running]

    def warn_stopped(self, member: Member, when: str, t: float) -> None:
        """``member`` was still stopped by a fault ``when`` the run ended (it is stopped)."""
        self.warn(
            "member_stopped",
            f"{member.name} was still stopped by a fault {when} (no cont came after the stop): "
            "stopped",
            t,
        )

    async def unstarted(self, up_at: float) -> str | None:
        """``"not_started"`` when no clock has come ``START_TIMEOUT`` seconds after every
        member was up (``up_at``), with a warning that says whom the plant waits for."""
        if self.clock.heard or self.acting or self.pending_restart:
            return None
        if time.monotonic() - up_at <= START_TIMEOUT:
            return None
        status = await self.port.status_of("plant/0", SETTLE_QUERY)
        if isinstance(status, PlantStatus) and status.waiting_for:
            why = (
                f"it was waiting for {', '.join(status.waiting_for)}, up as far as the launcher saw"
            )
        elif isinstance(status, PlantStatus):
            why = "it waited for no one"
        else:
            why = "it did not answer"
        self.warn(
            "not_started",
            f"the plant had not started its stream {START_TIMEOUT:g} s after every member "
            f"was up ({why}): stopped",
            0.0,
        )
        return "not_started"

    def signal(self, member: Member, sig: int) -> None:
        if member.running and member.handle is not None:
            member.handle.send_signal(sig)

    # -- faults --------------------------------------------------------------------------
    async def act(self, fault: Fault) -> Acted:
        """Carry out one fault now; says what was done (or why nothing was)."""
        if self.stopping:
            return Acted(False, "the swarm is stopping")
        self.acting += 1
        try:
            return await self._act(fault)
        finally:
            self.acting -= 1
            self.clock.moved_at = time.monotonic()  # a fault that took long is no stall
            self.changes.notify()

    async def _act(self, fault: Fault) -> Acted:
        acted = time.time()
        self.sim_time = max(self.sim_time, self.clock.t)
        if fault.action in ("partition", "heal"):
            groups = [list(g) for g in fault.groups] if fault.groups else None
            self.port.publish(self.keys.network, Partition(groups), t=self.sim_time)
            done = fault.describe()
        elif fault.action == "topology":
            topology = self.members["topology/0"]
            if not topology.running:
                return Acted(False, self._not_running(topology))
            if topology.stopped:
                return Acted(False, f"{topology.name} is stopped")
            if not self.alive.get(topology.name):  # started again, not up yet: wait for it
                await self._token(topology.name, True, RESTART_UP)
            assert fault.command is not None
            reply = await client.send(self.port, fault.command, COMMAND_TIMEOUT)
            if reply is None:
                return Acted(False, f"{topology.name} did not answer")
            # a refusal is the controller's answer, not a failure to carry the fault out
            done = f"{fault.describe()}: {'accepted' if reply.ok else 'refused'}: {reply.message}"
        elif fault.action in ("cut", "restore"):
            try:
                done = await self._pull_cable(fault)
            except HobsError as exc:  # the link is not this machine's to pull
                return Acted(False, str(exc))
        else:
            member = self.members.get(fault.target)
            if member is None:
                return Acted(False, f"no member {fault.target}")
            cuts = fault.action == "restart" or (
                fault.action in ("kill", "stop") and member.running
            )
            if self._hub_router(member.name) and cuts and self.unheard is None:
                self.unheard = []  # from now on nobody hears the launcher until it is back
            if fault.action == "kill":
                if not member.running:
                    return Acted(False, self._not_running(member))
                if member.stopped:
                    self.signal(member, signal.SIGCONT)
                self.signal(member, signal.SIGKILL)
                done = f"kill {member.name} ({member.process})"
            elif fault.action in ("stop", "cont"):
                if not member.running:
                    return Acted(False, self._not_running(member))
                if fault.action == "stop" and member.stopped:  # a second stop would be recorded
                    return Acted(False, f"{member.name} is already stopped")
                self.signal(member, signal.SIGSTOP if fault.action == "stop" else signal.SIGCONT)
                member.stopped = fault.action == "stop"
                done = f"{fault.action} {member.name} ({member.process})"
            else:
                if member.role in ("agent", "recorder"):
                    self.hold_for(member)
                await self._end_for_restart(member)
                await self._start_anew(member)
                done = f"restart {member.name} ({member.process})"
                if member.role == "recorder":  # the old one is gone: whoever answers is new
                    await self._until(f"{member.name} back", self._recorder_answers)
        self.publish_fault(fault, done, acted)
        self.faults_done.append(f"t = {self.sim_time:.6g} s: {done}")
        log.warning("fault at t = %.6g s: %s", self.sim_time, done)
        return Acted(True, done)

    async def _pull_cable(self, fault: Fault) -> str:
        """Take a namespace host's link down (``cut``) or up (``restore``), from the root
        namespace's end, as a pulled cable; what was done. The host is one of the
        deployment's namespace hosts (``faults.check_hosts``); raises ``HobsError``.

        In lockstep the others counted the host's agents dead and went on without them,
        which they cannot catch up with: before the link is back, each is ended, and once
        it is, started again as a newcomer (as a ``restart``), the stream held for it."""
        from hobs.deploy import netns

        name = fault.target.partition("/")[2]
        assert self.plan.deployment is not None
        host = next(h for h in self.plan.deployment.hosts if h.name == name)
        assert host.netns is not None
        on_host = self._on_host(name)
        again = [
            m
            for m in on_host
            if fault.action == "restore" and self.mode == "lockstep" and m.role == "agent"
            if m.running and m.handle is not None
        ]
        for member in again:
            self.hold_for(member)
            await self._end_for_restart(member)
        link = await asyncio.to_thread(netns.root_end, host.netns)
        await asyncio.to_thread(netns.set_link, link, fault.action == "restore")
        for member in on_host:
            member.cut = fault.action == "cut"
        started = []
        for member in again:
            await self._start_anew(member)
            started.append(f"{member.name} started again as a newcomer ({member.process})")
        on = ", ".join(m.name for m in on_host) or "no member"
        return "; ".join([f"{fault.action} the link of {fault.target} ({link}: {on})", *started])

    async def _end_for_restart(self, member: Member) -> None:
        """SIGKILL ``member`` (woken first, if stopped), and wait until it has exited and
        its token is gone, at most ``RESTART_WAIT`` seconds each."""
        if member.running and member.handle is not None:
            self.signal(member, signal.SIGCONT)
            self.signal(member, signal.SIGKILL)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(RESTART_WAIT):
                    await member.handle.wait()
            await self._token(member.name, False, RESTART_WAIT)

    async def _start_anew(self, member: Member) -> None:
        """Start ``member`` as a new process; a fault is under way until it is up."""
        await self.spawn(member)
        self.plan.register()
        self._keep(self._coming_up(member))

    async def _coming_up(self, member: Member) -> None:
        """Until a restarted member is up, a fault is under way (``acting``): a lockstep
        swarm waiting for its new topology controller is not stalled meanwhile."""
        self.acting += 1
        try:
            if not await self._token(member.name, True, RESTART_UP):
                log.warning("%s: not up within %g s of its restart", member.name, RESTART_UP)
        finally:
            self.acting -= 1
            self.clock.moved_at = time.monotonic()
            self.changes.notify()

    async def _token(self, name: str, alive: bool, timeout: float) -> bool:
        """Until ``name``'s liveliness token is ``alive`` (or gone) as the launcher sees it,
        at most ``timeout`` seconds; returns whether it is."""
        deadline = time.monotonic() + timeout
        while bool(self.alive.get(name)) is not alive:
            left = deadline - time.monotonic()
            if left <= 0 or self.stopping:
                return False
            await wait_event(self.changes.next(), left)
        return True

    @staticmethod
    def _recorder_answers(status: dict[str, ProcessStatus]) -> str | None:
        """The recorder is there to record what comes next (this fault's own record too)."""
        return (
            None if isinstance(status.get("recorder/0"), RecorderStatus) else "it does not answer"
        )

    def _recorder_has(self, k: int) -> Callable[[dict[str, ProcessStatus]], str | None]:
        """Lockstep, the swarm at rest at sample ``k``: what the recorder still has to
        write of what was sent before (a killed recorder loses its batch in flight, and a
        lockstep run sends a lot in a tenth of a second)."""
        h = self.design.h

        def missing(status: dict[str, ProcessStatus]) -> str | None:
            rec = status.get("recorder/0")
            if not isinstance(rec, RecorderStatus):
                return "it does not answer"
            if rec.pending:
                return f"{rec.pending} rows are still to be written"
            if rec.t < (k - 1) * h - h / 2:
                return f"it has heard the plant up to t = {rec.t:.6g} s"
            for m in self._live_agents():
                s = _agent(status, m.name)
                if s is None or not s.counts.get("events"):
                    continue
                sent = s.event if s.finished else s.event - 1
                if rec.estimates.get(str(s.id), 0) < sent:
                    return f"it lacks {m.name}'s estimate of event {sent}"
            return None

        return missing

    @staticmethod
    def _not_running(member: Member) -> str:
        if member.exit_code == 0:
            return f"{member.name} had done its work and exited"
        return f"{member.name} is not running"

    def publish_fault(self, fault: Fault, detail: str, wall: float) -> None:
        """``FaultRecord`` on ``fault`` at the fault's simulated time (for the recording);
        kept until the recorder is heard again while a hub is down."""
        record = FaultRecord(fault.action, fault.target, detail, wall, self.sim_time)
        self.fault_records.append(record)
        if self.unheard is not None:
            self.unheard.append(record)
            if fault.action == "cont":
                self._hub_back()  # stopped for less than the lease: the links held
            return
        self.port.publish(self.keys.fault, record, t=self.sim_time)

    def _hub_router(self, name: str) -> bool:
        """Whether ``name`` is the router of a hub: every member's only link."""
        return name == "router/0" and self.plan.links == "hub" and self.plan.deployment is None

    def _hub_back(self) -> None:
        """Send the fault records made while the hub was down, once its router runs and the
        recorder is heard through it."""
        router = self.members.get("router/0")
        if self.unheard is None or router is None or not router.running or router.stopped:
            return
        if not self.alive.get("recorder/0"):
            return
        for record in self.unheard:
            self.port.publish(self.keys.fault, record, t=record.t or 0.0)
        self.unheard = None

    def on_fault_query(self, request: Request) -> None:
        """Every fault done so far and every token seen coming or going, one reply each: a
        recorder started again records what it was not there to hear (its own kill and end,
        at least)."""
        for record in [*self.fault_records, *self.membership_seen]:
            request.reply(self.keys.fault, record)

    async def statuses(self) -> dict[str, ProcessStatus]:
        return await self.port.statuses(timeout=SETTLE_QUERY)

    async def _iterating(self) -> bool:
        """Whether some agent iterated since the last look (a slow lockstep run is no stall)."""
        done = {
            n: s.counts.get("iterations", 0)
            for n, s in (await self.statuses()).items()
            if isinstance(s, AgentStatus)
        }
        moved = bool(self._iterations) and done != self._iterations
        self._iterations = done
        if moved:
            self.clock.moved_at = time.monotonic()
        return moved

    def sample_of(self, t: float) -> int:
        return round(t / self.design.h)

    def plant_streaming(self) -> bool:
        plant = self.members["plant/0"]
        return plant.running and not plant.stopped

    def _standstill(self) -> tuple[str, ...]:
        """The members without which lockstep time stands still: the plant, and the router
        of a hub (every member's only link: the plant hears nobody without it)."""
        hub = self.plan.links == "hub" and self.plan.deployment is None
        return ("plant/0", "router/0") if hub else ("plant/0",)

    def _brings_back(self, fault: Fault) -> bool:
        """Whether ``fault`` restarts or continues a member of ``_standstill``."""
        return fault.target in self._standstill() and fault.action in ("restart", "cont")

    def _moving(self) -> bool:
        """Whether lockstep time can move: every member of ``_standstill`` runs."""
        return all(
            self.members[name].running and not self.members[name].stopped
            for name in self._standstill()
        )

    def warn_insecure(self) -> None:
        """Say in the summary that the swarm was open (``--insecure``): its numbers are only
        as trustworthy as everyone who could reach its ports."""
        if not self.plan.secure:
            self.warn(
                "insecure",
                "the swarm ran with --insecure: plain TCP, no authentication and no access "
                "control; anyone who could reach its ports could read everything (the true "
                "state too) and send anything",
                0.0,
            )

    def warn_network_faults(self) -> None:
        """Say in the summary that injected network faults shaped the numbers (``--drop 1.0``
        gave a final error of 1.0 and no word: the run looked like any other)."""
        net = self.plan.network
        parts = [
            f"{name} {net[name]:g}" + (" s" if name in ("delay", "jitter") else "")
            for name in ("drop", "delay", "jitter", "duplicate", "reorder")
            if net.get(name)
        ]
        links = net.get("links") or []
        if links:
            parts.append(f"{len(links)} link{'s' if len(links) > 1 else ''} of their own")
        if parts:
            self.warn(
                "network_faults",
                f"network faults were injected on what the members receive ({', '.join(parts)}): "
                "the numbers are those of that network, not the simulator's",
                0.0,
            )

    async def run_faults(self, faults: list[Fault]) -> None:
        """Each fault when simulated time (``self.clock``) reaches its ``at``.

        In lockstep the plant stands still at each fault's sample (``--hold-at``); the
        launcher waits until every agent is quiescent there, carries out the faults of that
        instant, waits until their effects are seen by everyone who must see them, and
        releases the stream: the faults find, and leave, the same state in every run. Time
        stands still while the plant (or a hub's router) is down or stopped, so a fault that
        restarts or continues it happens at once."""
        clock = self.clock
        end = self.design.duration
        for fault in faults:
            if fault.at > end and fault.action != "heal":  # the partition lasts to the end
                message = (
                    f"{fault.describe()} at t = {fault.at:g} s comes after the run's end "
                    f"(t = {end:g} s): not injected"
                )
                self.warn("fault_after_end", message, fault.at)
                log.warning("%s", message)
        pending = sorted((f for f in faults if f.at <= end), key=lambda f: f.at)
        while pending:
            k = self.sample_of(pending[0].at)
            batch = [f for f in pending if self.sample_of(f.at) == k]
            self.pending_restart = any(
                f.target == "plant/0" and f.action == "restart" for f in pending
            )
            early = None
            while not self._reached(batch[0].at, k):
                if self.mode == "lockstep" and not self._moving():
                    early = next((f for f in pending if self._brings_back(f)), None)
                    if early is not None:
                        break
                await clock.until(batch[0].at)
            if early is not None:
                # time stands still while the plant (or a hub's router) is down: what
                # brings it back is done now, and the faults before it keep their times,
                # which come after it
                batch, k = [early], self.sample_of(early.at)
                pending.remove(early)
            else:
                pending = pending[len(batch) :]
            held = self.mode == "lockstep" and self.plant_streaming() and clock.k == k
            if held:
                await self.quiesce(k)
                if (
                    any(f.target == "recorder/0" for f in batch)
                    and self.members["recorder/0"].running
                ):
                    await self._until("the recording up to the fault", self._recorder_has(k))
            for fault in batch:
                self.sim_time = fault.at if held else max(self.sim_time, clock.t)
                seen_dead = await self.seen_dead(fault.target) if held else False
                acted = await self.act(fault)
                if not acted.ok:
                    message = f"{fault.describe()} at t = {fault.at:g} s was not carried out: {acted.detail}"
                    self.warn("fault_not_done", message, fault.at)
                    log.warning("%s", message)
                elif held:
                    await self.settle(fault, seen_dead)
            if self.mode == "lockstep":
                self.release(k)  # also a hold not reached yet, for a fault done early
            self.pending_restart = False
            self.changes.notify()

    def _reached(self, at: float, k: int) -> bool:
        """Whether simulated time has come to a fault at ``at`` (sample ``k``). Never before
        the plant's stream has started: until then the plant waits for every member, and
        one killed at t = 0 before the plant had seen it would be waited for to the end."""
        clock = self.clock
        if not clock.heard:
            return False
        return clock.k >= k if self.mode == "lockstep" else clock.t >= at

    def release(self, k: int) -> None:
        """Lockstep: the plant's hold before sample ``k`` is over."""
        self.released.append(k)
        self.port.publish(self.keys.hold, Release(k), t=self.sim_time)

    def _on_host(self, host: str) -> list[Member]:
        return [m for m in self.members.values() if m.host == host]

    def _live_agents(self, but: str | None = None) -> list[Member]:
        return [m for m in self.running("agent") if not (m.stopped or m.cut) and m.name != but]

    def _topology_live(self) -> bool:
        topo = self.members["topology/0"]
        return topo.running and not topo.stopped

    async def _until(
        self, what: str, missing: Callable[[dict[str, ProcessStatus]], str | None]
    ) -> None:
        """Ask every status until ``missing`` finds nothing missing (at most
        ``SETTLE_TIMEOUT`` s; then say what still was)."""
        deadline = time.monotonic() + SETTLE_TIMEOUT
        while True:
            why = missing(await self.statuses())
            if why is None:
                return
            if time.monotonic() > deadline:
                log.warning("%s: not seen within %g s (%s); going on", what, SETTLE_TIMEOUT, why)
                return
            await asyncio.sleep(SETTLE_POLL)

    async def quiesce(self, k: int) -> None:
        """Until every live agent can do nothing more without sample ``k``, and the topology
        controller has seen the clock there."""
        t = k * self.design.h

        def missing(status: dict[str, ProcessStatus]) -> str | None:
            for m in self._live_agents():
                s = status.get(m.name)
                if not isinstance(s, AgentStatus):
                    return f"{m.name} does not answer"
                if not (s.finished or not s.started_run or s.quiescent_at == k):
                    return f"{m.name} is at event {s.event}, iteration {s.iteration}"
            if self._topology_live():
                s = status.get("topology/0")
                if not isinstance(s, TopologyStatus) or s.t < t - self.design.h / 2:
                    return "the topology controller has not seen the clock"
            return None

        await self._until(f"the swarm at rest at t = {t:.6g} s", missing)

    async def seen_dead(self, name: str) -> bool:
        """Whether every live agent but ``name`` sees ``name`` dead."""
        status = await self.statuses()
        views = [_agent(status, m.name) for m in self._live_agents(but=name)]
        # an agent started after ``name`` was gone has never seen it: dead to it too
        return bool(views) and all(v is not None and not v.alive.get(name) for v in views)

    def _seen(self, name: str, alive: bool) -> Callable[[dict[str, ProcessStatus]], str | None]:
        """What is still missing before everyone sees ``name`` alive (or dead); a newcomer
        must also wait for its first samples, know where the stream is, see everyone and
        have the current graph."""
        role, _, ident = name.partition("/")

        def missing(status: dict[str, ProcessStatus]) -> str | None:
            for m in self._live_agents(but=name):
                s = _agent(status, m.name)
                if s is None or bool(s.alive.get(name)) is not alive:
                    return f"{m.name} does not see it {'alive' if alive else 'dead'}"
            topo = status.get("topology/0")
            if role == "agent" and self.members["topology/0"].running:
                seen = isinstance(topo, TopologyStatus) and int(ident) in topo.alive
                if seen is not alive:
                    return "the topology controller does not see it"
            if role == "topology" and alive:
                if not isinstance(topo, TopologyStatus):
                    return "it does not answer"
                if topo.t < self.clock.t - self.design.h / 2:
                    return f"it has caught up to t = {topo.t:.6g} s only"
            if not (alive and role == "agent"):
                return None
            s = _agent(status, name)
            if s is None:
                return "it does not answer"
            if s.started_run:
                return "it has started already"
            if s.awaiting_plant:
                return "it does not know where the stream is yet"
            graph = topo.graph_version if isinstance(topo, TopologyStatus) else None
            latest = s.graph_latest
            if graph is not None and (latest is None or latest < graph):
                return f"it has graph version {latest}, not {graph}"
            for other in [m.name for m in self._live_agents(but=name)] + ["plant/0"]:
                if not s.alive.get(other):
                    return f"it does not see {other}"
            return None

        return missing

    async def settle(self, fault: Fault, was_dead: bool) -> None:
        """Until what ``fault`` changed is seen by everyone whose next step depends on it."""
        name, action = fault.target, fault.action
        role = name.split("/")[0]
        if role in ("agent", "topology") and action in ("kill", "stop"):
            # a stopped member is dead once its lease runs out: held until then, as a
            # killed one, it dies at the fault's instant in every run (its listeners would
            # wait for it anyway, but a partition may leave nobody waiting, and time went on
            # for a lease's worth of wall time first)
            await self._until(f"{name} dead", self._seen(name, False))
        elif role in ("agent", "topology") and (
            action == "restart" or (action == "cont" and was_dead)
        ):
            await self._until(f"{name} back", self._seen(name, True))
        elif action in ("cut", "restore"):  # held as a stop, and as a restart
            alive = action == "restore"
            for m in self._on_host(name.partition("/")[2]):
                if m.role == "agent" and m.running:
                    await self._until(
                        f"{m.name} {'back' if alive else 'dead'}", self._seen(m.name, alive)
                    )
        elif action in ("partition", "heal"):
            groups = None if fault.groups is None else [sorted(g) for g in fault.groups]

            def missing(status: dict[str, ProcessStatus]) -> str | None:
                for m in self._live_agents():
                    s = _agent(status, m.name)
                    if s is None or s.partition != groups:
                        return f"{m.name} has not applied it"
                return None

            await self._until(fault.describe(), missing)

    # -- stopping ------------------------------------------------------------------------
    async def stop(self, grace: float = STOP_GRACE) -> None:
        """SIGCONT and SIGTERM everyone (a member may have been stopped from outside too),
        then SIGKILL whoever is still there after ``grace`` seconds. Idempotent."""
        first = not self.stopping
        self.stopping = True
        self.phase = "stopping"
        for member in self.running():
            self.signal(member, signal.SIGCONT)
            member.stopped_at_end, member.stopped = member.stopped, False
            self.signal(member, signal.SIGTERM)
        deadline = time.monotonic() + grace
        while True:
            change = self.changes.next()
            left = deadline - time.monotonic()
            if not self.running() or left <= 0:
                break
            await wait_event(change, left)
        for member in self.running():
            self.signal(member, signal.SIGKILL)
        for member in self.members.values():
            if member.handle is not None:
                with contextlib.suppress(ProcessLookupError):
                    member.exit_code = await member.handle.wait()  # its reaper may come later
        if first:
            self.spawner.close()
            for problem in await asyncio.to_thread(self.plan.collect):
                log.warning("%s", problem)
            registry.unregister(self.plan.swarm, os.getpid())


def _gone(pid: int | None) -> bool:
    """Whether process ``pid`` has exited (it is gone, or a zombie not reaped yet)."""
    if pid is None:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return True


def _agent(status: dict[str, ProcessStatus], name: str) -> AgentStatus | None:
    s = status.get(name)
    return s if isinstance(s, AgentStatus) else None


class FaultClock:
    """Simulated time as the launcher sees it: the plant's clock, and in realtime the wall
    clock once the start is known (so faults keep their times while the plant is down)."""

    def __init__(self, mode: str, speed: float) -> None:
        self.mode, self.speed = mode, speed
        self._t = 0.0
        self.k = 0
        """The plant's sample index (lockstep faults are placed by sample)."""
        self.wall0: float | None = None
        self.moved_at: float | None = None
        """When (monotonic) simulated time last moved."""
        self.heard = False
        """Whether a clock of the plant's has come: its stream has started."""
        self._changed = asyncio.Event()

    @property
    def t(self) -> float:
        """Simulated time now: in realtime the wall clock's (times ``speed``) from the plant's
        start, whatever the plant does since (a fault on a stopped or dead plant happens at
        the time it happens, not at the plant's last clock); in lockstep the plant's."""
        if self.mode == "realtime" and self.wall0 is not None:
            return max(self._t, (time.time() - self.wall0) * self.speed)
        return self._t

    def on_clock(self, t: float, wall0: float, k: int = 0) -> None:
        self.heard = True
        if t > self._t or self.moved_at is None:
            self.moved_at = time.monotonic()
        self._t = max(self._t, t)
        self.k = max(self.k, k)
        if self.mode == "realtime" and wall0:
            self.wall0 = wall0
        self._changed.set()

    def poke(self) -> None:
        self._changed.set()

    async def until(self, at: float) -> None:
        """Wait for the next clock message, or in realtime until ``at`` by the wall clock."""
        self._changed.clear()
        timeout = None
        if self.wall0 is not None:
            timeout = max(0.0, self.wall0 + at / self.speed - time.time())
        await wait_event(self._changed, timeout)
