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
from hobs.protocol.control import Command, CommandReply, TopologyStatus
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
