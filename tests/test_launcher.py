"""The launcher on the in-memory bus, its members fakes that declare tokens and serve typed
statuses: it sees everyone up, carries out requests (and turns away replayed and malformed
ones), starts a cut-off agent again, places lockstep faults at their sample and restarts
the plant."""

from __future__ import annotations

import asyncio
import itertools
import json
import signal
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from hobs.core.design import Design
from hobs.deploy import launcher, registry
from hobs.deploy.faults import Fault
from hobs.deploy.launcher import Outcome
from hobs.deploy.monitor import Monitor
from hobs.deploy.swarm import Member, Plan, Swarm
from hobs.node.memory import MemoryBus
from hobs.node.port import Port
from hobs.node.runtime import EXIT_REJOIN
from hobs.protocol.control import (
    FaultRecord,
    HoldFor,
    LauncherReply,
    LauncherRequest,
    LauncherStatus,
    Partition,
    PlantStatus,
    ProcessStatus,
    RecorderStatus,
    Release,
    TopologyStatus,
)
from hobs.protocol.messages import Clock, ControlWire, Envelope, Wire
from tests.conftest import EXAMPLES
from tests.fakes import agent_status, recorder_status

SWARM = "launch"
BOUND = 2.0
"""Seconds any one wait of these tests may take (each takes milliseconds)."""
MEMBERS = ["recorder/0", "topology/0", "agent/1", "agent/2", "agent/3", "plant/0"]


# -- fake members ---------------------------------------------------------------------
class Fake:
    """A member process on the bus: its token, its typed status, signals and exit."""

    pids = itertools.count(40_000)

    def __init__(self, bus: MemoryBus, wire: Wire, member: Member, argv: list[str], mode: str):
        self.bus = bus
        self.name, self.role, self.ident = member.name, member.role, member.ident
        self.argv = argv
        self.pid = next(Fake.pids)
        self.returncode: int | None = None
        self.ended = asyncio.Event()
        self.signals: list[int] = []
        self.sees: dict[str, bool] = {}
        self.slow: set[str] = set()
        """Members whose departure this one has not noticed yet (its lease is running)."""
        self.quiescent_at: int | None = None
        self.t = 0.0
        self.partition: list[list[int]] | None = None
        self.control: list[HoldFor | Release] = []
        self.asked = 0
        self.recorded: dict[str, int] = {}
        """A recorder's last event recorded per agent (its status's ``estimates``)."""
        self.waiting_for: list[str] = []
        """A plant's: the members it has not seen yet."""
        self.iterations = 0
        """An agent's: iterations done (its status's counts)."""
        self.on_term = 0
        """The exit status SIGTERM ends it with."""
        self.leaves: dict[str, Any] | None = None
        """A recorder's: the fields of the final status it leaves as it exits (closed), as
        ``hobs.node.runtime.write_final_status`` does; None: it leaves none."""
        self.port = bus.port(wire, member.role, member.ident, mode=mode)
        keys = self.port.keys
        self.port.watch(self._on_member)
        self.port.subscribe(keys.clock, Clock, self._on_clock)
        if self.role == "agent":
            self.port.subscribe(keys.network, Partition, self._on_partition)
        if self.role == "plant":
            self.port.subscribe(keys.hold, (HoldFor, Release), self.control.append)
        self.port.serve_status(self._status)

    # the process's side
    def _on_member(self, role: str, ident: int, alive: bool) -> None:
        if alive or f"{role}/{ident}" not in self.slow:
            self.sees[f"{role}/{ident}"] = alive

    def _on_clock(self, clock: Clock) -> None:
        self.t = max(self.t, clock.t)

    def _on_partition(self, msg: Partition) -> None:
        self.partition = None if msg.groups is None else [sorted(g) for g in msg.groups]

    def _status(self, common: dict[str, Any]) -> ProcessStatus:
        self.asked += 1
        if self.role == "agent":
            return agent_status(
                common,
                quiescent_at=self.quiescent_at,
                partition=self.partition,
                counts={"iterations": self.iterations},
                alive=dict(self.sees),
            )
        if self.role == "plant":
            return PlantStatus(
                **common,
                sample=0,
                t=self.t,
                total=30_000,
                waiting_for=list(self.waiting_for),
                held_at=None,
            )
        if self.role == "topology":
            alive = [int(n.split("/")[1]) for n, a in self.sees.items() if a and "agent/" in n]
            return TopologyStatus(
                **common,
                t=self.t,
                horizon=self.t,
                versions=1,
                graph_version=0,
                neighbors=None,
                absent=[],
                changes=[],
                refused=0,
                alive=sorted(alive),
            )
        return recorder_status(common, t=self.t, written=12, estimates=dict(self.recorded))

    def tick(self, k: int, h: float) -> None:
        """The plant's clock: sample ``k`` is out."""
        self.port.publish(self.port.keys.clock, Clock(k, k * h, self.port.mode, 1.0, 0.0))

    def exit(self, code: int) -> None:
        """The process ends with ``code`` (its token goes with it)."""
        if self.returncode is None:
            if self.leaves is not None:
                self._leave_status()
            self.bus.kill(self.port)
            self.returncode = code
            self.ended.set()

    def _leave_status(self) -> None:
        from hobs.deploy.member import final_status_file
        from hobs.protocol import schema

        run = Path(self.argv[self.argv.index("--run") + 1])
        common = {**self.port.common_status(), "pid": self.pid}
        fields = {"t": self.t, "written": 12, "closed": True, **(self.leaves or {})}
        path = final_status_file(run, self.role, self.ident)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(schema.pack(recorder_status(common, **fields))))

    # the launcher's side (``hobs.deploy.swarm.Running``)
    async def wait(self) -> int:
        await self.ended.wait()
        assert self.returncode is not None
        return self.returncode

    def gone(self) -> bool:
        return False  # its exit is delivered when it happens

    def send_signal(self, sig: int) -> None:
        self.signals.append(sig)
        if sig == signal.SIGKILL:
            self.exit(-signal.SIGKILL)
        elif sig == signal.SIGTERM:
            self.exit(self.on_term)


class FakeSpawner:
    """Starts fakes; ``fail`` names members whose process exits at once with that status."""

    def __init__(self, bus: MemoryBus, wire: Wire, mode: str, fail: dict[str, int]) -> None:
        self.bus, self.wire, self.mode, self.fail = bus, wire, mode, fail
        self.started: list[tuple[str, list[str], int]] = []
        """Every start: member, argv and how many puts the bus had seen by then."""
        self.now: dict[str, Fake] = {}
        self.closed = False

    async def start(self, member: Member, argv: list[str]) -> Fake:
        fake = Fake(self.bus, self.wire, member, argv, self.mode)
        self.started.append((member.name, argv, len(self.bus.puts)))
        self.now[member.name] = fake
        if member.name in self.fail:
            fake.exit(self.fail[member.name])
        else:
            fake.port.ready()
        return fake

    def close(self) -> None:
        self.closed = True


# -- the rig --------------------------------------------------------------------------
@dataclass
class Rig:
    bus: MemoryBus
    design: Design
    plan: Plan
    swarm: Swarm
    spawner: FakeSpawner
    cli: Port
    task: asyncio.Task
    interrupted: asyncio.Event
    up: asyncio.Event
    monitor: Monitor

    def fake(self, name: str) -> Fake:
        return self.spawner.now[name]

    @property
    def agents(self) -> list[Fake]:
        return [self.fake(f"agent/{a.id}") for a in self.design.agents]

    async def status(self) -> LauncherStatus:
        status = await self.cli.status_of("launcher/0")
        assert isinstance(status, LauncherStatus)
        return status

    async def request(self, op: str, who: str) -> LauncherReply:
        replies = await self.cli.query(
            self.cli.keys.launcher, LauncherReply, LauncherRequest(op, who), timeout=BOUND
        )
        assert len(replies) == 1
        return replies[0]

    def published(self, kinds: type | tuple[type, ...], key: str) -> list[tuple[int, Envelope]]:
        """``(index in bus.puts, envelope)`` of every ``kinds`` the launcher put on ``key``."""
        wire = ControlWire(SWARM, self.design.m)
        return [
            (i, wire.read_control(kinds, payload, "launcher/0"))
            for i, (sender, k, payload) in enumerate(self.bus.puts)
            if sender == "launcher/0" and k == key
        ]

    async def end(self) -> Outcome:
        async with asyncio.timeout(BOUND + 2.0):
            return await self.task


async def until(check: Callable[[], bool]) -> None:
    """Until ``check()`` holds (at most ``BOUND`` s)."""
    async with asyncio.timeout(BOUND):
        while not check():
            await asyncio.sleep(0.001)


@pytest.fixture(autouse=True)
def private_registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(tmp_path / "registry"))


@pytest.fixture
async def launch(tmp_path: Path, paper: Design) -> AsyncIterator[Callable[..., Any]]:
    """``await launch(mode, scripted, fail)``: the launcher running on a fresh bus, up."""
    rigs: list[Rig] = []

    async def start(
        mode: str = "realtime",
        scripted: list[Fault] | None = None,
        fail: dict | None = None,
        network: dict | None = None,
    ) -> Rig:
        bus = MemoryBus()
        wire = Wire.of(SWARM, paper)
        plan = Plan(EXAMPLES / "paper.toml", paper, SWARM, mode, 1.0, tmp_path / "run")
        plan.scripted = list(scripted or [])
        plan.network = dict(network or {})
        plan.prepare()
        port = bus.port(wire, "launcher", 0, mode="")
        spawner = FakeSpawner(bus, wire, mode, fail or {})
        swarm = Swarm(plan, port, spawner)
        monitor = Monitor(port, paper)
        interrupted, up = asyncio.Event(), asyncio.Event()
        task = asyncio.ensure_future(
            launcher.run(
                port,
                swarm,
                interrupted=interrupted,
                monitor=monitor,
                on_up=lambda _: up.set(),
                ready_timeout=BOUND,
            )
        )
        cli = bus.port(ControlWire(SWARM), "cli", 7)
        rig = Rig(bus, paper, plan, swarm, spawner, cli, task, interrupted, up, monitor)
        rigs.append(rig)
        if not fail:
            async with asyncio.timeout(BOUND):
                await up.wait()
        return rig

    yield start
    for rig in rigs:  # a failed test leaves no task behind
        rig.interrupted.set()
        async with asyncio.timeout(BOUND + 2.0):
            await asyncio.gather(rig.task, return_exceptions=True)


# -- tests ----------------------------------------------------------------------------
async def test_the_launcher_sees_every_member_up_and_stops_them_all_when_interrupted(
    launch,
) -> None:
    rig = await launch()
    status = await rig.status()
    assert status.phase == "running" and status.mode == "realtime"
    assert list(status.members) == MEMBERS
    assert all(m.running and m.alive and m.starts == 1 for m in status.members.values())
    assert [name for name, _, _ in rig.spawner.started] == MEMBERS
    plant = rig.fake("plant/0").argv
    assert plant[plant.index("--run") + 1] == str(rig.plan.out)
    assert plant[plant.index("--duration") + 1] == "30.0"
    assert "--design" not in plant and "--expect-recorder" in plant
    assert (rig.plan.out / "config.toml").exists() and (rig.plan.out / "design.npz").exists()
    entry = registry.lookup(SWARM)
    assert entry is not None and entry["duration"] == 30.0 and "design" not in entry
    assert entry["run"] == str(rig.plan.out.resolve()) and entry["agents"] == 3
    assert rig.monitor.settled

    rig.interrupted.set()
    outcome = await rig.end()
    assert (outcome.code, outcome.ended) == (130, "interrupted")
    assert outcome.warnings == [
        {
            "kind": "interrupted",
            "t": 0.0,
            "message": "the run was interrupted at t = 0 s (Ctrl-C, SIGTERM, SIGHUP or hobs "
            "swarm down): stopped",
        }
    ]
    assert all(f.returncode == 0 for f in rig.spawner.now.values())  # SIGTERM, not SIGKILL
    assert rig.spawner.closed and registry.lookup(SWARM) is None
    manifest = json.loads((rig.plan.out / "processes.json").read_text())
    assert {n: (m["starts"], m["exit"]) for n, m in manifest.items()} == {
        n: (1, 0) for n in MEMBERS
    }


async def test_a_run_whose_plant_and_agents_finish_ends_with_the_recorders_status(
    launch,
) -> None:
    rig = await launch()
    events = rig.plan.design.events
    rig.fake("recorder/0").recorded = {str(a.ident): events for a in rig.agents}
    for fake in [rig.fake("plant/0"), *rig.agents]:
        fake.exit(0)
    outcome = await rig.end()
    assert (outcome.code, outcome.ended, outcome.error) == (0, None, None)
    assert isinstance(outcome.recorder, RecorderStatus) and outcome.recorder.written == 12
    assert outcome.startup_s is not None and outcome.run_wall_s is not None
    assert set(outcome.wall) == {"startup_s", "run_wall_s"} and outcome.warnings == []
    assert rig.fake("recorder/0").returncode == 0 and rig.fake("topology/0").returncode == 0


FULL = "database or disk is full"


async def test_rows_not_written_when_the_run_ends_first_make_the_recording_incomplete(
    launch,
) -> None:
    """A 30 s lockstep run on a 450 KiB tmpfs ended before the recorder's 5 s of retries
    ran out: its log said "9727 rows not written", yet the launcher, which had asked the
    recorder for its status while it still retried, exited 0 (the summary warned only that
    the recording stops at t = 2 s). It goes by the recorder's final status: the error line
    says how many rows are missing, the summary gets that status, and the exit status is 74."""
    rig = await launch("lockstep")
    recorder = rig.fake("recorder/0")
    recorder.recorded = {str(a.ident): rig.plan.design.events for a in rig.agents}
    recorder.on_term = 74  # its last write fails too
    recorder.leaves = {"unwritten": 9727, "degraded": True, "write_errors": 9}
    recorder.leaves |= {"last_write_error": FULL, "path": str(rig.plan.out / "recording.db")}
    for fake in [rig.fake("plant/0"), *rig.agents]:
        fake.exit(0)
    outcome = await rig.end()
    db = rig.plan.out / "recording.db"
    assert (outcome.code, outcome.ended) == (74, None)
    assert outcome.error == f"cannot write {db}: {FULL}; 9727 rows not written"
    assert isinstance(outcome.recorder, RecorderStatus) and outcome.recorder.closed
    assert (outcome.recorder.unwritten, outcome.recorder.pid) == (9727, recorder.pid)
    assert outcome.warnings == []  # the summary's recorder_failed comes from its status


async def test_a_recorder_that_gives_up_stops_the_run_with_its_account(launch) -> None:
    """The recorder gave up while the run went on: the launcher read the reason from its
    log and exited 1. The count and the reason come from its final status now, and the exit
    status is 74, as when the run ends first."""
    rig = await launch("lockstep")
    recorder = rig.fake("recorder/0")
    recorder.leaves = {"unwritten": 2500, "lost": 10, "degraded": True, "write_errors": 12}
    recorder.leaves |= {"last_write_error": FULL, "path": str(rig.plan.out / "recording.db")}
    recorder.exit(74)
    outcome = await rig.end()
    db = rig.plan.out / "recording.db"
    said = f"cannot write {db}: {FULL}; 2510 rows not written"
    assert (outcome.code, outcome.ended) == (74, "cannot_write")
    assert outcome.error == f"{said}; the run was stopped at t = 0 s"
    assert outcome.warnings == [
        {
            "kind": "recorder_failed",
            "t": 0.0,
            "message": f"the recorder stopped: {said}; the run was stopped at t = 0 s",
        }
    ]


async def test_a_recorder_that_exits_74_without_an_account_is_said_to_be(launch) -> None:
    """No final status (or one of an earlier process of it): the count is not known, and
    the run is incomplete all the same."""
    rig = await launch("lockstep")
    recorder = rig.fake("recorder/0")
    recorder.leaves = {"unwritten": 1, "degraded": True, "write_errors": 1}
    recorder._leave_status()
    recorder.pid += 1  # that status is another process's
    recorder.leaves = None
    recorder.recorded = {str(a.ident): rig.plan.design.events for a in rig.agents}
    recorder.on_term = 74
    for fake in [rig.fake("plant/0"), *rig.agents]:
        fake.exit(0)
    outcome = await rig.end()
    log = rig.plan.members["recorder/0"].log
    said = (
        f"cannot write {rig.plan.out / 'recording.db'}: the recorder exited with status 74 and "
        f"left no account of what it wrote (see {log}): how many rows are missing is not known"
    )
    assert (outcome.code, outcome.error) == (74, said)
    assert outcome.recorder is not None and not outcome.recorder.closed  # its last live one
    assert outcome.warnings == [
        {"kind": "recorder_failed", "t": None, "message": f"the recorder stopped: {said}"}
    ]


async def test_a_recorder_behind_at_the_end_is_given_time_and_then_a_warning(
    launch, monkeypatch
) -> None:
    """Under load the recorder lags behind a lockstep run: it is not stopped while it still
    records (here it never catches up, so after the grace the summary says so)."""
    from hobs.deploy import swarm as swarm_module

    monkeypatch.setattr(swarm_module, "END_GRACE", 0.3)
    rig = await launch()
    for fake in [rig.fake("plant/0"), *rig.agents]:
        fake.exit(0)
    outcome = await rig.end()
    assert outcome.code == 0
    assert [w["kind"] for w in outcome.warnings] == ["recorder_behind"]
    assert rig.fake("recorder/0").asked >= 2  # it was asked again while it was behind


async def test_a_member_still_stopped_at_the_deadline_is_said_to_be(launch, monkeypatch) -> None:
    """pause 2, then pause plant, no resume: the deadline ended the run and the summary said
    agent 2 was lost but not that it had been stopped to the end (the stream's end says so)."""
    import time

    from hobs.deploy import swarm as swarm_module

    monkeypatch.setattr(swarm_module, "END_GRACE", 0.2)
    rig = await launch()
    assert (await rig.request("stop", "plant/0")).ok
    rig.swarm.clock.on_clock(1.0, time.time() - rig.plan.design.duration / rig.plan.speed, 1)
    outcome = await rig.end()
    assert [w["kind"] for w in outcome.warnings] == ["deadline", "member_stopped"]
    assert outcome.warnings[1]["message"] == (
        "plant/0 was still stopped by a fault at the deadline (no cont came after the stop): "
        "stopped"
    )


async def test_a_plant_frozen_past_the_agents_end_is_named_as_hung_not_cut_by_the_deadline(
    launch, monkeypatch
) -> None:
    """Realtime, the plant frozen: the agents end a little after the end by the wall clock;
    the plant gets its grace from then, and the summary says it hung (the wall-clock
    deadline, which is as long after the end, must not cut the grace short)."""
    import time

    from hobs.deploy import swarm as swarm_module

    monkeypatch.setattr(swarm_module, "END_GRACE", 0.5)
    rig = await launch()
    design = rig.plan.design
    rig.swarm.clock.on_clock(1.0, time.time() - design.duration / rig.plan.speed, 1)
    await asyncio.sleep(0.2)  # the end by the wall clock is 0.2 s past when the agents end
    for fake in rig.agents:
        fake.exit(0)
    await asyncio.sleep(0.35)
    rig.swarm.changes.notify()  # something else happens (a token goes) past the deadline
    outcome = await rig.end()
    kinds = [w["kind"] for w in outcome.warnings]
    assert "deadline" not in kinds, outcome.warnings
    hung = [w["message"] for w in outcome.warnings if w["kind"] == "member_hung"]
    assert hung and hung[0].startswith("plant/0 was still running 0.5 s after the last agent")


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
async def test_a_plant_that_never_starts_its_stream_ends_the_run_naming_whom_it_waits_for(
    launch, monkeypatch, mode
) -> None:
    """Seen on a 30-agent mesh: every member up, the plant still waiting for agent 1 (Zenoh
    never told it of agent 1's token), and the launcher waited with it for ten minutes:
    no clock had come, so neither the deadline nor the stall could count from one."""
    from hobs.deploy import swarm as swarm_module

    monkeypatch.setattr(swarm_module, "START_TIMEOUT", 0.3)
    rig = await launch(mode)
    rig.fake("plant/0").waiting_for = ["agent/1"]
    outcome = await rig.end()
    assert (outcome.code, outcome.ended) == (1, "not_started")
    assert [w["message"] for w in outcome.warnings] == [
        "the plant had not started its stream 0.3 s after every member was up (it was "
        "waiting for agent/1, up as far as the launcher saw): stopped"
    ]


async def test_a_plant_whose_clock_came_is_not_taken_for_one_that_never_started(
    launch, monkeypatch
) -> None:
    from hobs.deploy import swarm as swarm_module

    monkeypatch.setattr(swarm_module, "START_TIMEOUT", 0.3)
    rig = await launch("realtime")
    rig.fake("plant/0").tick(0, rig.design.h)
    await asyncio.sleep(0.6)
    assert not rig.task.done()
    rig.interrupted.set()
    outcome = await rig.end()
    assert outcome.ended == "interrupted" and [w["kind"] for w in outcome.warnings] == [
        "interrupted"
    ]


async def test_lockstep_agents_still_iterating_after_the_stream_are_waited_for(
    launch, monkeypatch
) -> None:
    """Lockstep under dropped messages (--drop 0.2): the plant, a few events ahead, ended
    its stream; the agents, slowed by every z they had to ask for again, were cut off 5 s
    later as "frozen or hung", the run short of 2 of its 5 events, exit status 0. An agent
    that iterates is not hung: lockstep runs to its end (a stall still ends it)."""
    from hobs.deploy import swarm as swarm_module

    monkeypatch.setattr(swarm_module, "END_GRACE", 0.3)
    monkeypatch.setattr(swarm_module, "CHECK_EVERY", 0.05)
    rig = await launch("lockstep")
    rig.fake("plant/0").exit(0)
    for _ in range(12):  # 1.2 s of iterations, four times the grace
        for agent in rig.agents:
            agent.iterations += 1
        rig.swarm.changes.notify()
        await asyncio.sleep(0.1)
    assert not rig.task.done()
    for agent in rig.agents:
        agent.exit(0)
    outcome = await rig.end()
    assert [w["kind"] for w in outcome.warnings if w["kind"] == "member_hung"] == []


async def test_lockstep_agents_that_stop_iterating_after_the_stream_are_hung(
    launch, monkeypatch
) -> None:
    from hobs.deploy import swarm as swarm_module

    monkeypatch.setattr(swarm_module, "END_GRACE", 0.3)
    rig = await launch("lockstep")
    rig.fake("plant/0").exit(0)
    outcome = await rig.end()
    assert [w["kind"] for w in outcome.warnings] == ["member_hung"] * 3


async def test_injected_network_faults_are_a_warning_of_the_run(launch) -> None:
    """--drop 1.0: every y and z dropped, a final error of 1.0, warnings []."""
    rig = await launch(network={"drop": 1.0, "delay": 0.002, "seed": 3, "links": [{"from": 1}]})
    rig.interrupted.set()
    outcome = await rig.end()
    assert outcome.warnings[0] == {
        "kind": "network_faults",
        "t": 0.0,
        "message": "network faults were injected on what the members receive (drop 1, delay "
        "0.002 s, 1 link of their own): the numbers are those of that network, not the "
        "simulator's",
    }
    clean = await launch(network={"drop": 0.0, "seed": 3, "links": []})
    clean.interrupted.set()
    assert [w["kind"] for w in (await clean.end()).warnings] == ["interrupted"]


async def test_a_member_that_fails_at_start_is_a_failed_start_up(launch) -> None:
    rig = await launch(fail={"topology/0": 1})
    outcome = await rig.end()
    assert (outcome.code, outcome.ended, outcome.missing) == (1, "startup_failed", ["topology/0"])
    assert [m.name for m in rig.plan.failed_early()] == ["topology/0"]
    assert all(f.returncode == 0 for n, f in rig.spawner.now.items() if n != "topology/0")


async def test_pausing_a_paused_member_is_refused_not_recorded_twice(launch) -> None:
    """It answered ok and recorded a second stop."""
    rig = await launch()
    assert (await rig.request("stop", "agent/2")).ok
    assert (await rig.request("stop", "agent/2")) == LauncherReply(
        False, "agent/2 is already stopped"
    )
    records = [e.message for _, e in rig.published(FaultRecord, rig.cli.keys.fault)]
    assert [(r.action, r.target) for r in records] == [("stop", "agent/2")]
    assert (await rig.request("cont", "agent/2")).ok


async def test_a_kill_request_kills_the_member_and_is_recorded(launch) -> None:
    rig = await launch()
    victim = rig.fake("agent/2")
    reply = await rig.request("kill", "agent/2")
    assert reply == LauncherReply(True, f"kill agent/2 (pid {victim.pid})")
    assert victim.returncode == -signal.SIGKILL and victim.signals == [signal.SIGKILL]
    records = [e.message for _, e in rig.published(FaultRecord, rig.cli.keys.fault)]
    assert [(r.action, r.target, r.detail) for r in records] == [
        ("kill", "agent/2", f"kill agent/2 (pid {victim.pid})")
    ]
    await until(lambda: not rig.swarm.alive.get("agent/2"))
    state = (await rig.status()).members["agent/2"]
    assert (state.running, state.exit, state.alive) == (False, -9, False)
    await until(lambda: len(rig.monitor.events) == 2)  # the live view's data
    assert sorted(rig.monitor.events) == [
        "agent/2 left at t = 0 s",
        f"kill at t = 0 s: kill agent/2 (pid {victim.pid})",
    ]
    assert (await rig.request("kill", "agent/2")) == LauncherReply(False, "agent/2 is not running")


async def test_in_realtime_a_fault_is_at_the_wall_clocks_time_though_the_plant_is_still(
    launch,
) -> None:
    """The plant stopped at t = 0.8 s and was continued at t = 13: the summary said 't = 0 s:
    cont plant/0' (the plant's last clock). Simulated time is the wall clock's here."""
    import time

    rig = await launch("realtime")
    rig.fake("plant/0").port.publish(
        rig.cli.keys.clock, Clock(800, 0.8, "realtime", 1.0, time.time() - 5.0)
    )  # its first and last clock: it started 5 s ago
    await until(lambda: rig.swarm.clock.heard)
    await rig.request("kill", "agent/2")
    ((_, record),) = rig.published(FaultRecord, rig.cli.keys.fault)
    assert 5.0 <= record.message.t < 6.0, record.message.t


async def test_a_replayed_request_is_answered_stale_and_counted(launch) -> None:
    rig = await launch()
    key = rig.cli.keys.launcher
    payload = rig.cli.encode(LauncherRequest("stop", "agent/1"))
    replies = []
    for _ in range(2):
        (answer,) = await rig.cli.query_payloads(key, payload, timeout=BOUND)
        replies.append(rig.cli.decode(LauncherReply, *answer))
    pid = rig.fake("agent/1").pid
    assert replies[0] == LauncherReply(True, f"stop agent/1 (pid {pid})")
    assert not replies[1].ok and replies[1].message.startswith("bad request: stale")
    assert rig.fake("agent/1").signals == [signal.SIGSTOP]  # the replay did nothing
    assert (await rig.status()).rejected == {"stale": 1}


@pytest.mark.parametrize(
    ("op", "who", "why"),
    [
        ("explode", "agent/1", "unknown operation 'explode'"),
        ("kill", "agent/9", "who 'agent/9' is not a member of this swarm"),
    ],
)
async def test_a_malformed_request_is_answered_and_counted(launch, op, who, why) -> None:
    rig = await launch()
    reply = await rig.request(op, who)
    assert reply == LauncherReply(False, f"bad request: malformed: {why}")
    assert (await rig.status()).rejected == {"malformed": 1}
    assert rig.published(FaultRecord, rig.cli.keys.fault) == []
    assert all(not f.signals for f in rig.spawner.now.values())


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
async def test_an_agent_that_exits_to_rejoin_is_started_again(launch, mode) -> None:
    rig = await launch(mode)
    first = rig.fake("agent/2")
    first.exit(EXIT_REJOIN)
    await until(lambda: rig.fake("agent/2") is not first and rig.swarm.alive.get("agent/2"))
    (_, argv, started_at) = rig.spawner.started[-1]
    assert argv.count("--connect") == len(MEMBERS)  # back: to everyone and the launcher
    holds = rig.published(HoldFor, rig.cli.keys.hold)
    if mode == "lockstep":  # the plant is told to wait for it before it is started
        assert [e.message for _, e in holds] == [HoldFor("agent/2")]
        assert holds[0][0] < started_at
        await until(lambda: rig.fake("plant/0").control == [HoldFor("agent/2")])
    else:
        assert holds == []
    (record,) = [e.message for _, e in rig.published(FaultRecord, rig.cli.keys.fault)]
    assert (record.action, record.target) == ("rejoin", "agent/2")
    status = await rig.status()
    assert status.members["agent/2"].starts == 2 and status.members["agent/2"].running
    assert status.faults_done == [
        f"t = 0 s: start agent/2 again: it was cut off (pid {rig.fake('agent/2').pid})"
    ]


async def test_a_lockstep_fault_waits_for_rest_at_its_sample_then_releases_it(launch) -> None:
    rig = await launch("lockstep", [Fault(2.0, "kill", "agent/3")])
    k, h = 2000, rig.design.h
    plant = rig.fake("plant/0")
    assert plant.argv[plant.argv.index("--hold-at") + 1] == "2.0"
    plant.tick(k, h)
    asked = [a.asked for a in rig.agents]
    await until(lambda: all(a.asked >= n + 3 for a, n in zip(rig.agents, asked, strict=True)))
    assert rig.fake("agent/3").returncode is None  # not at rest yet: nothing is done
    assert rig.published(FaultRecord, rig.cli.keys.fault) == []
    slow = rig.agents[0]
    slow.slow.add("agent/3")  # agent 1 will be late to see agent 3 go
    for agent in rig.agents:
        agent.quiescent_at = k
    await until(lambda: rig.published(FaultRecord, rig.cli.keys.fault) != [])
    assert rig.fake("agent/3").returncode == -signal.SIGKILL
    asked = slow.asked
    await until(lambda: slow.asked >= asked + 3)
    assert rig.published(Release, rig.cli.keys.hold) == []  # not while agent 1 waits for it
    slow.sees["agent/3"] = False
    await until(lambda: rig.published(Release, rig.cli.keys.hold) != [])
    ((fault_at, fault),) = rig.published(FaultRecord, rig.cli.keys.fault)
    ((release_at, release),) = rig.published(Release, rig.cli.keys.hold)
    assert (fault.message.action, fault.message.target, fault.message.t) == ("kill", "agent/3", 2.0)
    assert release.message == Release(k) and fault_at < release_at
    await until(lambda: plant.control == [Release(k)])
    assert (await rig.status()).released == [k]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
async def test_a_fault_at_t_0_waits_for_the_plants_first_clock(launch, mode) -> None:
    """Before, a kill at t = 0 was carried out as soon as everyone was up, before the plant
    (which waits for every member before its stream) had seen the agent: in one run of two
    it then waited for the dead agent until the stall cut the run off, with no estimate."""
    rig = await launch(mode, [Fault(0.0, "kill", "agent/2")])
    for agent in rig.agents:
        agent.quiescent_at = 0  # at rest at sample 0, as agents are before the stream
    await asyncio.sleep(0.3)
    assert rig.fake("agent/2").returncode is None
    assert rig.published(FaultRecord, rig.cli.keys.fault) == []
    rig.fake("plant/0").tick(0, rig.design.h)
    await until(lambda: rig.published(FaultRecord, rig.cli.keys.fault) != [])
    assert rig.fake("agent/2").returncode == -signal.SIGKILL


async def test_a_scripted_plant_restart_in_lockstep(launch) -> None:
    rig = await launch(
        "lockstep", [Fault(2.0, "restart", "plant/0"), Fault(5.0, "kill", "agent/1")]
    )
    k = 2000
    old = rig.fake("plant/0")
    for agent in rig.agents:
        agent.quiescent_at = k
    old.tick(k, rig.design.h)
    await until(lambda: rig.published(Release, rig.cli.keys.hold) != [])
    new = rig.fake("plant/0")
    assert new is not old and old.returncode == -signal.SIGKILL
    assert old.signals == [signal.SIGCONT, signal.SIGKILL]
    assert "--expect-recorder" not in new.argv
    assert new.argv[new.argv.index("--hold-at") + 1] == "5.0"  # the holds still to come
    assert new.argv.count("--connect") == len(MEMBERS)  # the others and the launcher
    ((fault_at, fault),) = rig.published(FaultRecord, rig.cli.keys.fault)
    ((release_at, release),) = rig.published(Release, rig.cli.keys.hold)
    assert fault.message.detail == f"restart plant/0 (pid {new.pid})" and fault.message.t == 2.0
    assert release.message == Release(k) and fault_at < release_at
    await until(lambda: new.control == [Release(k)])  # the new plant hears it
    state = (await rig.status()).members["plant/0"]
    assert (state.starts, state.running, state.alive) == (2, True, True)
    assert not rig.swarm.pending_restart and rig.fake("agent/1").returncode is None
    rig.interrupted.set()
    assert (await rig.end()).ended == "interrupted"
