"""The real processes' logic, together, on the in-memory bus: a lockstep swarm equals the
simulator, and survives killed agents that come back."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import example
from tests.memswarm import MemorySwarm


@pytest.mark.parametrize("name", ["paper", "switching"])
async def test_a_lockstep_swarm_in_memory_equals_the_simulator(name: str) -> None:
    swarm = await MemorySwarm(example(name, run={"duration": 10.0})).run()
    error = swarm.errors(against="simulator")
    assert not np.isnan(error).any()  # every agent published every event
    assert error.max() < 1e-9, error.max()
    assert all(swarm.tasks[f"agent/{a.id}"].result() == 0 for a in swarm.design.agents)


async def test_a_killed_agent_is_taken_out_and_converges_again_when_it_comes_back() -> None:
    """resilient4 in lockstep: agent 2 vanishes after event 8 and comes back after event 16
    (with no hold: it joins wherever the stream is); the others keep estimating the whole
    state meanwhile (any three observe it), and the newcomer converges after it joins."""
    design = example("resilient4", run={"duration": 40.0})
    swarm = await MemorySwarm(design).run([(2, 8.0, 16.0)], hold=False)
    topology = swarm.ports["topology/0"].status()
    assert [c for c in topology.changes if "agent 2" in c] == [
        c for c in topology.changes if "died" in c or "came back" in c
    ]
    assert len(topology.changes) == 2, topology.changes
    error = swarm.errors()
    survivors = error[9:, [0, 2, 3]]
    assert not np.isnan(survivors).any()
    assert survivors[-10:].max() < 1e-6, survivors[-10:].max()
    assert np.isnan(error[12, 1])  # agent 2 published nothing while it was gone
    assert error[-1, 1] < 1e-6, error[-1]


def first_event(design, k: int) -> int:
    """The first event of an agent that joins at sample ``k``: the first whose window opens
    after ``k`` (under load the join can land inside the window of the event it is in)."""
    return max(1, (k + design.window_samples) // design.event_samples + 1)


async def restarted_agent_2(listen: float | str) -> tuple[np.ndarray, object, MemorySwarm]:
    """resilient4 in lockstep, agent 2 gone after event 10 and back (a new process) after
    event 16: every agent's error against the truth at every event, and the newcomer's
    status at the end."""
    design = example("resilient4", observer={"rejoin_listen": listen}, run={"duration": 40.0})
    swarm = await MemorySwarm(design).run([(2, 10.0, 16.0)])
    return swarm.errors(), swarm.ports["agent/2"].status(), swarm


async def test_a_restarted_agent_listens_first_by_default_and_leaves_the_survivors_alone() -> None:
    """``rejoin_listen = "auto"`` (the default): the newcomer only listens while its local
    observer converges, so the survivors, converged to ~1e-13 when it comes back, stay there;
    it converges too."""
    error, newcomer, swarm = await restarted_agent_2("auto")
    survivors = error[16:, [0, 2, 3]]
    assert float(np.nanmax(survivors)) < 1e-8, float(np.nanmax(survivors))
    assert np.all(error[-1] < 1e-6), error[-1]
    joined = first_event(swarm.design, newcomer.counts["joined_at_sample"])
    assert newcomer.sends_from_event >= joined + 10  # ln(1e9) / 2/s = 10.4 s of listening


async def test_a_restarted_agent_that_speaks_at_once_pulls_the_survivors_up() -> None:
    """``rejoin_listen = 0``, the paper's literal rule: the newcomer's fresh error enters its
    neighbours' averages (and decays with its local observer), so the survivors are pulled
    far up before everyone converges again."""
    error, newcomer, swarm = await restarted_agent_2(0.0)
    joined = first_event(swarm.design, newcomer.counts["joined_at_sample"])
    assert newcomer.sends_from_event == joined  # it speaks from its first event
    assert float(np.nanmax(error[16:, [0, 2, 3]])) > 1e-4
    assert np.all(error[-1] < 1e-6), error[-1]


async def test_lockstep_survives_each_agent_killed_and_restarted() -> None:
    """resilient4: each agent in turn gone for 6 events and back; the others stay below
    1e-6 while it is gone, and everyone, the newcomers too, ends below 1e-6."""
    from tests.test_resilience import KILLS

    design = example("resilient4", run={"duration": 70.0})
    error = (await MemorySwarm(design).run(KILLS)).errors()
    for agent, _at, back in KILLS:
        others = [a for a in range(design.m) if a != agent - 1]
        assert np.all(error[int(back) - 2, others] < 1e-6), (agent, error[int(back) - 2])
    assert np.all(error[-1] < 1e-6), error[-1]


async def test_a_roll_call_forged_as_a_query_payload_changes_nothing() -> None:
    """A roll call once rode on the query for a joiner's missing z(0): the observer (or
    anyone allowed to ask for a z) sent one "from" agent 2 with sends_from = 10**6 and
    every neighbour stopped waiting for agent 2 for the run (final error 1.2e-2 instead of
    the simulator's 5e-14). A joiner now says it on its own key, which only it may write."""
    import asyncio

    import msgpack

    design = example("paper", run={"duration": 10.0})
    swarm = MemorySwarm(design)
    observer = swarm.bus.port(swarm.wire, "cli", 9)
    forged = msgpack.packb(
        {
            "v": 1,
            "kind": "roll_call",
            "swarm": "mem",
            "from": "agent/2",
            "t": 0.0,
            "body": {"agent": 2, "sends_from": 10**6},
        }
    )

    async def attack() -> None:
        while True:
            for j in range(1, design.events + 1):
                await observer.query_payloads(
                    f"mem/agent/*/z/{j}/0".replace("mem", "hobs/mem", 1), forged, 0.05
                )
            await asyncio.sleep(0.01)

    attacker = asyncio.ensure_future(attack())
    try:
        await swarm.run()
    finally:
        attacker.cancel()
    error = swarm.errors(against="simulator")
    assert not np.isnan(error).any() and error.max() < 1e-9, error.max()


async def test_a_reader_flooding_status_queries_is_refused_past_its_rate_and_changes_nothing() -> (
    None
):
    """About 300 status queries a second from the observer once cut off every agent of a
    realtime run: each query built a status holding the lock the estimator needs. Here one
    session asks every agent's status 400 times at once after event 3, then 50 times every
    20 ms until the run ends. Each agent admits ``QUERY_BURST`` of them (the clock of its
    rates is held still, so that the session's rate never comes back), answers them all
    with one status built for them, refuses the rest and counts them under that session;
    the run still equals the simulator."""
    import asyncio
    import time

    from hobs.node.port import QUERY_BURST
    from tests.memswarm import until

    design = example("paper", run={"duration": 10.0})
    swarm = MemorySwarm(design)
    reader = swarm.bus.port(swarm.wire, "cli", 9)
    swarm.start()
    still = time.monotonic()
    for port in swarm.ports.values():
        port.queries.clock = lambda: still
    agents = [a.id for a in design.agents]
    sent = dict.fromkeys(agents, 0)
    answers: dict[int, list[bytes]] = {i: [] for i in agents}
    over = asyncio.Event()

    async def ask(i: int, n: int) -> None:
        key = swarm.wire.keys.status("agent", i)
        sent[i] += n
        for replies in await asyncio.gather(
            *(reader.query_payloads(key, timeout=1.0) for _ in range(n))
        ):
            answers[i] += [body for _, body in replies]

    async def flood() -> None:
        await until(lambda: (1, 3) in swarm.estimates)
        await asyncio.gather(*(ask(i, 400) for i in agents))
        while not over.is_set():
            await asyncio.gather(*(ask(i, 50) for i in agents))
            await asyncio.sleep(0.02)

    flooder = asyncio.ensure_future(flood())
    try:
        await swarm.until_agents_done()
        over.set()
        await flooder
    finally:
        flooder.cancel()
        await swarm.close()
    for i in agents:
        queries = swarm.ports[f"agent/{i}"].status().queries
        assert queries.admitted_by["cli/9"] == QUERY_BURST, (i, queries)
        assert queries.refused_by["cli/9"] == sent[i] - QUERY_BURST >= 350, (i, sent[i], queries)
        assert len(answers[i]) == QUERY_BURST and len(set(answers[i])) == 1  # one status
    error = swarm.errors(against="simulator")
    assert not np.isnan(error).any() and error.max() < 1e-9, error.max()


async def test_an_agent_started_into_a_realtime_swarm_estimates_nothing_before_its_token() -> None:
    """``hobs soak`` realtime seed 15: an agent started again waited 4 s for the topology
    controller's graph before its liveliness token went out, and meanwhile joined on the
    samples and published the estimates of events 14-17 as a member nobody saw. Here the
    controller is gone, so the new agent 2 never gets its graph: it counts the samples it
    let by and publishes nothing."""
    import asyncio

    from hobs.protocol.control import AgentStatus
    from tests.memswarm import until

    swarm = MemorySwarm(example("resilient4", run={"duration": 8.0}), mode="realtime")
    swarm.start()
    try:
        await until(lambda: (1, 1) in swarm.estimates)  # the stream runs
        swarm.kill("topology/0")
        swarm.kill("agent/2")
        before = {j for a, j in swarm.estimates if a == 2}
        swarm.start_agent(2)

        async def let_by() -> int:
            status = await swarm.watcher.status_of("agent/2")
            return status.counts.get("samples_before_ready", 0) if status else 0

        for _ in range(200):  # a member answers 50 status queries a second from one asker
            if await let_by() > 500:  # half a second of samples let by
                break
            await asyncio.sleep(0.1)
        status = await swarm.watcher.status_of("agent/2")
        assert isinstance(status, AgentStatus) and not status.started_run, status
        assert status.counts["samples_before_ready"] > 500
        assert {j for a, j in swarm.estimates if a == 2} == before
    finally:
        await swarm.close()
