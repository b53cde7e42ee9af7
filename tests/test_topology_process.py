"""The topology controller process on the in-memory bus: the graph it publishes, the
commands it takes, refuses or rejects, and agents that die and come back."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

import pytest

from hobs.core.design import Design
from hobs.node.memory import MemoryBus
from hobs.node.port import Port
from hobs.protocol.control import Command, CommandReply, PlantStatus, TopologyStatus
from hobs.protocol.messages import Clock, GraphUpdate, Wire
from hobs.topology import process as topology
from tests.conftest import example

SWARM = "demo"
BOUND = 1.0
"""Seconds any one wait of these tests may take (each takes milliseconds)."""


@pytest.fixture(scope="module")
def design() -> Design:
    return example("resilient4")


@dataclass
class Graphs:
    """Every graph update published, as a listener hears them."""

    updates: list[GraphUpdate] = field(default_factory=list)
    arrived: asyncio.Event = field(default_factory=asyncio.Event)

    def take(self, update: GraphUpdate) -> None:
        self.updates.append(update)
        self.arrived.set()

    async def until(self, check: Callable[[GraphUpdate], bool]) -> GraphUpdate:
        """The first update (already heard or to come) for which ``check`` holds."""
        async with asyncio.timeout(BOUND):
            seen = 0
            while True:
                for update in self.updates[seen:]:
                    if check(update):
                        return update
                seen = len(self.updates)
                self.arrived.clear()
                await self.arrived.wait()


@dataclass
class Swarm:
    bus: MemoryBus
    wire: Wire
    port: Port
    """The topology controller's port."""
    cli: Port
    plant: Port
    graphs: Graphs
    task: asyncio.Task
    h: float
    """The plant's sampling period (for the clock's sample index)."""

    async def status(self) -> TopologyStatus:
        status = await self.cli.status_of("topology/0")
        assert isinstance(status, TopologyStatus)
        return status

    async def command(self, cmd: Command) -> CommandReply:
        (reply,) = await self.cli.query(self.wire.keys.command, CommandReply, cmd)
        return reply

    async def command_payload(self, payload: bytes) -> CommandReply:
        ((key, body),) = await self.cli.query_payloads(self.wire.keys.command, payload)
        return self.cli.decode(CommandReply, key, body)

    def clock(self, t: float) -> None:
        k = round(t / self.h)
        self.plant.publish(self.wire.keys.clock, Clock(k, t, "lockstep", 1.0, 0.0))


@pytest.fixture
async def swarm(design: Design) -> AsyncIterator[Swarm]:
    bus = MemoryBus()
    wire = Wire.of(SWARM, design)
    listener = bus.port(wire, "recorder", 0)
    graphs = Graphs()
    listener.subscribe(wire.keys.graph, GraphUpdate, graphs.take)
    port = bus.port(wire, "topology", 0)
    task = asyncio.create_task(topology.run(port, design))
    async with asyncio.timeout(BOUND):
        await port.ready_event.wait()
    cli, plant = bus.port(wire, "cli", 0), bus.port(wire, "plant", 0)
    s = Swarm(bus, wire, port, cli, plant, graphs, task, design.h)
    yield s
    port.stop()
    async with asyncio.timeout(BOUND):
        await task


def agent(s: Swarm, label: int) -> Port:
    """A fake agent that is alive (its token declared)."""
    port = s.bus.port(s.wire, "agent", label)
    port.ready()
    return port


async def test_the_config_graph_goes_out_at_start_and_the_controller_is_alive(
    swarm: Swarm, design: Design
) -> None:
    first = await swarm.graphs.until(lambda u: bool(u.versions))
    (version,) = first.versions
    assert (version.version, version.at, version.reason, version.absent) == (1, 0.0, "config", [])
    assert version.neighbors == [[1, 2, 3], [1, 2, 3, 4], [1, 2, 3, 4], [2, 3, 4]]
    assert first.horizon == 2 * design.T
    assert "topology/0" in await swarm.cli.alive_now()
    status = await swarm.status()
    assert (status.versions, status.graph_version, status.horizon) == (1, 1, 2 * design.T)
    assert (status.changes, status.refused, status.rejected) == ([], 0, {})
    # a process joining late asks for the graph and gets the same version
    (snapshot,) = await swarm.cli.query(swarm.wire.keys.graph, GraphUpdate)
    assert snapshot.versions == [version] and snapshot.horizon == first.horizon


async def test_an_accepted_command_is_answered_with_when_it_applies_and_published(
    swarm: Swarm,
) -> None:
    reply = await swarm.command(Command("remove", 1))
    # the horizon is 2 s: the first window after it opens at 3 T - tau = 2.5 s
    assert reply == CommandReply(True, "remove agent 1 from t = 2.5 s", 2.5)
    reply = await swarm.command(Command("set", 4, [3, 4], at=5.0))
    assert reply == CommandReply(True, "set N_4 = [3, 4] from t = 5 s", 5.0)
    status = await swarm.status()
    assert status.changes == ["remove agent 1 from t = 2.5 s", "set N_4 = [3, 4] from t = 5 s"]
    assert status.refused == 0
    swarm.clock(1.0)  # the horizon moves to 3 s: the removal is published
    update = await swarm.graphs.until(lambda u: any(v.absent for v in u.versions))
    (version,) = update.versions
    assert (version.version, version.at, version.absent) == (2, 2.5, [1])
    assert version.reason == "remove agent 1"
    assert version.neighbors == [[1], [2, 3, 4], [2, 3, 4], [2, 3, 4]]


async def test_a_refused_command_says_why_and_is_counted(swarm: Swarm) -> None:
    # without agent 2, agent 1 hears only 3 and agent 4 only 3: still strongly connected,
    # but also without 3, nobody reaches 1 from 4
    assert (await swarm.command(Command("remove", 2))).ok
    reply = await swarm.command(Command("remove", 3))
    assert not reply.ok and reply.at is None
    assert reply.message.startswith("the graph from t = 2.5 s would not be strongly connected")
    reply = await swarm.command(Command("add", 4))
    assert reply == CommandReply(False, "agent 4 is already in the graph at t = 2.5 s")
    reply = await swarm.command(Command("set", 1, [1, 2], at=-5.0))
    assert not reply.ok and reply.at == -5.0  # the time asked for (its --json showed null)
    status = await swarm.status()
    assert status.refused == 3 and status.changes == ["remove agent 2 from t = 2.5 s"]
    assert status.rejected == {}


async def test_an_agent_that_dies_leaves_the_graph_and_is_added_when_it_comes_back(
    swarm: Swarm,
) -> None:
    agents = {label: agent(swarm, label) for label in (1, 2, 3, 4)}
    async with asyncio.timeout(BOUND):
        while (await swarm.status()).alive != [1, 2, 3, 4]:
            pass
    swarm.bus.kill(agents[2])
    status = await swarm.status()  # delivered after the token went
    assert status.alive == [1, 3, 4]
    assert status.changes == ["remove agent 2 from t = 2.5 s (agent 2 died)"]
    swarm.clock(1.0)
    gone = await swarm.graphs.until(lambda u: any(v.absent == [2] for v in u.versions))
    assert [(v.at, v.absent, v.neighbors[1]) for v in gone.versions] == [(2.5, [2], [2])]
    agent(swarm, 2)
    status = await swarm.status()
    assert status.alive == [1, 2, 3, 4]
    assert status.changes[1:] == ["add agent 2 from t = 3.5 s (agent 2 came back)"]
    swarm.clock(2.0)
    back = await swarm.graphs.until(lambda u: any(v.reason == "add agent 2" for v in u.versions))
    (version,) = back.versions
    assert (version.version, version.at, version.absent) == (3, 3.5, [])
    assert version.neighbors == [[1, 2, 3], [1, 2, 3, 4], [1, 2, 3, 4], [2, 3, 4]]


async def test_a_replayed_command_is_rejected_as_stale_and_not_applied_twice(
    swarm: Swarm,
) -> None:
    payload = swarm.cli.encode(Command("set", 1, [1, 2]))
    first = await swarm.command_payload(payload)
    assert first == CommandReply(True, "set N_1 = [1, 2] from t = 2.5 s", 2.5)
    again = await swarm.command_payload(payload)
    assert not again.ok and again.message.startswith("rejected: stale: command number")
    status = await swarm.status()
    assert status.rejected == {"stale": 1}
    assert status.changes == ["set N_1 = [1, 2] from t = 2.5 s"] and status.refused == 0


@pytest.mark.parametrize(
    ("cmd", "why"),
    [
        (Command("explode", 1), "rejected: malformed: operation 'explode'"),
        (Command("remove", 99), "rejected: malformed: agent: agent labels must be 1..4"),
        (Command("set", 1, [1, 7]), "rejected: malformed: neighbors: agent labels must be 1..4"),
    ],
)
async def test_a_malformed_command_is_rejected_and_counted(
    swarm: Swarm, cmd: Command, why: str
) -> None:
    reply = await swarm.command(cmd)
    assert reply == CommandReply(False, why)
    status = await swarm.status()
    assert status.rejected == {"malformed": 1}
    assert (status.changes, status.refused, status.versions) == ([], 0, 1)


async def test_a_command_from_a_member_that_may_not_send_one_is_rejected(swarm: Swarm) -> None:
    rogue = swarm.bus.port(swarm.wire, "agent", 3)
    (reply,) = await rogue.query(swarm.wire.keys.command, CommandReply, Command("remove", 1))
    assert not reply.ok and reply.message == "rejected: sender: command from 'agent/3'"
    status = await swarm.status()
    assert status.rejected == {"sender": 1} and status.changes == []


async def start(bus: MemoryBus, wire: Wire, design: Design, run_dir) -> tuple[Port, asyncio.Task]:
    """A topology controller journaling in ``run_dir``, up (its token declared)."""
    port = bus.port(wire, "topology", 0)
    task = asyncio.create_task(topology.run(port, design, run_dir))
    async with asyncio.timeout(BOUND):
        await port.ready_event.wait()
    return port, task


async def stop(bus: MemoryBus, port: Port, task: asyncio.Task) -> None:
    """The controller ends as a killed process does: its token and queryables go."""
    port.stop()
    async with asyncio.timeout(BOUND):
        await task
    bus.kill(port)


async def test_a_restarted_controller_goes_on_from_the_swarms_graph_not_the_configs(
    swarm: Swarm, design: Design, tmp_path
) -> None:
    """What a killed controller published and accepted is taken up by the next one: the
    versions keep their numbers, a change accepted for later still comes, the horizon never
    goes back, and the stream's position comes from the plant's status, since a lockstep
    plant that waits for its agents sends no clock (the restarted controller's horizon stood
    at 2 s while the agents, at event 29, waited for it: the run stalled)."""
    await stop(swarm.bus, swarm.port, swarm.task)
    bus, wire = swarm.bus, swarm.wire
    port, task = await start(bus, wire, design, tmp_path)
    agents = {label: agent(swarm, label) for label in (1, 2, 3, 4)}
    async with asyncio.timeout(BOUND):
        while (await swarm.status()).alive != [1, 2, 3, 4]:
            pass
    assert (await swarm.command(Command("set", 1, [1, 2], at=3.0))).ok
    assert (await swarm.command(Command("set", 1, [1, 3], at=9.0))).ok
    swarm.clock(2.0)  # horizon 4 s: the first change is published, the second is to come
    await swarm.graphs.until(lambda u: u.horizon == 4.0)
    before = await swarm.status()
    assert (before.versions, before.horizon) == (2, 4.0)
    await stop(bus, port, task)
    bus.kill(agents[4])  # dies while there is no controller
    t_plant = 8.0
    swarm.plant.serve_status(
        lambda common: PlantStatus(
            **common,
            sample=round(t_plant / design.h),
            t=t_plant,
            total=0,
            waiting_for=[],
            held_at=None,
        )
    )
    swarm.graphs.updates.clear()
    port, task = await start(bus, wire, design, tmp_path)
    try:
        again = await swarm.graphs.until(lambda u: bool(u.versions))
        assert [v.version for v in again.versions] == [1, 2] and again.horizon == 4.0
        # no clock comes: the plant's status says where the stream is
        caught_up = await swarm.graphs.until(lambda u: u.horizon == t_plant + 2 * design.T)
        assert [(v.version, v.at, v.reason) for v in caught_up.versions] == [
            (3, 9.0, "set N_1 = [1, 3]")
        ]
        status = await swarm.status()
        assert status.taken_up == str(tmp_path / "topology.journal")
        assert status.changes[:2] == before.changes
        assert status.changes[2:] == ["remove agent 4 from t = 10.5 s (agent 4 died)"]
        assert status.alive == [1, 2, 3]
        reply = await swarm.command(Command("set", 2, [1, 2], at=15.0))
        assert reply == CommandReply(True, "set N_2 = [1, 2] from t = 15 s", 15.0)
        swarm.clock(14.0)
        later = await swarm.graphs.until(lambda u: u.horizon == 16.0)
        assert [(v.version, v.at) for v in later.versions] == [(4, 10.5), (5, 15.0)]
        (snapshot,) = await swarm.cli.query(wire.keys.graph, GraphUpdate)
        assert [v.version for v in snapshot.versions] == [1, 2, 3, 4, 5]
    finally:
        await stop(bus, port, task)
    swarm.task = asyncio.create_task(asyncio.sleep(0))  # the fixture's teardown stops nothing


def test_a_journal_cut_short_by_a_kill_reads_and_a_corrupt_one_is_named(tmp_path) -> None:
    from hobs.topology import journal

    path = tmp_path / journal.FILENAME
    book = journal.Journal(path)
    book.append(journal.Entry(horizon=2.0), journal.Entry(removed=[3]))
    book.close()
    with path.open("ab") as f:
        f.write(b'{"horizon": 2.')  # the kill came in the middle of a line
    assert journal.read(path) == [journal.Entry(horizon=2.0), journal.Entry(removed=[3])]
    path.write_text('{"horizon": 2.0}\n{"horizon": "soon"}\n{"horizon": 3.0}\n')
    with pytest.raises(journal.JournalError) as exc:
        journal.read(path)
    assert str(exc.value) == f"{path}, line 2: malformed: horizon is not a number"
