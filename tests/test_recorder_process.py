"""The recorder process on the in-memory bus: what the swarm publishes ends up in
``RUN/recording.db``; faults only from the launcher, each once; a pause past the lease
is recorded as such."""

from __future__ import annotations

import asyncio
import contextlib
import sqlite3
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from hobs.core.design import Design
from hobs.node.memory import MemoryBus
from hobs.node.port import Port
from hobs.protocol.control import FaultRecord, RecorderStatus
from hobs.protocol.messages import Clock, Estimate, GraphUpdate, GraphVersion, Truth, Wire
from hobs.recorder import process as recorder
from hobs.recorder.store import Recording
from tests.conftest import example

SWARM = "demo"
BOUND = 1.0
"""Seconds any one wait of these tests may take (each takes milliseconds)."""
CONFIG = "name = 'resilient4'\n"
NEIGHBORS = [[1, 2, 3], [1, 2, 3, 4], [1, 2, 3, 4], [2, 3, 4]]


@pytest.fixture(scope="module")
def design() -> Design:
    return example("resilient4")


@dataclass
class Run:
    bus: MemoryBus
    wire: Wire
    port: Port
    """The recorder's port."""
    out: Path
    task: asyncio.Task
    cli: Port

    def member(self, role: str, ident: int = 0) -> Port:
        return self.bus.port(self.wire, role, ident)

    async def status(self) -> RecorderStatus:
        """The recorder's status; it answers after everything published before."""
        status = await self.cli.status_of("recorder/0")
        assert isinstance(status, RecorderStatus)
        return status

    async def stop(self) -> RecorderStatus:
        """Stop the recorder (its last write) and return its final status."""
        await self.status()  # every message published so far is in
        self.port.stop()
        async with asyncio.timeout(BOUND):
            await self.task
        return await self.status()

    def rows(self, table: str) -> list[tuple]:
        with contextlib.closing(sqlite3.connect(self.out / "recording.db")) as conn:
            return conn.execute(f"SELECT * FROM {table} ORDER BY rowid").fetchall()


@pytest.fixture
async def run(design: Design, tmp_path: Path) -> AsyncIterator[Run]:
    bus = MemoryBus()
    wire = Wire.of(SWARM, design)
    port = bus.port(wire, "recorder", 0)
    out = tmp_path / "run"
    task = asyncio.create_task(
        recorder.run(port, design, recorder.RecorderSettings(out, CONFIG, speed=2.0))
    )
    async with asyncio.timeout(BOUND):
        await port.ready_event.wait()
    r = Run(bus, wire, port, out, task, bus.port(wire, "cli", 0))
    yield r
    if not task.done():
        port.stop()
        async with asyncio.timeout(BOUND):
            await task


def fault(detail: str = "kill agent/2 (pid 4242)") -> FaultRecord:
    return FaultRecord("kill", "agent/2", detail, 1_700_000_000.5)


async def test_what_the_swarm_publishes_is_recorded_and_counted(run: Run, design: Design) -> None:
    keys, n = run.wire.keys, design.n
    plant, topology, launcher = run.member("plant"), run.member("topology"), run.member("launcher")
    agents = {i: run.member("agent", i) for i in (1, 2)}
    for k in range(3):
        plant.publish(keys.truth, Truth(k, k * design.h, np.full(n, float(k))))
    plant.publish(keys.clock, Clock(2, 2 * design.h, "lockstep", 1.0, 0.0))
    agents[1].publish(keys.estimate(1), Estimate(1, 1, design.T, np.ones(n)))
    agents[2].publish(keys.estimate(2), Estimate(2, 1, design.T, np.full(n, 2.0)))
    agents[2].publish(keys.estimate(2), Estimate(2, 2, 2 * design.T, np.full(n, 3.0)))
    config = GraphVersion(1, 0.0, NEIGHBORS, [], "config")
    removal = GraphVersion(2, 2.5, [[1], [2, 3, 4], [2, 3, 4], [2, 3, 4]], [1], "remove agent 1")
    topology.publish(keys.graph, GraphUpdate([config, removal], 3.0))
    launcher.publish(keys.fault, fault())
    agents[1].ready()
    agents[2].ready()
    launcher.ready()  # the launcher's own token is no member's
    run.bus.kill(agents[2])
    status = await run.status()
    assert status.estimates == {"1": 1, "2": 2}
    assert status.t == 2 * design.h and status.rejected == {}
    status = await run.stop()
    # 6 meta, 3 truth, 3 estimates, 2 graph, 2 faults (the removal, the kill), 4 membership
    assert (status.written, status.pending, status.lost, status.after_close) == (20, 0, 0, 0)
    assert status.path == str(run.out / "recording.db") and not status.degraded

    recording = Recording(run.out)
    assert recording.meta["config"] == CONFIG and recording.meta["swarm"] == SWARM
    assert (recording.meta["mode"], recording.meta["speed"]) == ("lockstep", "2.0")
    assert recording.truth_k.tolist() == [0, 1, 2]
    assert recording.truth_x[2].tolist() == [2.0] * n
    assert [(j, a, t) for j, a, t, _ in recording.estimates] == [
        (1, 1, design.T),
        (1, 2, design.T),
        (2, 2, 2 * design.T),
    ]
    assert np.frombuffer(recording.estimates[2][3], "<f8").tolist() == [3.0] * n
    assert [(g["version"], g["at"], g["absent"], g["reason"]) for g in recording.graph] == [
        (1, 0.0, [], "config"),
        (2, 2.5, [1], "remove agent 1"),
    ]
    assert recording.graph[0]["neighbors"] == NEIGHBORS
    faults = [(kind, t, detail) for _, t, kind, detail in run.rows("faults")]
    assert faults == [("graph", 2.5, "remove agent 1"), ("kill", 2 * design.h, fault().detail)]
    assert run.rows("faults")[1][0] == fault().wall
    membership = [(role, ident, alive) for _, _, role, ident, alive in run.rows("membership")]
    assert membership == [("recorder", 0, 1), ("agent", 1, 1), ("agent", 2, 1), ("agent", 2, 0)]


async def test_a_replayed_fault_is_stale_and_recorded_once(run: Run) -> None:
    launcher = run.member("launcher")
    payload = launcher.publish(run.wire.keys.fault, fault())
    launcher.publish_payload(run.wire.keys.fault, payload)
    launcher.publish(run.wire.keys.fault, fault("restart agent/2 (pid 4243)"))
    assert (await run.status()).rejected == {"stale": 1}
    await run.stop()
    assert [detail for *_, detail in run.rows("faults")] == [
        "kill agent/2 (pid 4242)",
        "restart agent/2 (pid 4243)",
    ]


async def test_a_fault_from_anyone_but_the_launcher_is_rejected(run: Run) -> None:
    for role, ident in (("cli", 0), ("agent", 1), ("plant", 0)):
        run.member(role, ident).publish(run.wire.keys.fault, fault(f"from {role}"))
    assert (await run.status()).rejected == {"sender": 3}
    await run.stop()
    assert run.rows("faults") == []


async def test_a_topology_that_comes_up_late_is_asked_for_its_graph(run: Run) -> None:
    topology = run.member("topology")
    update = GraphUpdate([GraphVersion(1, 0.0, NEIGHBORS, [], "config")], 2.0)
    topology.queryable(run.wire.keys.graph, lambda q: q.reply(run.wire.keys.graph, update))
    topology.ready()
    async with asyncio.timeout(BOUND):  # 6 meta, 2 membership rows, then the graph's
        while (status := await run.status()).written + status.pending < 9:
            pass
    await run.stop()
    assert [(v, reason) for v, _, _, _, reason in run.rows("graph")] == [(1, "config")]


@pytest.fixture
def unflushed(monkeypatch: pytest.MonkeyPatch) -> None:
    """Rows stay queued until the recorder stops (a pause drops queued rows only)."""
    monkeypatch.setattr(recorder, "FLUSH_EVERY", 60.0)


@pytest.mark.usefixtures("unflushed")
async def test_a_pause_past_the_lease_is_recorded_and_the_links_going_are_not(run: Run) -> None:
    agent = run.member("agent", 3)
    agent.ready()
    await run.status()  # its arrival is queued
    before = time.time()
    with run.port.lock:
        run.port.paused(0.95)  # as the heartbeat does after a SIGSTOP
    run.bus.kill(agent)  # the links going and coming back on the thaw
    run.member("agent", 3).ready()
    status = await run.status()
    assert (status.pauses, status.paused_s) == (1, 0.95)
    await run.stop()
    ((wall, t, kind, detail),) = run.rows("faults")
    assert (kind, t) == ("paused", 0.0)
    assert detail == "the recorder did not run for 0.95 s: what was sent meanwhile is missing"
    assert before - 0.95 <= wall <= time.time() - 0.95
    # the arrival came in just before the pause was noticed (on the thaw): dropped too
    assert [r[2:] for r in run.rows("membership")] == []


@pytest.mark.usefixtures("unflushed")
async def test_a_short_pause_loses_nothing(run: Run) -> None:
    agent = run.member("agent", 3)
    agent.ready()
    await run.status()
    with run.port.lock:
        run.port.paused(0.5)
    run.bus.kill(agent)
    await run.stop()
    assert run.rows("faults") == []
    assert [r[2:] for r in run.rows("membership")] == [
        ("recorder", 0, 1),
        ("agent", 3, 1),
        ("agent", 3, 0),
    ]
