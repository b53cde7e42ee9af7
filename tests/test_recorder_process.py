"""The recorder process on the in-memory bus: what the swarm publishes ends up in
``RUN/recording.db``; faults only from the launcher, each once; a pause past the lease
is recorded as such; with a live view, every row recorded is served too."""

from __future__ import annotations

import asyncio
import contextlib
import sqlite3
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hobs.core.design import Design
from hobs.node.memory import MemoryBus
from hobs.node.port import Port
from hobs.node.runtime import HEARTBEAT
from hobs.protocol.control import FaultRecord, RecorderStatus
from hobs.protocol.messages import Clock, Estimate, GraphUpdate, GraphVersion, Truth, Wire
from hobs.recorder import process as recorder
from hobs.recorder.store import COLUMNS, Recording
from hobs.report import channels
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
        columns = ", ".join(name for name, _ in COLUMNS[table])  # not the checksum
        with contextlib.closing(sqlite3.connect(self.out / "recording.db")) as conn:
            return conn.execute(f"SELECT {columns} FROM {table} ORDER BY rowid").fetchall()


@dataclass
class ListSink:
    """A live view that keeps what it is sent: ``(topic, message, t)`` in order."""

    topics: dict[str, str] = field(default_factory=dict)
    sent: list[tuple[str, dict[str, Any], float]] = field(default_factory=list)

    def advertise(self, topics: dict[str, str]) -> None:
        self.topics |= topics

    def log(self, topic: str, message: dict[str, Any], t: float) -> None:
        assert topic in self.topics, topic
        self.sent.append((topic, message, t))

    def close(self) -> None:
        pass

    def on(self, topic: str) -> list[dict[str, Any]]:
        return [message for to, message, _ in self.sent if to == topic]


@contextlib.asynccontextmanager
async def recording(design: Design, out: Path, live: ListSink | None = None) -> AsyncIterator[Run]:
    """A recorder on a fresh in-memory bus, writing to ``out`` (serving ``live``)."""
    bus = MemoryBus()
    wire = Wire.of(SWARM, design)
    port = bus.port(wire, "recorder", 0)
    settings = recorder.RecorderSettings(out, CONFIG, speed=2.0)
    task = asyncio.create_task(recorder.run(port, design, settings, live))
    async with asyncio.timeout(BOUND):
        await port.ready_event.wait()
    yield Run(bus, wire, port, out, task, bus.port(wire, "cli", 0))
    if not task.done():
        port.stop()
        async with asyncio.timeout(BOUND):
            await task


@pytest.fixture
async def run(design: Design, tmp_path: Path) -> AsyncIterator[Run]:
    async with recording(design, tmp_path / "run") as r:
        yield r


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
    # 7 meta, 3 truth, 3 estimates, 2 graph, 2 faults (the removal, the kill), 4 membership
    assert (status.written, status.pending, status.lost, status.after_close) == (21, 0, 0, 0)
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
    async with asyncio.timeout(BOUND):  # 7 meta, 2 membership rows, then the graph's
        while (status := await run.status()).written + status.pending < 10:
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


async def test_a_thawed_recorder_writes_none_of_its_links_going_before_its_heartbeat_notices(
    run: Run,
) -> None:
    """On the thaw the tokens of every member go (its own links, dropped by the others)
    and its flush timer may fire before its heartbeat does: those rows were written, and the
    summary said that every agent was gone (not_observable). The recorder sees the pause
    itself on the first of them, records it once, and none of them."""
    agents = [run.member("agent", i) for i in (1, 2)]
    for agent in agents:
        agent.ready()
    await run.status()
    await asyncio.sleep(3 * recorder.FLUSH_EVERY)  # written, well before the pause
    beat = run.port.last_beat = time.monotonic() - 1.5  # its heartbeat last ticked 1.5 s ago
    for agent in agents:
        run.bus.kill(agent)  # the links going, seen on the thaw
    await asyncio.sleep(3 * recorder.FLUSH_EVERY)  # the flush timer fires first
    with run.port.lock:  # then the heartbeat notices, from the same last tick
        run.port.paused(time.monotonic() - beat - HEARTBEAT)
    await run.stop()
    assert [kind for _, _, kind, _ in run.rows("faults")] == ["paused"]
    assert [r[2:] for r in run.rows("membership")] == [
        ("recorder", 0, 1),
        ("agent", 1, 1),
        ("agent", 2, 1),
    ]


async def test_a_recorder_started_again_dates_what_it_sees_first_from_the_recording(
    design: Design, tmp_path: Path
) -> None:
    """A recorder cut off and started again in realtime saw every member's token at t = 0
    (it had no clock yet): a departure its predecessor recorded at t = 10 then came back
    before it left, and the summary had that agent gone to the end. It goes on from the
    latest time the recording holds until the swarm's clock says more."""
    out = tmp_path / "run"
    async with recording(design, out) as first:
        plant = first.member("plant")
        plant.publish(first.wire.keys.truth, Truth(10_000, 10.0, np.ones(design.n)))
        await first.stop()
    async with recording(design, out) as again:
        again.member("agent", 2).ready()
        await again.stop()
        rows = again.rows("membership")
    assert [(t, role, i, up) for _, t, role, i, up in rows][-2:] == [
        (10.0, "recorder", 0, 1),
        (10.0, "agent", 2, 1),
    ]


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


async def test_the_live_view_serves_every_row_recorded_and_the_errors(
    design: Design, tmp_path: Path
) -> None:
    live = ListSink()
    E, n, T = design.event_samples, design.n, design.T
    async with recording(design, tmp_path / "run", live) as run:
        keys = run.wire.keys
        plant, agent, launcher = run.member("plant"), run.member("agent", 2), run.member("launcher")
        agent.publish(keys.estimate(2), Estimate(2, 1, T, np.full(n, 2.0)))  # before x(t_1)
        for k in (0, 10, E, 2 * E):
            plant.publish(keys.truth, Truth(k, k * design.h, np.full(n, 1.0 + k)))
        agent.publish(keys.estimate(2), Estimate(2, 2, 2 * T, np.full(n, 3.0)))  # after x(t_2)
        removal = GraphVersion(2, 2.5, [[1], [2, 3, 4], [2, 3, 4], [2, 3, 4]], [1], "remove 1")
        run.member("topology").publish(keys.graph, GraphUpdate([removal], 3.0))
        launcher.publish(keys.fault, fault())
        agent.ready()
        await run.stop()
    assert live.topics == channels.topics([1, 2, 3, 4])
    recorded = Recording(run.out)
    truth = [(m["k"], m["t"], m["x"]) for m in live.on(channels.TRUTH)]
    assert truth == [
        (k, t, x.tolist())
        for k, t, x in zip(recorded.truth_k, recorded.truth_t, recorded.truth_x, strict=True)
    ]
    served = [(m["j"], m["t"], m["x"], m["wall"]) for m in live.on(channels.estimate(2))]
    assert served == [
        (j, t, np.frombuffer(x, "<f8").tolist(), wall) for j, _, t, x, wall in run.rows("estimates")
    ]
    # each error once, whether the estimate or the true state came first
    errors = [(m["j"], m["t"], m["error"], m["relative"]) for m in live.on(channels.error(2))]
    x1, x2 = np.full(n, 1.0 + E), np.full(n, 1.0 + 2 * E)
    e1, e2 = np.linalg.norm(2.0 - x1), np.linalg.norm(3.0 - x2)
    assert errors == [(1, T, e1, e1 / np.linalg.norm(x1)), (2, 2 * T, e2, e2 / np.linalg.norm(x2))]
    assert [(m["version"], m["absent"], m["reason"]) for m in live.on(channels.GRAPH)] == [
        (2, [1], "remove 1")
    ]
    assert [(m["kind"], m["t"], m["detail"]) for m in live.on(channels.FAULTS)] == [
        (kind, t, detail) for _, t, kind, detail in run.rows("faults")
    ]
    assert live.on(channels.MEMBERSHIP) == [
        channels.membership_message(wall, t, role, ident, bool(alive))
        for wall, t, role, ident, alive in run.rows("membership")
    ]
    assert all(t == message.get("t", message.get("at")) for _, message, t in live.sent)


class BrokenSink(ListSink):
    def log(self, topic: str, message: dict[str, Any], t: float) -> None:
        raise RuntimeError("the live view broke")


async def test_a_live_view_that_fails_stops_and_the_recording_goes_on(
    design: Design, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    async with recording(design, tmp_path / "run", BrokenSink()) as run:
        plant = run.member("plant")
        for k in range(3):
            plant.publish(run.wire.keys.truth, Truth(k, k * design.h, np.ones(design.n)))
        status = await run.stop()
    assert status.written == 7 + 1 + 3  # meta, its own arrival, the truth
    assert Recording(run.out).truth_k.tolist() == [0, 1, 2]
    assert caplog.text.count("the live view failed and is stopped") == 1


async def test_an_estimate_sent_before_the_recorder_was_heard_is_asked_for_and_recorded(
    run: Run, design: Design
) -> None:
    """CI: agent 2's estimate of event 1 went out before its session knew of the recorder's
    subscription, and the recording had a hole where the run summary said nothing. The
    next estimate shows the gap; the recorder asks the agent, which answers with its last
    ones, and the hole is filled (once)."""
    from hobs.agent.process import AgentSettings, AgentShell

    port = run.member("agent", 2)
    shell = AgentShell(port, design, AgentSettings(2))
    port.queryable(run.wire.keys.estimate(2), shell.on_estimate_query)
    first = Estimate(2, 1, 1.0, np.arange(1.0, design.n + 1))
    shell.estimates[1] = port.encode(first)  # sent, and not heard by the recorder
    shell.publish_estimate(2, 2.0, -np.arange(1.0, design.n + 1))
    async with asyncio.timeout(BOUND):
        while len(run.rows("estimates")) < 2:
            await run.status()
    await run.stop()
    rows = {(j, agent): np.frombuffer(x) for j, agent, _, x, _ in run.rows("estimates")}
    assert sorted(rows) == [(1, 2), (2, 2)]
    assert rows[(1, 2)].tolist() == first.x.tolist()
