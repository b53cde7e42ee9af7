"""The plant process on the in-memory bus: start, lockstep throttle, holds, a restart.

Every other member is a fake port that is alive (and, for an agent, listens to its samples
and may publish estimates or serve a status), so what the plant publishes is read back
exactly: the samples each agent got, the clocks, and the plant's typed status.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable

import numpy as np
import pytest

from hobs.core.design import Design
from hobs.core.plant import Plant
from hobs.node.memory import MemoryBus
from hobs.node.port import Port
from hobs.plant import process
from hobs.plant.process import FLUSH_WALL, LOOKAHEAD, PlantSettings
from hobs.protocol.control import (
    AgentStatus,
    ClockSeen,
    HoldFor,
    LauncherStatus,
    PlantStatus,
    Release,
)
from hobs.protocol.messages import Clock, Estimate, Samples, Truth, Wire
from hobs.sim.simulator import simulate
from tests import fakes
from tests.conftest import example

BOUND = 30.0
"""Seconds a step of these in-memory runs may take before the test fails: a bound against a
hang, not a speed (a loaded machine took more than 1 s for a 6 s lockstep run)."""

SWARM = "plant-test"
DURATION = 6.0
"""paper.toml has T = 1 s and h = 1 ms: 1000 samples per event, 6 events."""


class Swarm:
    """A memory bus, the plant under test and its fake fellow members."""

    def __init__(self, design: Design, mode: str = "lockstep", truths: bool = False) -> None:
        self.design = design
        self.bus = MemoryBus()
        self.wire = Wire.of(SWARM, design)
        self.keys = self.wire.keys
        self.mode = mode
        self.agents: dict[int, FakeAgent] = {}
        self.plant_port: Port | None = None
        self.task: asyncio.Task | None = None
        self.observer = self.port("cli", 9)
        self.clocks: list[Clock] = []
        self.truths: list[Truth] = []
        self.observer.subscribe(self.keys.clock, Clock, self.clocks.append)
        if truths:  # a short run has one at every sample: read them only when needed
            self.observer.subscribe(self.keys.truth, Truth, self.truths.append)

    def port(self, role: str, ident: int = 0) -> Port:
        return self.bus.port(self.wire, role, ident, mode=self.mode)

    def agent(self, i: int, **kwargs: object) -> FakeAgent:
        self.agents[i] = FakeAgent(self, i, **kwargs)
        return self.agents[i]

    def member(self, role: str) -> Port:
        port = self.port(role, 0)
        port.ready()
        return port

    def start(self, settings: PlantSettings | None = None) -> None:
        self.plant_port = self.port("plant", 0)
        self.task = asyncio.ensure_future(
            process.run(self.plant_port, self.design, settings or PlantSettings())
        )

    async def status(self) -> PlantStatus:
        status = await self.observer.status_of("plant/0", timeout=0.5)
        assert isinstance(status, PlantStatus)
        return status

    async def settle(self, turns: int = 300) -> None:
        """Let the loop run ``turns`` times (every delivery takes one or two)."""
        for _ in range(turns):
            await asyncio.sleep(0)

    async def close(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task
        for t in list(self.bus.transports):
            t.close()


class FakeAgent:
    """Agent ``i``: alive, keeps the samples it gets, and (``auto``) publishes the estimate
    of every event whose samples it has, as a real agent does when it is done with it."""

    def __init__(
        self,
        swarm: Swarm,
        i: int,
        *,
        auto: bool = False,
        status: Callable[[dict], AgentStatus] | None = None,
    ) -> None:
        self.swarm = swarm
        self.id = i
        self.auto = auto
        self.port = swarm.port("agent", i)
        self.samples: list[Samples] = []
        self.published = 0
        self.port.subscribe(swarm.keys.y(i), Samples, self.on_samples)
        if status is not None:
            self.port.serve_status(status)
        self.port.ready()

    def on_samples(self, msg: Samples) -> None:
        self.samples.append(msg)
        d = self.swarm.design
        done = min((msg.k0 + len(msg.y)) // d.event_samples, d.events)
        if self.auto and done > self.published:
            self.estimate(done)

    def estimate(self, j: int) -> None:
        d = self.swarm.design
        self.published = j
        self.port.publish(self.swarm.keys.estimate(self.id), Estimate(self.id, j, j * d.T, d.x0))

    @property
    def first(self) -> int | None:
        return self.samples[0].k0 if self.samples else None

    @property
    def end(self) -> int:
        """One past the last sample received."""
        return max((s.k0 + len(s.y) for s in self.samples), default=0)

    def y(self) -> np.ndarray:
        return np.concatenate([s.y for s in self.samples])


def agent_status(common: dict, sample: int, event: int, wall0: float = 0.0) -> AgentStatus:
    return fakes.agent_status(
        common,
        event=event,
        awaiting_plant=True,
        sample=sample,
        clock=ClockSeen(wall0, 1.0),
        estimate=[0.0] * 4,
    )


async def until(condition: Callable[[], bool], timeout: float = BOUND) -> None:
    """Turn the loop until ``condition()`` holds (a test failure after ``timeout`` s)."""
    async with asyncio.timeout(timeout):
        while not condition():
            await asyncio.sleep(0)


@pytest.fixture
async def swarm() -> AsyncIterator[Swarm]:
    s = Swarm(example("paper", run={"duration": DURATION}))
    yield s
    await s.close()


def y_puts(s: Swarm) -> list[str]:
    return [key for _, key, _ in s.bus.puts if key.startswith(f"{s.keys.prefix}/plant/y/")]


async def test_it_waits_for_every_agent_and_the_topology_controller(swarm: Swarm) -> None:
    swarm.agent(1)
    swarm.start()
    await swarm.settle()
    status = await swarm.status()
    assert status.waiting_for == ["agent/2", "agent/3", "topology/0"]
    assert (status.sample, status.total) == (0, 6000)
    swarm.agent(2)
    swarm.agent(3)
    await swarm.settle()
    assert (await swarm.status()).waiting_for == ["topology/0"]
    assert y_puts(swarm) == []
    swarm.member("topology")
    await until(lambda: all(a.end > 0 for a in swarm.agents.values()))
    assert [a.first for a in swarm.agents.values()] == [0, 0, 0]
    assert swarm.clocks[0].k == 0 and swarm.clocks[0].members == [1, 2, 3]


async def test_it_streams_though_zenoh_never_announced_an_agent_to_it(
    swarm: Swarm, monkeypatch
) -> None:
    """Seen on a 30-agent mesh started under load: every member saw agent 1 but the plant,
    which waited for it for ten minutes. It now asks which tokens are alive."""
    from hobs.node import port

    monkeypatch.setattr(port, "RECOUNT_AFTER", (0.05, 0.1), raising=False)
    agents = [swarm.agent(i) for i in (1, 2, 3)]
    swarm.member("topology")
    swarm.start()
    assert swarm.plant_port is not None
    fakes.deaf_to(swarm.plant_port, swarm.keys.alive("agent", 1))
    await until(lambda: all(a.end > 0 for a in agents))
    assert swarm.clocks[0].members == [1, 2, 3]


async def test_lockstep_stays_lookahead_events_ahead_of_the_slowest_agent(swarm: Swarm) -> None:
    E = swarm.design.event_samples
    agents = [swarm.agent(i) for i in (1, 2, 3)]
    swarm.member("topology")
    swarm.start()
    await until(lambda: agents[0].end == LOOKAHEAD * E)
    await swarm.settle()
    assert [a.end for a in agents] == [LOOKAHEAD * E] * 3
    assert (await swarm.status()).sample == LOOKAHEAD * E
    # two of three are done with event 1: the slowest one still holds the stream
    agents[0].estimate(1)
    agents[1].estimate(1)
    await swarm.settle()
    assert (await swarm.status()).sample == LOOKAHEAD * E
    agents[2].estimate(2)
    await until(lambda: agents[0].end == (1 + LOOKAHEAD) * E)
    await swarm.settle()
    assert (await swarm.status()).sample == (1 + LOOKAHEAD) * E
    # every message carries at most BLOCK samples, in order, without gaps
    for a in agents:
        assert [s.k0 for s in a.samples] == list(range(0, a.end, process.BLOCK))


async def test_the_samples_are_the_core_models_and_agree_with_the_simulator() -> None:
    swarm = Swarm(example("paper", run={"duration": DURATION}), truths=True)
    try:
        await samples_and_truth(swarm)
    finally:
        await swarm.close()


async def samples_and_truth(swarm: Swarm) -> None:
    d = swarm.design
    agents = [swarm.agent(i, auto=True) for i in (1, 2, 3)]
    swarm.member("topology")
    swarm.start()
    async with asyncio.timeout(BOUND):
        await swarm.task
    plant = Plant(d)
    _, ys = plant.advance(6000)
    for a, y in zip(agents, plant.per_agent(ys), strict=True):
        assert np.array_equal(a.y(), y)
    assert swarm.clocks[-1].end and swarm.clocks[-1].k == 6000
    # the truth at the simulator's recorded instants is the simulator's state
    traj = simulate(d)
    truth = {m.k: m.x for m in swarm.truths}
    rows = np.round(traj.t / d.h).astype(int)
    assert set(rows) <= set(truth)
    got = np.array([truth[k] for k in rows])
    assert np.max(np.abs(got - traj.x)) <= 1e-12 * np.max(np.abs(traj.x))
    # y_i = C_i x there (paper.toml has no measurement noise)
    for a in d.agents:
        inner = rows[rows < 6000]
        assert np.allclose(agents[a.id - 1].y()[inner], traj.x[: len(inner)] @ a.C.T, atol=1e-12)


async def scripted_hold(swarm: Swarm) -> Port:
    """The plant with a hold at t = 1.5 s, stopped there; returns the launcher's port."""
    for i in (1, 2, 3):
        swarm.agent(i, auto=True)
    swarm.member("topology")
    launcher = swarm.member("launcher")
    swarm.start(PlantSettings(hold_at=(1.5,)))
    await until(lambda: swarm.agents[1].end == 1500)
    await swarm.settle()
    status = await swarm.status()
    assert (status.sample, status.held_at) == (1500, 1500)
    assert swarm.clocks[-1].k == 1500 and not swarm.clocks[-1].end
    return launcher


async def test_a_scripted_hold_stops_the_stream_until_the_launcher_releases_it(
    swarm: Swarm,
) -> None:
    launcher = await scripted_hold(swarm)
    assert all(a.end == 1500 for a in swarm.agents.values())
    launcher.publish(swarm.keys.hold, Release(1500))
    async with asyncio.timeout(BOUND):
        await swarm.task
    assert all(a.end == 6000 for a in swarm.agents.values())
    assert swarm.agents[2].samples[6].k0 == 1500  # the block after the hold starts there


async def test_a_replayed_release_is_stale_and_a_release_from_a_non_launcher_is_refused(
    swarm: Swarm,
) -> None:
    launcher = await scripted_hold(swarm)
    rogue = swarm.port("cli", 0)
    rogue.publish(swarm.keys.hold, Release(1500))
    await swarm.settle()
    status = await swarm.status()
    assert status.rejected == {"sender": 1}
    assert (status.sample, status.held_at) == (1500, 1500)
    payload = launcher.publish(swarm.keys.hold, Release(1500))
    await until(lambda: swarm.agents[1].end > 1500)
    launcher.publish_payload(swarm.keys.hold, payload)  # the same release again
    await swarm.settle()
    assert (await swarm.status()).rejected == {"sender": 1, "stale": 1}


async def test_a_plant_that_missed_the_release_finds_it_in_the_launchers_status(
    swarm: Swarm, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(process, "RELEASE_ASK", 0.02)
    launcher = await scripted_hold(swarm)
    launcher.serve_status(
        lambda common: LauncherStatus(**common, t=1.5, members={}, faults_done=[], released=[1500])
    )
    async with asyncio.timeout(BOUND):
        await swarm.task
    assert swarm.agents[1].end == 6000


async def test_hold_for_a_restarting_agent_waits_until_it_is_alive_again(swarm: Swarm) -> None:
    E = swarm.design.event_samples
    agents = [swarm.agent(i) for i in (1, 2, 3)]
    swarm.member("topology")
    launcher = swarm.member("launcher")
    swarm.start()
    await until(lambda: agents[0].end == LOOKAHEAD * E)
    launcher.publish(swarm.keys.hold, HoldFor("agent/2"))
    swarm.bus.kill(agents[1].port)
    agents[0].estimate(1)
    agents[2].estimate(1)
    await swarm.settle()
    # without the hold, agents 1 and 3 would let the stream go on to (1 + LOOKAHEAD) E
    assert (await swarm.status()).sample == LOOKAHEAD * E
    again = swarm.agent(2)
    await until(lambda: agents[0].end == (1 + LOOKAHEAD) * E)
    assert again.first == LOOKAHEAD * E
    # the newcomer paces the stream from where it joined (event 2), not from event 0
    agents[0].estimate(4)
    agents[2].estimate(4)
    await until(lambda: agents[0].end == (2 + LOOKAHEAD) * E)
    await swarm.settle()
    assert (await swarm.status()).sample == (2 + LOOKAHEAD) * E
    again.estimate(3)
    await until(lambda: agents[0].end == (3 + LOOKAHEAD) * E)


async def test_a_plant_started_into_a_running_lockstep_swarm_resumes_at_the_slowest_agent(
    swarm: Swarm,
) -> None:
    progress = {1: (2600, 3), 2: (2500, 3), 3: (2700, 3)}
    agents = [
        swarm.agent(i, status=lambda common, p=p: agent_status(common, *p))
        for i, p in progress.items()
    ]
    swarm.member("topology")
    swarm.start()
    # each agent is done with event 2: the stream may go up to event 2 + LOOKAHEAD
    await until(lambda: agents[0].end == 4000)
    await swarm.settle()
    assert [a.first for a in agents] == [2500, 2500, 2500]
    assert (await swarm.status()).sample == 4000
    plant = Plant(swarm.design)
    plant.skip(2500)
    _, ys = plant.advance(1500)
    for a, y in zip(agents, plant.per_agent(ys), strict=True):
        assert np.array_equal(a.y(), y)
    assert swarm.clocks[0].k == 2500 and swarm.clocks[0].members == [1, 2, 3]


async def test_realtime_samples_go_out_when_due_and_not_before() -> None:
    d = example("paper", run={"duration": 1.0})
    s = Swarm(d, mode="realtime")
    speed = 5.0
    step = d.h / speed
    try:
        arrivals: list[tuple[float, int]] = []
        for i in (1, 2, 3):
            s.agent(i)
        s.agents[1].port.subscribe(
            s.keys.y(1), Samples, lambda m: arrivals.append((time.time(), m.k0 + len(m.y) - 1))
        )
        s.member("topology")
        s.start(PlantSettings(speed=speed))
        async with asyncio.timeout(BOUND):
            await s.task
        assert s.agents[1].end == 1000
        assert [c.mode for c in s.clocks] == ["realtime"] * len(s.clocks) and s.clocks[-1].end
        wall0 = s.clocks[0].wall0
        for at, last in arrivals:  # a message goes out once its last sample is due
            assert at >= wall0 + last * step
        assert arrivals[-1][0] - wall0 >= 999 * step
        # paced: due samples go out together every FLUSH_WALL s or so (0.2 s here), not at once
        assert len(arrivals) >= 0.2 / FLUSH_WALL - 1
    finally:
        await s.close()
