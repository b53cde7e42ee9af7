"""A whole swarm in one event loop: the real plant, topology controller and agents, each its
own ``run(port, ...)`` on one ``MemoryBus``. What a swarm of processes does, less the
processes: for tests of the logic that do not need Zenoh."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hobs.agent import process as agent_process
from hobs.core.design import Design
from hobs.node.memory import MemoryBus
from hobs.node.port import Port
from hobs.node.runtime import supervise
from hobs.plant import process as plant_process
from hobs.protocol.control import HoldFor
from hobs.protocol.messages import Estimate, Wire
from hobs.sim.simulator import simulate
from hobs.topology import process as topology_process


async def until(condition: Callable[[], bool], timeout: float = 30.0) -> None:
    """Until ``condition()`` holds, looking every millisecond (at most ``timeout`` s)."""
    async with asyncio.timeout(timeout):
        while not condition():
            await asyncio.sleep(0.001)


@dataclass
class MemorySwarm:
    design: Design
    mode: str = "lockstep"
    bus: MemoryBus = field(default_factory=MemoryBus)
    tasks: dict[str, asyncio.Task] = field(default_factory=dict)
    ports: dict[str, Port] = field(default_factory=dict)
    estimates: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    """``(agent, j) -> x_i(t_j)`` as published (the last one, if sent again)."""

    def __post_init__(self) -> None:
        self.launcher: Port | None = None
        self.wire = Wire.of("mem", self.design)
        self.watcher = self.bus.port(self.wire, "cli", 1, mode=self.mode)
        self.watcher.subscribe(self.wire.keys.estimates, Estimate, self._on_estimate)

    def _on_estimate(self, est: Estimate) -> None:
        self.estimates[(est.agent, est.j)] = est.x

    def _start(self, role: str, ident: int, body) -> Port:
        port = self.bus.port(self.wire, role, ident, mode=self.mode)
        name = f"{role}/{ident}"
        self.ports[name] = port
        self.tasks[name] = asyncio.ensure_future(supervise(port, body(port), beat=False))
        return port

    def start_agent(self, i: int) -> Port:
        settings = agent_process.AgentSettings(i)
        return self._start("agent", i, lambda p: agent_process.run(p, self.design, settings))

    def start(self) -> None:
        self._start("topology", 0, lambda p: topology_process.run(p, self.design))
        for a in self.design.agents:
            self.start_agent(a.id)
        settings = plant_process.PlantSettings()
        self._start("plant", 0, lambda p: plant_process.run(p, self.design, settings))

    def restart(self, agent: int) -> Port:
        """Agent ``agent`` again, as a new process: in lockstep the launcher first holds the
        stream until it is alive (``HoldFor``), so that it joins where the others are."""
        if self.mode == "lockstep":
            if self.launcher is None:
                self.launcher = self.bus.port(self.wire, "launcher", 0, mode=self.mode)
            self.launcher.publish(self.wire.keys.hold, HoldFor(f"agent/{agent}"))
        return self.start_agent(agent)

    def kill(self, name: str) -> None:
        """The member vanishes, as on SIGKILL."""
        self.bus.kill(self.ports[name])
        self.tasks[name].cancel()

    async def until_agents_done(self, timeout: float = 30.0) -> None:
        agents = [self.tasks[f"agent/{a.id}"] for a in self.design.agents]
        async with asyncio.timeout(timeout):
            await asyncio.gather(*agents, return_exceptions=True)

    async def close(self) -> None:
        for name, task in self.tasks.items():
            if not task.done():
                self.ports[name].stop()
        for task in self.tasks.values():
            with contextlib.suppress(BaseException):
                await task

    async def run(
        self, kills: list[tuple[int, float, float]] = (), hold: bool = True, timeout: float = 60
    ) -> MemorySwarm:
        """Start, kill agent ``i`` after event ``at`` and start it again (a new process)
        after event ``back`` for each of ``kills`` (as another agent sees the events go by),
        with the launcher's hold when ``hold``, until every agent is done; closed after."""
        self.start()
        try:
            for agent, at, back in kills:
                witness = 1 if agent != 1 else 2
                await until(lambda w=witness, j=int(at): (w, j) in self.estimates)
                self.kill(f"agent/{agent}")
                await until(lambda w=witness, j=int(back): (w, j) in self.estimates)
                (self.restart if hold else self.start_agent)(agent)
            await self.until_agents_done(timeout)
        finally:
            await self.close()
        return self

    def errors(self, against: str = "truth") -> np.ndarray:
        """``(events, m)``: each agent's published estimate at each event relative to
        ``|x(t_j)|``, against the true state or the simulator's estimate (NaN: none)."""
        sim = simulate(self.design)
        reference = sim.event_x[:, None, :] if against == "truth" else sim.event_xhat
        scale = np.linalg.norm(sim.event_x, axis=1)[:, None]
        return np.linalg.norm(self.event_estimates() - reference, axis=2) / scale

    def event_estimates(self) -> np.ndarray:
        """``(events, m, n)``: every agent's published estimate at every event (NaN: none)."""
        d = self.design
        out = np.full((d.events, d.m, d.n), np.nan)
        for (i, j), x in self.estimates.items():
            out[j - 1, i - 1] = x
        return out
