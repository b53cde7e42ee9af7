"""``hobs swarm up``: start the recorder, the topology controller, the agents and the plant as
separate OS processes on this machine, watch them, inject faults, and stop them all.

Each process listens on its own free port on 127.0.0.1 and connects to the processes started
before it (gossip completes the mesh), so two swarms never share a port. Children run in
their own session (a Ctrl-C reaches only the launcher, which then stops them in order) and
ask the kernel to SIGTERM them if the launcher dies, so none is left behind. Stopping is
SIGTERM to all, then SIGKILL to any still alive after the grace period.

The launcher also carries out faults, scripted or asked for over ``control/launcher``:
kill (SIGKILL), stop and cont (SIGSTOP, SIGCONT), restart (kill if alive, then start again
on a fresh port), and network partitions; each is published on ``fault`` for the recording.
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from hobs.core.design import Design
from hobs.deploy import registry
from hobs.deploy.faults import Fault
from hobs.deploy.runtime import cache_design
from hobs.protocol import codec, session
from hobs.protocol.keys import Keys

log = logging.getLogger("hobs")

STOP_GRACE = 1.5
"""Seconds between SIGTERM and SIGKILL when stopping (the whole stop stays within 2 s)."""
END_GRACE = 5.0
"""Seconds agents may go on after the plant's stream has ended."""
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
        elif member.role == "recorder":
            argv += ["--out", str(out)]
        elif member.role == "plant" and member.starts == 0:
            argv += ["--expect-recorder"]
        return argv

    async def start(self) -> None:
        for member in self.members.values():
            await self.spawn(member)
        self.register()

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
        reaper = asyncio.ensure_future(self._reap(member, member.process))
        self.reapers.add(reaper)
        reaper.add_done_callback(self.reapers.discard)

    async def _reap(self, member: Member, process: asyncio.subprocess.Process) -> None:
        code = await process.wait()
        if member.process is process:
            member.exit_code = code
        self.exited.set()
        if self.clock is not None:
            self.clock.poke()  # a fault may wait for this (a restart of the plant in lockstep)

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
            m for m in self.members.values() if m.starts == 1 and m.exit_code not in (None, 0, -9)
        ]

    async def wait_finished(self) -> None:
        """Until the plant and every agent have exited (the run is over). Once the plant has
        streamed everything, agents still running get ``END_GRACE`` seconds: one restarted too
        late to join has nothing left to do."""
        while self.running("plant") or self.running("agent") or self.pending_restart:
            plant = self.members["plant/0"]
            done = not plant.running and plant.exit_code == 0 and not self.pending_restart
            self.exited.clear()
            try:
                await asyncio.wait_for(self.exited.wait(), END_GRACE if done else None)
            except TimeoutError:
                for member in self.running("agent"):
                    log.warning(
                        "%s still running %.0f s after the end of the stream: stopping it",
                        member.name,
                        END_GRACE,
                    )
                return

    def signal(self, member: Member, sig: int) -> None:
        if member.running:
            with contextlib.suppress(ProcessLookupError):
                os.kill(member.process.pid, sig)

    # -- faults --------------------------------------------------------------------------
    async def act(self, fault: Fault) -> str:
        """Carry out one fault now; returns what was done (or why nothing was)."""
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
                if self.mode == "lockstep" and member.role == "agent" and self.link is not None:
                    self.link.put(
                        self.keys.hold, msgpack.packb({"hold_for": member.name}, use_bin_type=True)
                    )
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

    async def run_faults(self, faults: list[Fault]) -> None:
        """Each fault when simulated time (``self.clock``) reaches its ``at``. In lockstep,
        time stands still while the plant is down, so a restart of the plant happens as soon
        as it is down."""
        clock = self.clock
        for fault in sorted(faults, key=lambda f: f.at):
            self.pending_restart = fault.action == "restart" and fault.target == "plant/0"
            while clock.t < fault.at:
                if self.pending_restart and self.mode == "lockstep" and not self.running("plant"):
                    break
                await clock.until(fault.at)
            self.sim_time = max(self.sim_time, clock.t)
            await self.act(fault)
            self.pending_restart = False
            self.exited.set()

    # -- stopping ------------------------------------------------------------------------
    async def stop(self, grace: float = STOP_GRACE) -> None:
        """SIGTERM everyone, then SIGKILL whoever is still there after ``grace`` seconds."""
        for member in self.running():
            if member.stopped:
                self.signal(member, signal.SIGCONT)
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
        registry.unregister(self.swarm, os.getpid())

    def tail(self, member: Member, lines: int = 5) -> str:
        try:
            text = member.log.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def write_manifest(self) -> None:
        (self.out / "processes.json").write_text(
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
            )
        )


class FaultClock:
    """Simulated time as the launcher sees it: the plant's clock, and in realtime the wall
    clock once the start is known (so faults keep their times while the plant is down)."""

    def __init__(self, mode: str, speed: float) -> None:
        self.mode, self.speed = mode, speed
        self.t = 0.0
        self.wall0: float | None = None
        self._changed = asyncio.Event()

    def on_clock(self, t: float, wall0: float) -> None:
        self.t = max(self.t, t)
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
