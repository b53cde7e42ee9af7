"""The agent's rules that make lockstep faults reproducible, on the in-memory fake transport:
quiescence, partitions, a fresh start after being cut off, the roll call of a joiner."""

from __future__ import annotations

import time

import numpy as np

from hobs.agent.node import AgentNode
from hobs.core.estimator import propagator
from hobs.core.plant import Plant
from hobs.protocol.messages import Z
from hobs.topology.controller import Controller
from tests.conftest import example
from tests.test_protocol import FakeTransport, NoOutputs


class Swarm:
    """Nodes of every agent on a fake transport, fed samples block by block up to a sample."""

    def __init__(self, name: str = "paper", duration: float = 8.0, separated=()) -> None:
        self.design = d = example(name, run={"duration": duration})
        self.transport = FakeTransport()
        self.separated = {frozenset(p) for p in separated}
        self.controller = Controller(d)
        self.plant = Plant(d)
        self.splits = np.cumsum([a.s_i for a in d.agents])[:-1]
        for a in d.agents:
            self.transport.nodes[a.id] = AgentNode(d, a.id, True, self.transport.for_agent(a.id))
        update = self.controller.advance(0.0)
        for node in self.nodes:
            node.alive = set(self.transport.nodes) - {node.id}
            node.on_graph(update)
            node.start()

    @property
    def nodes(self) -> list[AgentNode]:
        return list(self.transport.nodes.values())

    def pump(self) -> None:
        queue = self.transport.queue
        while queue:
            msg = queue.pop(0)
            for i, node in self.transport.nodes.items():
                if i != msg.agent and frozenset((i, msg.agent)) not in self.separated:
                    node.on_z(msg)

    def stream_to(self, k: int) -> None:
        self.pump()
        while self.plant.k < k:
            k0 = self.plant.k
            _, ys = self.plant.advance(min(50, k - k0))
            for a, y in zip(self.design.agents, np.split(ys, self.splits, axis=1), strict=True):
                if a.id in self.transport.nodes:  # a node taken away gets no samples
                    self.transport.nodes[a.id].on_samples(k0, y)
            update = self.controller.advance(self.plant.k * self.design.h)
            for node in self.nodes:
                if update is not None:
                    node.on_graph(update)
            self.pump()


def test_at_a_hold_every_agent_comes_to_rest_at_its_sample_once_the_z_are_in() -> None:
    swarm = Swarm()
    swarm.stream_to(5000)
    assert [n.quiescent_at() for n in swarm.nodes] == [5000, 5000, 5000]
    assert {n.event for n in swarm.nodes} == {6}  # event 5 is done: its window was complete
    # the same instant with agent 2's z(0) of event 6 still on its way to agent 1: not at rest
    node = swarm.transport.nodes[1]
    z0 = node.inbox[(6, 0)].pop(2)
    assert node.quiescent_at() is None
    node.on_z(Z(2, 6, 0, 5.5, z0))
    assert node.quiescent_at() == 5000
    # in the middle of a window an agent that still waits for z is not at rest either
    swarm.transport.queue.clear()
    assert Swarm().transport.nodes[1].quiescent_at() is None  # it has not all z(0) of event 1


def test_a_partition_is_not_waited_for_in_lockstep() -> None:
    """Agents 1 and 3 are never neighbours in paper.toml; separating 2 from 3 leaves agent 3
    alone. Without the partition known to the nodes they wait for each other for ever."""
    stuck = Swarm(separated=[(2, 3)])
    stuck.stream_to(3000)
    assert not all(n.finished for n in stuck.nodes)
    assert stuck.transport.nodes[2].waiting_for() == [3]

    swarm = Swarm(separated=[(2, 3)])
    for node in swarm.nodes:
        node.partition([[1, 2], [3]])
    swarm.stream_to(8000)
    assert all(n.finished for n in swarm.nodes)
    assert swarm.transport.nodes[2].neighbors_used == [1, 2]
    healed = swarm.transport.nodes[3]
    healed.partition(None)
    assert healed.separated == set()


def test_a_node_cut_off_starts_afresh_and_its_joined_iterations_wait_for_the_roll_call() -> None:
    swarm = Swarm()
    swarm.stream_to(5000)
    old = swarm.transport.nodes[2]
    fresh = old.afresh()
    assert not fresh.started and fresh.timeline is old.timeline
    assert fresh.alive == old.alive and fresh.counts["rejoins"] == 1
    assert fresh.est is not old.est and fresh.resume_from is None  # lockstep: from xhat0
    fresh.join(5000)
    assert fresh.event == 6 and fresh.roll_call
    box = fresh.inbox[(6, 0)]
    for s in (1, 3):  # what a roll call brings: its neighbours' z(0), sent before it was there
        z0 = swarm.transport.nodes[s].inbox[(6, 0)][s]
        fresh.on_z(Z(s, 6, 0, 5.5, z0))
    assert set(box) == {1, 2, 3} and fresh.first_event == {1: 6, 3: 6}
    fresh.on_samples(5000, np.zeros((500, 1)))
    assert fresh.done == 0  # its window is there, but the roll call is not over
    fresh.roll_call_done()
    assert fresh.done >= 1


def test_a_joiner_that_says_it_only_listens_frees_the_iteration_that_waited_for_it() -> None:
    """Lockstep, agent 2 restarted at t = 2 s: its predecessor's z(0) of event 3 was in,
    so its neighbours waited for its z(1); the new agent only listens (its roll call says
    so), which took it off the wait but ran nothing: three agents sat at event 3 until the
    stall cut the run off (2 of 4 runs of --restart 2@2 on resilient4 under load)."""
    swarm = Swarm()
    swarm.stream_to(2000)
    one, three = swarm.transport.nodes[1], swarm.transport.nodes[3]
    assert one.inbox[(3, 0)].keys() >= {2} and one.event == 3 and one.done == 0
    del swarm.transport.nodes[2]  # the predecessor is killed; its successor sends nothing
    for node in (one, three):
        node.on_alive(2, False)
        node.on_alive(2, True)  # the successor's token, before its roll call
    swarm.stream_to(2600)  # event 3's window is open (t_3 - tau = 2.5 s)
    assert (one.done, three.done) == (1, 1)  # iteration 2 waits for the successor's z(1)
    for node in (one, three):
        node.expect(2, 14)  # its roll call: it sends from event 14 on
    swarm.pump()
    assert [(n.event, n.done) for n in (one, three)] == [(4, 0), (4, 0)]  # event 3 is done


def test_a_node_with_no_outputs_is_not_at_rest_before_it_starts_only_after() -> None:
    design = example("paper", run={"duration": 3.0})
    node = AgentNode(design, 1, True, NoOutputs())
    assert node.quiescent_at() == 0  # not started: it waits for its first samples


async def test_an_agent_whose_numbers_overflow_stops_instead_of_sending_them() -> None:
    """A non-finite z would be rejected by every neighbour, which would then wait for it:
    the agent stops (status 1, saying why) and sends nothing of it."""
    from hobs.agent.process import AgentSettings, AgentShell
    from hobs.node.memory import MemoryBus
    from hobs.protocol.messages import Wire

    design = example("paper", run={"duration": 3.0})
    bus = MemoryBus()
    port = bus.port(Wire.of("demo", design), "agent", 1, mode="lockstep")
    shell = AgentShell(port, design, AgentSettings(1))
    shell.publish_z(1, 3, 0.5, np.array([1.0, np.inf, 0.0, 0.0]))
    assert port.failure == "agent 1: z of event 1, iteration 3 is not finite"
    assert port.exit_status == 1 and bus.puts == []
    shell.publish_estimate(1, 1.0, np.array([np.nan, 0.0, 0.0, 0.0]))
    assert bus.puts == []
    shell.publish_z(1, 4, 0.5, np.zeros(4))
    assert [key for _, key, _ in bus.puts] == ["hobs/demo/agent/1/z/1/4"]


def test_in_realtime_a_node_cut_off_goes_on_from_its_own_estimate() -> None:
    swarm = Swarm()
    swarm.stream_to(5000)
    old = swarm.transport.nodes[2]
    old.lockstep = False
    sent = old.inbox[(6, 0)][2].copy()
    fresh = old.afresh()
    assert fresh.est is old.est and fresh.resume_from == (5000, 5)
    fresh.join(5000)
    assert fresh.speaks_from == 6 and not fresh.roll_call  # it speaks at once
    assert np.allclose(fresh.inbox[(6, 0)][2], sent, rtol=1e-14, atol=0)
    later = old.afresh()
    x5 = later.est.estimate.copy()
    later.join(7000)  # 2000 samples later: its estimate of t = 5 is carried to t_8 - tau
    expected = propagator(swarm.design.A, 7.5 - 5.0) @ x5
    assert later.event == 8
    assert np.allclose(later.inbox[(8, 0)][2], expected, rtol=1e-12, atol=0)


async def test_a_realtime_agent_started_again_goes_on_from_the_state_its_predecessor_left(
    tmp_path,
) -> None:
    """Cut off, the agent leaves its estimate and local observer in the run directory; the
    process the launcher starts in its place takes them (and ignores a file that is not
    this agent's)."""
    from hobs.agent.process import AgentSettings, AgentShell, resume_file
    from hobs.node.memory import MemoryBus
    from hobs.protocol.messages import Wire

    design = example("paper", run={"duration": 3.0})
    bus = MemoryBus()

    def proc(resume=None):
        port = bus.port(Wire.of("demo", design), "agent", 2, mode="realtime")
        return port, design, AgentSettings(2, supervised=True, run_dir=tmp_path, resume=resume)

    old = AgentShell(*proc())
    old.node.est.estimate = np.array([1.0, 2.0, 3.0, 4.0])
    old.node.est.w = np.array([5.0])
    old.node.next_sample, old.node.event = 4321, 5
    old._leave_state(old.node)
    path = tmp_path / resume_file(2)
    new = AgentShell(*proc(path))
    assert new.node.resume_from == (4321, 4)
    assert new.node.est.estimate.tolist() == [1.0, 2.0, 3.0, 4.0]
    assert not path.exists()  # taken once
    np.savez(path, estimate=np.zeros(7), w=np.zeros(1), resume_from=np.array([1, 0]))
    fresh = AgentShell(*proc(path))
    assert fresh.node.resume_from is None
    assert fresh.node.est.estimate.tolist() == design.agents[1].xhat0.tolist()


async def test_a_thawed_agent_sends_nothing_before_its_heartbeat_notices_the_pause() -> None:
    """SIGCONT after more than the lease: a neighbour's z can run an iteration on Zenoh's
    thread before the loop's heartbeat has ticked; the agent sees from the heartbeat's age
    that it was frozen, so what it computed of a past it missed is not sent, and it exits
    for its launcher to start it again."""
    from hobs.agent.process import AgentSettings, AgentShell
    from hobs.node.memory import MemoryBus
    from hobs.node.runtime import EXIT_REJOIN
    from hobs.protocol.messages import Wire

    design = example("paper", run={"duration": 3.0})
    bus = MemoryBus()
    port = bus.port(Wire.of("demo", design), "agent", 1, mode="lockstep")
    shell = AgentShell(port, design, AgentSettings(1, supervised=True))
    port.last_beat = time.monotonic()
    shell.publish_z(1, 3, 0.5, np.zeros(4))
    assert len(bus.puts) == 1  # a fresh heartbeat: sent
    port.last_beat = time.monotonic() - 1.5  # the loop has not run for 1.5 s
    shell.publish_z(1, 4, 0.5, np.zeros(4))
    shell.publish_estimate(1, 1.0, np.zeros(4))
    assert len(bus.puts) == 1 and shell.silent
    assert port.exit_status == EXIT_REJOIN


async def test_lockstep_an_agent_the_plant_went_on_without_rejoins() -> None:
    """Lockstep: the plant runs ahead of no agent it counts alive, so once the plant's token
    went and came back, samples from beyond what it could have sent mean it dropped this
    agent (its host's link was cut past the lease): supervised, it sends nothing more and
    exits for its launcher to start it again, as a thawed one does (before, it rejected
    every block, and the others, seeing it back, waited for its z: the run stalled). With
    the plant never gone, or gone for good, such a block is forged or corrupt, and only
    rejected."""
    from hobs.agent.process import AgentSettings, AgentShell
    from hobs.node.memory import MemoryBus
    from hobs.node.runtime import EXIT_REJOIN
    from hobs.protocol.messages import Clock, Samples, Wire

    design = example("paper", run={"duration": 20.0})
    y = np.zeros((250, 1))
    # the plant's token: gone and back; there all along; gone for good (as at its end, when
    # an open swarm's rogue replayed such a block: CI)
    for tokens in ([False, True], [True], [True, False]):
        port = MemoryBus().port(Wire.of("demo", design), "agent", 1, mode="lockstep")
        shell = AgentShell(port, design, AgentSettings(1, supervised=True))
        shell.on_member("plant", 0, True)
        shell.on_clock(Clock(0, 0.0, "lockstep", 1.0, 0.0, False, [1, 2, 3]))
        shell.on_y(Samples(1, 0, y))
        assert shell.node.started
        for alive in tokens:
            shell.on_member("plant", 0, alive)
        shell.on_y(Samples(1, 11500, y))  # 11.5 s on, the agent at 0.25 s
        if tokens == [False, True]:
            assert shell.silent and port.exit_status == EXIT_REJOIN
        else:
            assert not shell.silent and port.exit_status != EXIT_REJOIN, tokens
            assert shell.rejected() == {"future": 1}


async def test_a_block_overtaken_just_before_a_look_is_waited_for_not_predicted_over() -> None:
    """Lockstep under load (CI: 1.29 from the simulator with 30% of messages overtaken):
    the agent had waited for the plant since its last look, then a block came whose
    predecessor the network still held back for a few ms. That look must not take the
    gap for a lost message and predict over it; the next one, if nothing came, does."""
    import asyncio

    from hobs.agent.process import AgentSettings, AgentShell
    from hobs.node.memory import MemoryBus
    from hobs.protocol.messages import Wire

    design = example("paper", run={"duration": 3.0})
    port = MemoryBus().port(Wire.of("demo", design), "agent", 1, mode="lockstep")
    shell = AgentShell(port, design, AgentSettings(1))
    shell.loop = asyncio.get_running_loop()
    node = shell.node
    y = np.zeros((50, 1))
    node.on_samples(0, y)
    waiting = (node.event, node.done, node.next_sample, ())
    shell._watch(waiting)  # waiting for the plant: nothing to skip
    node.on_samples(100, y)  # overtook samples 50..99, which are still on their way
    shell._watch(waiting)
    assert node.next_sample == 50 and node.counts["samples_missing"] == 0
    node.on_samples(50, y)  # here they are
    assert node.next_sample == 150 and node.counts["samples_missing"] == 0
    node.on_samples(200, y)  # 150..199 lost for good
    shell._watch((node.event, node.done, node.next_sample, (200,)))  # the same gap, a look later
    assert node.next_sample == 250 and node.counts["samples_missing"] == 50


async def test_in_lockstep_a_block_overtaking_the_first_is_no_join_when_no_clock_came_yet() -> None:
    """Lockstep with reordered messages (--reorder 0.3): agent 1's first y block was the
    one from sample 250 (block 0 overtaken), before any clock, and it took itself for an
    agent joining a running swarm: it listened until event 12 and the run was 1.3 off the
    simulator (once in a suite run). Which it is, the first clock says."""
    from hobs.agent.process import AgentSettings, AgentShell
    from hobs.node.memory import MemoryBus
    from hobs.protocol.messages import Clock, Samples, Wire

    design = example("paper", run={"duration": 3.0})
    port = MemoryBus().port(Wire.of("demo", design), "agent", 1, mode="lockstep")
    shell = AgentShell(port, design, AgentSettings(1))
    y = np.zeros((250, 1))
    shell.on_y(Samples(1, 250, y))  # overtook block 0
    assert shell.node.joined_at is None and not shell.node.started
    shell.on_clock(Clock(0, 0.0, "lockstep", 1.0, 0.0, False, [1, 2, 3]))
    shell.on_y(Samples(1, 0, y))
    assert shell.node.started and shell.node.joined_at is None
    assert shell.node.speaks_from == 1 and shell.node.next_sample == 500


async def test_in_lockstep_blocks_before_a_first_clock_of_a_running_swarm_are_a_join() -> None:
    """A restarted agent's first block (the plant's hold sample) before any clock: it
    joins at that block once the clock says the swarm is running, as it did at once."""
    from hobs.agent.process import AgentSettings, AgentShell
    from hobs.node.memory import MemoryBus
    from hobs.protocol.messages import Clock, Samples, Wire

    design = example("paper", run={"duration": 6.0})
    port = MemoryBus().port(Wire.of("demo", design), "agent", 2, mode="lockstep")
    shell = AgentShell(port, design, AgentSettings(2))
    shell.on_y(Samples(2, 2000, np.zeros((250, 1))))
    shell.on_clock(Clock(2250, 2.25, "lockstep", 1.0, 0.0, False, [1, 2, 3]))
    assert shell.node.joined_at == 2000 and shell.node.next_sample == 2250


def test_a_realtime_iteration_counts_the_z_it_awaited_and_went_without_by_neighbour() -> None:
    """What the summary's misses are made of: every neighbour's ``z`` an iteration waited
    for (``z_awaited``), those it went without (``missing``, by neighbour), and those that
    came after it ran (``late``)."""
    swarm = Swarm()
    for node in swarm.nodes:
        node.lockstep = False
    swarm.stream_to(1000)
    one, two = swarm.transport.nodes[1], swarm.transport.nodes[2]  # N_1 = {1, 2}
    one.on_slot(1, 1, deadline=True)  # z_2(0) is in
    assert (one.counts["z_awaited"], one.counts["missing"]) == (1, 0)
    one.on_slot(1, 2, deadline=True)  # z_2(1) is not
    assert (one.counts["z_awaited"], one.counts["missing"], one.counts["late"]) == (2, 1, 0)
    assert one.missing_from == {2: 1}
    two.on_slot(1, 1, deadline=True)
    swarm.pump()  # z_2(1) comes after the iteration that awaited it
    assert (one.counts["missing"], one.counts["late"]) == (1, 1)
    assert one.afresh().missing_from == {2: 1}  # a node started afresh keeps its counts


async def test_a_plant_leaving_once_its_stream_is_over_is_done_not_left(caplog) -> None:
    """A normal ending logged 'plant/0 left' when the agent, under load, had not reached the
    last iterations of the last event as the plant exited: the plant had done its work (its
    stream was over), whatever the agent's iteration. Leaving before, it is a departure."""
    import logging

    from hobs.agent.process import AgentSettings, AgentShell
    from hobs.node.memory import MemoryBus
    from hobs.protocol.messages import Clock, Wire

    design = example("paper", run={"duration": 3.0})
    end = design.events * design.event_samples

    def plant_goes(mode: str, clock: Clock) -> str:
        bus = MemoryBus()
        shell = AgentShell(
            bus.port(Wire.of("demo", design), "agent", 1, mode=mode), design, AgentSettings(1)
        )
        shell.node.started, shell.node.event, shell.node.done = True, design.events, 3
        shell.clock = clock
        shell.on_member("plant", 0, True)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="hobs"):
            shell.on_member("plant", 0, False)
        return caplog.messages[-1]

    over = time.time() - design.duration - 0.01  # realtime at speed 1: the run's end has passed
    assert plant_goes("realtime", Clock(0, 0.0, "realtime", 1.0, over)) == (
        "plant/0 is done (event 3, iteration 3)"
    )
    early = time.time() - 1.0  # at t = 1 s of 3
    assert plant_goes("realtime", Clock(0, 0.0, "realtime", 1.0, early)).endswith(
        " left (event 3, iteration 3)"
    )
    assert plant_goes("lockstep", Clock(end, 3.0, "lockstep", 1.0, 0.0, end=True)).startswith(
        "plant/0 is done"
    )
    assert plant_goes("lockstep", Clock(end - 50, 2.95, "lockstep", 1.0, 0.0)).startswith(
        "plant/0 left"
    )
