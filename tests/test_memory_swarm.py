"""The real processes' logic, together, on the in-memory bus: a lockstep swarm equals the
simulator, and survives a killed agent that comes back."""

from __future__ import annotations

import numpy as np
import pytest

from hobs.sim.simulator import simulate
from tests.conftest import example
from tests.memswarm import MemorySwarm


def relative_to_simulator(swarm: MemorySwarm) -> np.ndarray:
    sim = simulate(swarm.design)
    got = swarm.event_estimates()
    scale = np.linalg.norm(sim.event_x, axis=1)[:, None]
    return np.linalg.norm(got - sim.event_xhat, axis=2) / scale


@pytest.mark.parametrize("name", ["paper", "switching"])
async def test_a_lockstep_swarm_in_memory_equals_the_simulator(name: str) -> None:
    swarm = MemorySwarm(example(name, run={"duration": 10.0}))
    swarm.start()
    try:
        await swarm.until_agents_done()
    finally:
        await swarm.close()
    error = relative_to_simulator(swarm)
    assert not np.isnan(error).any()  # every agent published every event
    assert error.max() < 1e-9, error.max()
    assert all(swarm.tasks[f"agent/{a.id}"].result() == 0 for a in swarm.design.agents)


async def until(condition, timeout: float = 30.0) -> None:
    import asyncio

    async with asyncio.timeout(timeout):
        while not condition():
            await asyncio.sleep(0.001)


async def test_a_killed_agent_is_taken_out_and_converges_again_when_it_comes_back() -> None:
    """resilient4 in lockstep: agent 2 vanishes after event 8 and comes back after event 16;
    the others keep estimating the whole state meanwhile (any three observe it), and the
    newcomer converges after it joins."""
    swarm = MemorySwarm(example("resilient4", run={"duration": 40.0}))
    swarm.start()
    try:
        await until(lambda: (1, 8) in swarm.estimates)
        swarm.kill("agent/2")
        await until(lambda: (1, 16) in swarm.estimates)
        swarm.start_agent(2)
        await swarm.until_agents_done()
        topology = await swarm.watcher.status_of("topology/0")
    finally:
        await swarm.close()
    assert [c for c in topology.changes if "agent 2" in c] == [
        c for c in topology.changes if "died" in c or "came back" in c
    ]
    assert len(topology.changes) == 2, topology.changes
    sim = simulate(swarm.design)
    got = swarm.event_estimates()
    scale = np.linalg.norm(sim.event_x, axis=1)[:, None]
    error = np.linalg.norm(got - sim.event_x[:, None, :], axis=2) / scale
    survivors = error[9:, [0, 2, 3]]
    assert not np.isnan(survivors).any()
    assert survivors[-10:].max() < 1e-6, survivors[-10:].max()
    assert np.isnan(error[12, 1])  # agent 2 published nothing while it was gone
    assert error[-1, 1] < 1e-6, error[-1]
