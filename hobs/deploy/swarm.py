"""``hobs swarm up``: start the recorder, the topology controller, the agents and the plant as
separate OS processes on this machine, watch them, inject faults, and stop them all.

Each process listens on its own free port on 127.0.0.1 and connects to the processes started
before it (gossip completes the mesh), so two swarms never share a port. Children run in
their own session (a Ctrl-C reaches only the launcher, which then stops them in order) and
ask the kernel to SIGTERM them if the launcher dies; a guardian process ends those that
cannot act on it (stopped ones), so none is left behind. Stopping is SIGCONT and SIGTERM to
all, then SIGKILL to any still alive after the grace period. The run is over when the plant
and every agent are done, or by the deadlines of ``wait_finished``, whatever is frozen.

The launcher also carries out faults, scripted or asked for over ``control/launcher``:
kill (SIGKILL), stop and cont (SIGSTOP, SIGCONT), restart (kill if alive, then start again
on a fresh port), and network partitions; each is published on ``fault`` for the recording.
In lockstep a scripted fault acts at its sample exactly (``run_faults``). An agent that
exits with ``EXIT_REJOIN`` (it was cut off) is started again at once.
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from hobs.core.design import Design
from hobs.deploy import registry
from hobs.deploy.faults import Fault
from hobs.deploy.guardian import Guardian
from hobs.deploy.runtime import EXIT_REJOIN, cache_design, resume_file
from hobs.files import write_atomic
from hobs.node import session
from hobs.protocol import codec
from hobs.protocol.keys import Keys

log = logging.getLogger("hobs")

STOP_GRACE = 1.5
"""Seconds between SIGTERM and SIGKILL when stopping (the whole stop stays within 2 s)."""
END_GRACE = 5.0
"""Seconds agents may go on after the plant's stream has ended, and the plant after every
agent has (a plant that has not ended by then is frozen or hung)."""
STALL = 5.0
"""Lockstep: wall seconds without progress of the plant's clock (and no fault being carried
out) after which the run is over: something is frozen that the lease did not catch."""
CHECK_EVERY = 0.5
"""Wall seconds between looks at the end conditions that are about time (deadlines, stalls)."""
SETTLE_QUERY = 0.3
SETTLE_POLL = 0.01
SETTLE_TIMEOUT = 5.0
"""Lockstep: wall seconds the launcher waits at most for the swarm to come to rest before a
scripted fault, or to see its effect after it (then it goes on, and logs a warning)."""
COMMANDS = {"recorder": "record", "topology": "topology", "agent": "agent", "plant": "plant"}


@dataclass
class Member:
    role: str
    ident: int
    endpoint: str
    log: Path
    process: asyncio.subprocess.Process | None = None
    exit_code: int | None = None
    starts: int = 0
    stopped: bool = False
    """SIGSTOPped (frozen) right now."""

    @property
    def name(self) -> str:
        return f"{self.role}/{self.ident}"

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.returncode is None


@dataclass
class Swarm:
    config: Path
    design: Design
    swarm: str
    mode: str
    speed: float
    out: Path
    network: dict[str, Any] = field(default_factory=dict)
    members: dict[str, Member] = field(default_factory=dict)
    exited: asyncio.Event = field(default_factory=asyncio.Event)
    reapers: set[asyncio.Task] = field(default_factory=set)
    launcher_endpoint: str = ""
    link: Any = None
    """The launcher's own Zenoh link, once it has joined (to publish faults)."""
    sim_time: float = 0.0
    faults_done: list[str] = field(default_factory=list)
    pending_restart: bool = False
    """A scripted restart of the plant is due: the run is not over while it is down."""
    clock: Any = None
    """The ``FaultClock``: simulated time for scripted faults and for what is recorded of
    every fault."""
    guardian: Guardian | None = None
    acting: int = 0
    """Faults being carried out right now (the clock may stand still meanwhile)."""
    warnings: list[dict[str, Any]] = field(default_factory=list)
    """What the launcher saw that makes the run's numbers mean less than they seem."""
    scripted: list[Fault] = field(default_factory=list)
    _iterations: dict[str, int] = field(default_factory=dict)
    stopping: bool = False
    released: list[int] = field(default_factory=list)
    """Lockstep: the scripted holds released so far (in the launcher's status)."""

    @property
    def endpoints(self) -> list[str]:
        return [m.endpoint for m in self.members.values()]

    @property
    def keys(self) -> Keys:
        return Keys(self.swarm)

    def prepare(self) -> None:
        """Lay out the run directory and every member."""
        out = self.out
        (out / "logs").mkdir(parents=True, exist_ok=True)
        for stale in ("recording.db", "recording.db-wal", "recording.db-shm", "summary.json"):
            (out / stale).unlink(missing_ok=True)
        (out / "config.toml").write_text(self.config.read_text())
        cache_design(self.design, out / "design.pkl")
        roles = (
            [("recorder", 0), ("topology", 0)]
            + [("agent", a.id) for a in self.design.agents]
            + [("plant", 0)]
        )
        ports = session.free_ports(len(roles) + 1)
        self.launcher_endpoint = session.endpoint(ports[-1])
        for (role, ident), port in zip(roles, ports, strict=False):
            self.members[f"{role}/{ident}"] = Member(
                role, ident, session.endpoint(port), out / "logs" / f"{role}-{ident}.log"
            )

    def argv(self, member: Member) -> list[str]:
        """The command line of ``member``: it connects to every member listed before it (at
        first start) or to all the others (when it comes back)."""
        out = self.out
        argv = [
            sys.executable,
            "-m",
            "hobs",
            COMMANDS[member.role],
            str(out / "config.toml"),
            "--swarm",
            self.swarm,
            "--mode",
            self.mode,
            "--speed",
            repr(self.speed),
            "--listen",
            member.endpoint,
            "--design",
            str(out / "design.pkl"),
            "--parent",
            str(os.getpid()),
        ]
        names = list(self.members)
        others = (
            names[: names.index(member.name)]
            if member.starts == 0
            else [n for n in names if n != member.name]
        )
        for other in [self.members[n].endpoint for n in others] or [member.endpoint]:
            argv += ["--connect", other]
        if member.role == "agent":
            argv += ["--id", str(member.ident), "--network", json.dumps(self.network)]
            carried = self.out / resume_file(member.ident)
            if member.starts > 0 and self.mode == "realtime" and carried.exists():
                argv += ["--resume", str(carried)]
        elif member.role == "recorder":
            argv += ["--out", str(out)]
        elif member.role == "plant":
            if member.starts == 0:
                argv += ["--expect-recorder"]
            holds = self.holds(None if member.starts == 0 else self.clock.t)
            if holds:
                argv += ["--hold-at", ",".join(repr(t) for t in holds)]
        return argv

    async def start(self) -> None:
        self.guardian = Guardian()
        for member in self.members.values():
            await self.spawn(member)
        self.register()

    def warn(self, kind: str, message: str, t: float | None = None) -> None:
        """Note for the summary (printed with it at the end of the run)."""
        self.warnings.append({"kind": kind, "t": t, "message": message})
        log.debug("%s", message)

    async def spawn(self, member: Member) -> None:
        if member.starts:
            member.endpoint = session.endpoint(session.free_ports(1)[0])
        argv = self.argv(member)
        with open(member.log, "ab" if member.starts else "wb") as logf:
            member.process = await asyncio.create_subprocess_exec(
                *argv,
                stdout=logf,
                stderr=asyncio.subprocess.STDOUT,
                start_new_session=True,
                stdin=asyncio.subprocess.DEVNULL,
            )
        member.starts += 1
        member.exit_code = None
        member.stopped = False
        if self.guardian is not None:
            self.guardian.add(member.process.pid)
        reaper = asyncio.ensure_future(self._reap(member, member.process))
        self.reapers.add(reaper)
        reaper.add_done_callback(self.reapers.discard)

    async def _reap(self, member: Member, process: asyncio.subprocess.Process) -> None:
        code = await process.wait()
        if self.guardian is not None:
            self.guardian.remove(process.pid)
        if member.process is process:
            member.exit_code = code
            if code == EXIT_REJOIN and member.role == "agent" and not self.stopping:
                task = asyncio.ensure_future(self._start_again(member))
                self.reapers.add(task)
                task.add_done_callback(self.reapers.discard)
        self.exited.set()
        if self.clock is not None:
            self.clock.poke()  # a fault may wait for this (a restart of the plant in lockstep)

    def hold_for(self, member: Member) -> None:
        """Lockstep: the plant holds its stream until ``member``, starting again, is alive."""
        if self.mode == "lockstep" and self.link is not None:
            self.link.put(
                self.keys.hold, msgpack.packb({"hold_for": member.name}, use_bin_type=True)
            )

    async def _start_again(self, member: Member) -> None:
        """A member that was cut off exited for this: it joins again as a new process."""
        self.acting += 1
        try:
            self.hold_for(member)
            await self.spawn(member)
            self.register()
            t = self.clock.t if self.clock is not None else 0.0
            done = f"start {member.name} again: it was cut off (pid {member.pid})"
            self.publish_fault(Fault(t, "rejoin", member.name), done, time.time())
            self.faults_done.append(f"t = {t:.6g} s: {done}")
        finally:
            self.acting -= 1
            self.exited.set()

    def register(self) -> None:
        registry.register(
            self.swarm,
            {
                "swarm": self.swarm,
                "pid": os.getpid(),
                "endpoints": self.endpoints,
                "members": {name: m.endpoint for name, m in self.members.items()}
                | {"launcher": self.launcher_endpoint},
                "pids": {name: m.pid for name, m in self.members.items()},
                "run": str(self.out.resolve()),
                "config": str((self.out / "config.toml").resolve()),
                "design": str((self.out / "design.pkl").resolve()),
                "mode": self.mode,
                "speed": self.speed,
                "started": time.time(),
            },
        )

    def running(self, role: str | None = None) -> list[Member]:
        return [m for m in self.members.values() if m.running and (role is None or m.role == role)]

    def failed_early(self) -> list[Member]:
        return [
            m
            for m in self.members.values()
            if m.starts == 1 and m.exit_code not in (None, 0, -9, EXIT_REJOIN)
        ]

    async def wait_finished(self) -> str | None:
        """Until the run is over; returns why it ended before its end (None: it did not).

        Once the plant has streamed everything, agents still running get ``END_GRACE``
        seconds (one restarted too late to join has nothing left to do); once every agent is
        done, so does the plant. In realtime the run is over ``END_GRACE`` after its end by
        the wall clock whatever is frozen; in lockstep, after ``STALL`` seconds without
        progress. A recorder that cannot write ends the run (it exits with
        ``EXIT_CANNOT_WRITE``)."""
        from hobs.recorder.process import EXIT_CANNOT_WRITE

        over_since: float | None = None
        while self.running("plant") or self.running("agent") or self.pending_restart:
            recorder = self.members["recorder/0"]
            if recorder.exit_code == EXIT_CANNOT_WRITE and not recorder.running:
                return "cannot_write"
            plant = self.members["plant/0"]
            streamed = not plant.running and plant.exit_code == 0
            agents_done = not self.running("agent")
            now = time.monotonic()
            if (streamed or agents_done) and not self.pending_restart and not self.acting:
                over_since = over_since or now
                if now - over_since >= END_GRACE:
                    for member in self.running("agent") + self.running("plant"):
                        self.warn(
                            "member_hung",
                            f"{member.name} was still running {END_GRACE:g} s after the "
                            f"{'stream' if streamed else 'last agent'} ended (frozen or "
                            "hung): stopped",
                            self.clock.t if self.clock else None,
                        )
                    return None
            else:
                over_since = None
            late = await self.overdue()
            if late:
                return late
            self.exited.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.exited.wait(), CHECK_EVERY)
        return None

    async def overdue(self) -> str | None:
        """Whether the run is past its end by the clock: ``"deadline"`` in realtime,
        ``"stalled"`` in lockstep (neither the clock nor any agent's iterations moved)."""
        clock = self.clock
        if clock is None or self.acting or self.pending_restart:
            return None
        duration = self.design.duration
        if self.mode == "realtime" and clock.wall0 is not None:
            end = clock.wall0 + duration / self.speed + END_GRACE
            if time.time() > end:
                names = ", ".join(m.name for m in self.running()) or "nobody"
                self.warn(
                    "deadline",
                    f"the run was not over {END_GRACE:g} s after its end by the wall clock "
                    f"(still running: {names}): stopped",
                    duration,
                )
                return "deadline"
        if self.mode == "lockstep" and clock.moved_at is not None:
            idle = time.monotonic() - clock.moved_at
            if idle > STALL / 2 and await self._iterating():
                return None
            if idle > STALL:
                stopped = [m.name for m in self.members.values() if m.running and m.stopped]
                self.warn(
                    "stalled",
                    f"the run stalled at t = {clock.t:.6g} s: no progress for {STALL:g} s"
                    + (f" ({', '.join(stopped)} stopped)" if stopped else "")
                    + "; stopped",
                    clock.t,
                )
                return "stalled"
        return None

    def signal(self, member: Member, sig: int) -> None:
        if member.running:
            with contextlib.suppress(ProcessLookupError):
                os.kill(member.process.pid, sig)

    # -- faults --------------------------------------------------------------------------
    async def act(self, fault: Fault) -> str:
        """Carry out one fault now; returns what was done (or why nothing was)."""
        self.acting += 1
        try:
            return await self._act(fault)
        finally:
            self.acting -= 1
            if self.clock is not None:
                self.clock.moved_at = time.monotonic()  # a fault that took long is no stall

    async def _act(self, fault: Fault) -> str:
        acted = time.time()
        if self.clock is not None:
            self.sim_time = max(self.sim_time, self.clock.t)
        if fault.action in ("partition", "heal"):
            groups = [list(g) for g in fault.groups] if fault.groups else None
            if self.link is not None:
                self.link.put(
                    self.keys.network, msgpack.packb({"groups": groups}, use_bin_type=True)
                )
            done = fault.describe()
        else:
            member = self.members.get(fault.target)
            if member is None:
                return f"no member {fault.target}"
            if fault.action == "kill":
                if not member.running:
                    return f"{member.name} is not running"
                if member.stopped:
                    self.signal(member, signal.SIGCONT)
                self.signal(member, signal.SIGKILL)
                done = f"kill {member.name} (pid {member.pid})"
            elif fault.action in ("stop", "cont"):
                if not member.running:
                    return f"{member.name} is not running"
                self.signal(member, signal.SIGSTOP if fault.action == "stop" else signal.SIGCONT)
                member.stopped = fault.action == "stop"
                done = f"{fault.action} {member.name} (pid {member.pid})"
            else:
                if member.role == "agent":
                    self.hold_for(member)
                if member.running:
                    self.signal(member, signal.SIGCONT)
                    self.signal(member, signal.SIGKILL)
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(member.process.wait(), 2.0)
                await self.spawn(member)
                self.register()
                done = f"restart {member.name} (pid {member.pid})"
        self.publish_fault(fault, done, acted)
        self.faults_done.append(f"t = {self.sim_time:.6g} s: {done}")
        log.warning("fault at t = %.6g s: %s", self.sim_time, done)
        return done

    def publish_fault(self, fault: Fault, detail: str, wall: float) -> None:
        if self.link is None:
            return
        payload = codec.encode(
            "fault",
            self.swarm,
            "launcher/0",
            self.sim_time,
            action=fault.action,
            target=fault.target,
            detail=detail,
            wall=wall,
        )
        self.link.put(self.keys.fault, payload)

    async def _iterating(self) -> bool:
        """Whether some agent iterated since the last look (a slow lockstep run is no stall)."""
        status = await self._statuses()
        done = {
            n: s.get("counts", {}).get("iterations", 0)
            for n, s in status.items()
            if n.startswith("agent/")
        }
        moved = bool(self._iterations) and done != self._iterations
        self._iterations = done
        if moved:
            self.clock.moved_at = time.monotonic()
        return moved

    def sample_of(self, t: float) -> int:
        return round(t / self.design.h)

    def holds(self, after: float | None = None) -> list[float]:
        """Lockstep: the times the plant stops at for scripted faults (those after
        ``after`` for a plant that starts again)."""
        if self.mode != "lockstep":
            return []
        times = {f.at for f in self.scripted if f.at <= self.design.duration}
        return sorted(t for t in times if after is None or t > after)

    def plant_streaming(self) -> bool:
        plant = self.members["plant/0"]
        return plant.running and not plant.stopped

    async def run_faults(self, faults: list[Fault]) -> None:
        """Each fault when simulated time (``self.clock``) reaches its ``at``.

        In lockstep the plant stands still at each fault's sample (``--hold-at``); the
        launcher waits until every agent is quiescent there, carries out the faults of that
        instant, waits until their effects are seen by everyone who must see them, and
        releases the stream: the faults find, and leave, the same state in every run. Time
        stands still while the plant is down or stopped, so a fault that restarts or
        continues it happens at once."""
        clock = self.clock
        pending = sorted(faults, key=lambda f: f.at)
        while pending:
            k = self.sample_of(pending[0].at)
            batch = [f for f in pending if self.sample_of(f.at) == k]
            pending = pending[len(batch) :]
            on_plant = any(f.target == "plant/0" and f.action in ("restart", "cont") for f in batch)
            self.pending_restart = any(
                f.target == "plant/0" and f.action == "restart" for f in batch
            )
            while not self._reached(batch[0].at, k):
                if on_plant and self.mode == "lockstep" and not self.plant_streaming():
                    break
                await clock.until(batch[0].at)
            held = self.mode == "lockstep" and self.plant_streaming() and clock.k == k
            if held:
                await self.quiesce(k)
            for fault in batch:
                self.sim_time = fault.at if held else max(self.sim_time, clock.t)
                seen_dead = await self.seen_dead(fault.target) if held else False
                await self.act(fault)
                if held:
                    await self.settle(fault, seen_dead)
            if self.mode == "lockstep":
                self.release(k)  # also a hold not reached yet, for a fault done early
            self.pending_restart = False
            self.exited.set()

    def _reached(self, at: float, k: int) -> bool:
        clock = self.clock
        return clock.k >= k if self.mode == "lockstep" else clock.t >= at

    def release(self, k: int) -> None:
        self.released.append(k)
        if self.link is not None:
            self.link.put(self.keys.hold, msgpack.packb({"release": k}, use_bin_type=True))

    async def _statuses(self) -> dict[str, dict[str, Any]]:
        from hobs.deploy.monitor import statuses

        if self.link is None:
            return {}
        return await statuses(self.link, self.keys, SETTLE_QUERY)

    def _live_agents(self, but: str | None = None) -> list[Member]:
        return [m for m in self.running("agent") if not m.stopped and m.name != but]

    async def _until(
        self, what: str, missing: Callable[[dict[str, dict[str, Any]]], str | None]
    ) -> None:
        """Ask every status until ``missing`` finds nothing missing (at most
        ``SETTLE_TIMEOUT`` s; then say what still was)."""
        deadline = time.monotonic() + SETTLE_TIMEOUT
        while True:
            why = missing(await self._statuses())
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

        def missing(status: dict[str, dict[str, Any]]) -> str | None:
            for m in self._live_agents():
                s = status.get(m.name)
                if s is None:
                    return f"{m.name} does not answer"
                if not (
                    s.get("finished") or not s.get("started", True) or s.get("quiescent_at") == k
                ):
                    return f"{m.name} is at event {s.get('event')}, iteration {s.get('iteration')}"
            topo = self.members["topology/0"]
            if topo.running and not topo.stopped:
                s = status.get("topology/0")
                if s is None or s.get("t", -1.0) < t - self.design.h / 2:
                    return "the topology controller has not seen the clock"
            return None

        await self._until(f"the swarm at rest at t = {t:.6g} s", missing)

    async def seen_dead(self, name: str) -> bool:
        """Whether every live agent but ``name`` sees ``name`` dead."""
        status = await self._statuses()
        others = self._live_agents(but=name)
        return bool(others) and all(
            status.get(m.name, {}).get("alive", {}).get(name) is False for m in others
        )

    def _seen(self, name: str, alive: bool) -> Callable[[dict[str, dict[str, Any]]], str | None]:
        """What is still missing before everyone sees ``name`` alive (or dead); a newcomer
        must also wait for its first samples, know where the stream is, see everyone and
        have the current graph."""
        role = name.split("/")[0]

        def missing(status: dict[str, dict[str, Any]]) -> str | None:
            for m in self._live_agents(but=name):
                if status.get(m.name, {}).get("alive", {}).get(name) is not alive:
                    return f"{m.name} does not see it {'alive' if alive else 'dead'}"
            if role == "agent" and self.members["topology/0"].running:
                agent = int(name.split("/")[1])
                if (agent in status.get("topology/0", {}).get("alive", [])) is not alive:
                    return "the topology controller does not see it"
            if not (alive and role == "agent"):
                return None
            s = status.get(name)
            if s is None:
                return "it does not answer"
            if s.get("started", True):
                return "it has started already"
            if s.get("awaiting_plant"):
                return "it does not know where the stream is yet"
            graph = status.get("topology/0", {}).get("graph_version")
            latest = s.get("graph_latest")
            if graph is not None and (latest is None or latest < graph):
                return f"it has graph version {latest}, not {graph}"
            seen_by_it = s.get("alive", {})
            for other in [m.name for m in self._live_agents(but=name)] + ["plant/0"]:
                if not seen_by_it.get(other):
                    return f"it does not see {other}"
            return None

        return missing

    async def settle(self, fault: Fault, was_dead: bool) -> None:
        """Until what ``fault`` changed is seen by everyone whose next step depends on it."""
        name, action = fault.target, fault.action
        role = name.split("/")[0]
        if role in ("agent", "topology") and action == "kill":
            await self._until(f"{name} dead", self._seen(name, False))
        elif role in ("agent", "topology") and (
            action == "restart" or (action == "cont" and was_dead)
        ):
            await self._until(f"{name} back", self._seen(name, True))
        elif action in ("partition", "heal"):
            groups = None if fault.groups is None else [sorted(g) for g in fault.groups]

            def missing(status: dict[str, dict[str, Any]]) -> str | None:
                for m in self._live_agents():
                    if status.get(m.name, {}).get("partition", "?") != groups:
                        return f"{m.name} has not applied it"
                return None

            await self._until(fault.describe(), missing)

    # -- stopping ------------------------------------------------------------------------
    async def stop(self, grace: float = STOP_GRACE) -> None:
        """SIGCONT and SIGTERM everyone (a member may have been stopped from outside too),
        then SIGKILL whoever is still there after ``grace`` seconds."""
        self.stopping = True
        for member in self.running():
            self.signal(member, signal.SIGCONT)
            member.stopped = False
            self.signal(member, signal.SIGTERM)
        deadline = time.monotonic() + grace
        while self.running() and time.monotonic() < deadline:
            self.exited.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.exited.wait(), deadline - time.monotonic())
        for member in self.running():
            self.signal(member, signal.SIGKILL)
        for member in self.members.values():
            if member.process is not None:
                with contextlib.suppress(ProcessLookupError):
                    await member.process.wait()
        if self.guardian is not None:
            self.guardian.close()
        registry.unregister(self.swarm, os.getpid())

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
                    }
                    for name, m in self.members.items()
                },
                indent=1,
            ),
        )


class FaultClock:
    """Simulated time as the launcher sees it: the plant's clock, and in realtime the wall
    clock once the start is known (so faults keep their times while the plant is down)."""

    def __init__(self, mode: str, speed: float) -> None:
        self.mode, self.speed = mode, speed
        self.t = 0.0
        self.k = 0
        """The plant's sample index (lockstep faults are placed by sample)."""
        self.wall0: float | None = None
        self.moved_at: float | None = None
        """When (monotonic) simulated time last moved."""
        self._changed = asyncio.Event()

    def on_clock(self, t: float, wall0: float, k: int = 0) -> None:
        if t > self.t or self.moved_at is None:
            self.moved_at = time.monotonic()
        self.t = max(self.t, t)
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
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._changed.wait(), timeout)
        if self.wall0 is not None:
            self.t = max(self.t, (time.time() - self.wall0) * self.speed)
