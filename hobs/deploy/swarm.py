"""``hobs swarm up``: start the recorder, the topology controller, the agents and the plant as
separate OS processes on this machine, watch them, and stop them all.

Each process listens on its own free port on 127.0.0.1 and connects to the processes started
before it (gossip completes the mesh), so two swarms never share a port. Children run in
their own session (a Ctrl-C reaches only the launcher, which then stops them in order) and
ask the kernel to SIGTERM them if the launcher dies, so none is left behind. Stopping is
SIGTERM to all, then SIGKILL to any still alive after the grace period.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from hobs.core.design import Design
from hobs.deploy import registry
from hobs.deploy.runtime import cache_design
from hobs.protocol import session

STOP_GRACE = 1.5
"""Seconds between SIGTERM and SIGKILL when stopping (the whole stop stays within 2 s)."""


@dataclass
class Member:
    role: str
    ident: int
    endpoint: str
    argv: list[str]
    log: Path
    process: asyncio.subprocess.Process | None = None
    exit_code: int | None = None
    restarts: int = 0

    @property
    def name(self) -> str:
        return f"{self.role}/{self.ident}"

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None


@dataclass
class Swarm:
    config: Path
    design: Design
    swarm: str
    mode: str
    speed: float
    out: Path
    members: dict[str, Member] = field(default_factory=dict)
    exited: asyncio.Event = field(default_factory=asyncio.Event)
    reapers: set[asyncio.Task] = field(default_factory=set)

    @property
    def endpoints(self) -> list[str]:
        return [m.endpoint for m in self.members.values()]

    def prepare(self) -> None:
        """Lay out the run directory and every member's command line."""
        out = self.out
        (out / "logs").mkdir(parents=True, exist_ok=True)
        for stale in ("recording.db", "recording.db-wal", "recording.db-shm", "summary.json"):
            (out / stale).unlink(missing_ok=True)
        (out / "config.toml").write_text(self.config.read_text())
        design_file = cache_design(self.design, out / "design.pkl")
        roles = (
            [("recorder", 0), ("topology", 0)]
            + [("agent", a.id) for a in self.design.agents]
            + [("plant", 0)]
        )
        ports = session.free_ports(len(roles))
        earlier: list[str] = []
        for (role, ident), port in zip(roles, ports, strict=True):
            endpoint = session.endpoint(port)
            command = {
                "recorder": "record",
                "topology": "topology",
                "agent": "agent",
                "plant": "plant",
            }[role]
            argv = [
                sys.executable,
                "-m",
                "hobs",
                command,
                str(out / "config.toml"),
                "--swarm",
                self.swarm,
                "--mode",
                self.mode,
                "--speed",
                repr(self.speed),
                "--listen",
                endpoint,
                "--design",
                str(design_file),
                "--parent",
                str(os.getpid()),
            ]
            for other in earlier or [endpoint]:
                argv += ["--connect", other]
            if role == "agent":
                argv += ["--id", str(ident)]
            elif role == "recorder":
                argv += ["--out", str(out)]
            elif role == "plant":
                argv += ["--expect-recorder"]
            name = f"{role}/{ident}"
            self.members[name] = Member(
                role, ident, endpoint, argv, out / "logs" / f"{role}-{ident}.log"
            )
            earlier.append(endpoint)

    async def start(self) -> None:
        for member in self.members.values():
            await self.spawn(member)
        self.register()

    async def spawn(self, member: Member) -> None:
        with open(member.log, "ab" if member.restarts else "wb") as log:
            member.process = await asyncio.create_subprocess_exec(
                *member.argv,
                stdout=log,
                stderr=asyncio.subprocess.STDOUT,
                start_new_session=True,
                stdin=asyncio.subprocess.DEVNULL,
            )
        member.exit_code = None
        reaper = asyncio.ensure_future(self._reap(member, member.process))
        self.reapers.add(reaper)
        reaper.add_done_callback(self.reapers.discard)

    async def _reap(self, member: Member, process: asyncio.subprocess.Process) -> None:
        code = await process.wait()
        if member.process is process:
            member.exit_code = code
        self.exited.set()

    def register(self) -> None:
        registry.register(
            self.swarm,
            {
                "swarm": self.swarm,
                "pid": os.getpid(),
                "endpoints": self.endpoints,
                "members": {name: m.endpoint for name, m in self.members.items()},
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
        return [
            m
            for m in self.members.values()
            if m.process is not None
            and m.process.returncode is None
            and (role is None or m.role == role)
        ]

    def failed_early(self) -> list[Member]:
        return [m for m in self.members.values() if m.exit_code not in (None, 0)]

    async def wait_finished(self) -> None:
        """Until the plant and every agent have exited (the run is over)."""
        while self.running("plant") or self.running("agent"):
            self.exited.clear()
            await self.exited.wait()

    def signal(self, member: Member, sig: int) -> None:
        if member.process is not None and member.process.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(member.process.pid, sig)

    async def stop(self, grace: float = STOP_GRACE) -> None:
        """SIGTERM everyone, then SIGKILL whoever is still there after ``grace`` seconds."""
        for member in self.running():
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

    def pids(self) -> dict[str, int | None]:
        return {name: m.pid for name, m in self.members.items()}

    def write_manifest(self) -> None:
        (self.out / "processes.json").write_text(
            json.dumps(
                {
                    name: {
                        "pid": m.pid,
                        "endpoint": m.endpoint,
                        "exit": m.exit_code,
                        "log": str(m.log),
                    }
                    for name, m in self.members.items()
                },
                indent=1,
            )
        )
