"""The node runtime without processes: the in-memory bus keeps Zenoh's semantics that hobs
relies on, and ``supervise`` runs a process to its exit status."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from hobs.node import runtime
from hobs.node.memory import MemoryBus, intersects
from hobs.node.port import QUERY_BURST, Port, QueryLimiter
from hobs.protocol.control import Partition, PlantStatus
from hobs.protocol.messages import Estimate, Wire
from tests.fakes import deaf_to

WIRE = Wire("demo", n=2, outputs=[1, 1, 1], q=3, events=5)
KEYS = WIRE.keys


async def until(condition, timeout: float = 30.0) -> None:
    async with asyncio.timeout(timeout):
        while not condition():
            await asyncio.sleep(0)


@pytest.mark.parametrize(
    ("a", "b", "meet"),
    [
        ("hobs/s/agent/2/z/*/*", "hobs/s/agent/2/z/7/3", True),
        ("hobs/s/agent/*/z/7/0", "hobs/s/agent/2/z/*/*", True),
        ("hobs/s/agent/*/z/7/0", "hobs/s/agent/2/z/6/*", False),
        ("hobs/s/**", "hobs/s/status/plant/0", True),
        ("hobs/s/status/*/*", "hobs/s/status/plant", False),
        ("hobs/s/**", "hobs/t/status/plant/0", False),
    ],
)
def test_key_expressions_meet_chunk_by_chunk(a: str, b: str, meet: bool) -> None:
    assert intersects(a, b) is meet and intersects(b, a) is meet


async def test_messages_arrive_in_the_order_each_sender_sent_them() -> None:
    bus = MemoryBus()
    one, two, reader = (bus.port(WIRE, "agent", i) for i in (1, 2, 3))
    got: list[tuple[int, int]] = []
    reader.subscribe(KEYS.estimates, Estimate, lambda e: got.append((e.agent, e.j)))
    for j in range(1, 6):
        one.publish(KEYS.estimate(1), Estimate(1, j, 0.0, np.zeros(2)))
        two.publish(KEYS.estimate(2), Estimate(2, j, 0.0, np.zeros(2)))
    await until(lambda: len(got) == 10)
    assert [j for a, j in got if a == 1] == [1, 2, 3, 4, 5]
    assert [j for a, j in got if a == 2] == [1, 2, 3, 4, 5]


async def test_what_an_inline_handler_asks_of_the_loop_runs_on_the_loop() -> None:
    """An inline handler runs on the transport's thread; an asyncio event set from there
    would not wake the loop: ``on_loop`` hands it over (and runs at once on the loop)."""
    import threading

    port = MemoryBus().port(WIRE, "agent", 1)
    done, threads = asyncio.Event(), []

    def on_loop_thread() -> None:
        threads.append(threading.get_ident())
        done.set()

    worker = threading.Thread(target=port.on_loop, args=(on_loop_thread,))
    worker.start()
    worker.join()
    await asyncio.wait_for(done.wait(), 1.0)
    port.on_loop(threads.append, "at once")
    assert threads == [threading.get_ident(), "at once"]


async def test_tokens_appear_for_late_watchers_and_disappear_when_a_process_is_killed() -> None:
    bus = MemoryBus()
    agent, plant = bus.port(WIRE, "agent", 2), bus.port(WIRE, "plant", 0)
    agent.ready()
    seen: list[tuple[str, int, bool]] = []
    plant.watch(lambda role, ident, alive: seen.append((role, ident, alive)))
    await until(lambda: seen == [("agent", 2, True)])
    assert await plant.alive_now() == {"agent/2"}
    bus.kill(agent)
    await until(lambda: len(seen) == 2)
    assert seen[-1] == ("agent", 2, False) and await plant.alive_now() == set()


async def test_a_token_zenoh_never_announced_is_found_by_asking(monkeypatch, caplog) -> None:
    from hobs.node import port as port_module

    monkeypatch.setattr(port_module, "RECOUNT_AFTER", (0.05, 0.1), raising=False)
    bus = MemoryBus()
    plant = bus.port(WIRE, "plant", 0)
    deaf_to(plant, KEYS.alive("agent", 1))
    for i in (1, 2):
        bus.port(WIRE, "agent", i).ready()
    seen: list[tuple[str, int, bool]] = []
    plant.watch(lambda role, ident, alive: seen.append((role, ident, alive)))
    await until(lambda: ("agent", 1, True) in seen)
    await asyncio.sleep(0.3)  # more looks: it is passed on once
    assert sorted(seen) == [("agent", 1, True), ("agent", 2, True)]
    assert [r.getMessage() for r in caplog.records if "found by asking" in r.getMessage()] == [
        "the liveliness token of agent/1 had not been announced to this process 0 s after it "
        "began to watch: found by asking"
    ]


async def test_a_token_found_by_asking_and_then_announced_is_passed_on_once(monkeypatch) -> None:
    from hobs.node import port as port_module

    monkeypatch.setattr(port_module, "RECOUNT_AFTER", (0.05,), raising=False)
    bus = MemoryBus()
    plant = bus.port(WIRE, "plant", 0)
    held: list[tuple[str, bool]] = []
    watch = plant.transport.watch_liveliness
    handlers = []

    def late_watch(key, handler) -> None:  # every announcement held back, and let go later
        handlers.append(handler)
        watch(key, lambda k, alive: held.append((k, alive)))

    plant.transport.watch_liveliness = late_watch
    agent = bus.port(WIRE, "agent", 3)
    agent.ready()
    seen: list[tuple[str, int, bool]] = []
    plant.watch(lambda role, ident, alive: seen.append((role, ident, alive)))
    await until(lambda: seen == [("agent", 3, True)])
    for key, alive in held:
        handlers[0](key, alive)
    bus.kill(agent)
    await until(lambda: len(held) == 2)
    handlers[0](*held[1])
    assert seen == [("agent", 3, True), ("agent", 3, False)]


async def test_asking_does_not_bring_back_a_member_whose_token_went(monkeypatch) -> None:
    """A liveliness query may still answer for a token just gone: only tokens never
    announced are taken from it."""
    from hobs.node import port as port_module

    monkeypatch.setattr(port_module, "RECOUNT_AFTER", (0.05,), raising=False)
    bus = MemoryBus()
    plant, agent = bus.port(WIRE, "plant", 0), bus.port(WIRE, "agent", 2)
    agent.ready()
    seen: list[tuple[str, int, bool]] = []
    plant.watch(lambda role, ident, alive: seen.append((role, ident, alive)))
    await until(lambda: seen == [("agent", 2, True)])
    bus.kill(agent)
    await until(lambda: len(seen) == 2)

    async def stale(key: str, timeout: float = 1.0) -> list[str]:
        return [KEYS.alive("agent", 2)]

    plant.transport.liveliness_get = stale
    await asyncio.sleep(0.3)
    assert seen == [("agent", 2, True), ("agent", 2, False)]


async def test_a_query_ends_when_every_queryable_has_answered_not_at_its_timeout() -> None:
    bus = MemoryBus()
    plant, asker = bus.port(WIRE, "plant", 0), bus.port(WIRE, "cli", 9)
    plant.serve_status(
        lambda common: PlantStatus(
            **common, sample=7, t=0.07, total=100, waiting_for=[], held_at=None
        )
    )
    started = time.monotonic()
    status = await asker.status_of("plant/0", timeout=5.0)
    assert time.monotonic() - started < 1.0
    assert isinstance(status, PlantStatus) and status.sample == 7 and status.role == "plant"


def plant_status(common: dict, sample: int = 0) -> PlantStatus:
    return PlantStatus(**common, sample=sample, t=0.0, total=100, waiting_for=[], held_at=None)


async def test_a_session_past_its_rate_is_refused_and_counted_and_the_others_are_answered() -> None:
    """A session gets ``QUERY_BURST`` queries admitted at once (the clock of the rates held
    still: nothing comes back), all of one process's queryables together; the rest are
    refused unanswered, without reaching a handler, and counted in the status by session.
    The status queries admitted together share one status built for them."""
    bus = MemoryBus()
    plant, flooder, other = (
        bus.port(WIRE, "plant", 0),
        bus.port(WIRE, "cli", 9),
        bus.port(WIRE, "cli", 8),
    )
    plant.queries.clock = lambda: 100.0
    built, handled = [], []
    plant.serve_status(lambda common: built.append(1) or plant_status(common))
    plant.queryable(KEYS.graph, lambda request: handled.append(request.key))
    key = KEYS.status("plant", 0)
    answers = await asyncio.gather(*(flooder.query_payloads(key, timeout=1.0) for _ in range(120)))
    assert sum(len(a) for a in answers) == QUERY_BURST and len(built) == 1
    assert await flooder.query_payloads(KEYS.graph, timeout=1.0) == [] and handled == []
    assert isinstance(await other.status_of("plant/0", timeout=1.0), PlantStatus)
    queries = plant.status().queries
    assert queries.admitted_by == {"cli/9": QUERY_BURST, "cli/8": 1}
    assert queries.refused_by == {"cli/9": 71} and queries.refused == 71
    assert queries.status_builds == 2 and queries.sessions == 2


async def test_a_status_says_everything_done_before_it_was_asked() -> None:
    """Statuses are shared, not kept: a query that comes right after a build waits for the
    next one instead of getting the last (a request and then a status must show it)."""
    bus = MemoryBus()
    plant, asker = bus.port(WIRE, "plant", 0), bus.port(WIRE, "cli", 9)
    state = {"sample": 1}
    plant.serve_status(lambda common: plant_status(common, state["sample"]))
    assert (await asker.status_of("plant/0")).sample == 1
    state["sample"] = 7
    assert (await asker.status_of("plant/0")).sample == 7


def test_each_session_has_its_own_rate_and_the_unnamed_share_one() -> None:
    now = [0.0]
    limiter = QueryLimiter(rate=10.0, burst=3, sessions=2, clock=lambda: now[0])
    assert [limiter.admit("a") for _ in range(4)] == [True, True, True, False]
    now[0] += 0.1  # one more a tenth of a second later
    assert [limiter.admit("a") for _ in range(2)] == [True, False]
    assert [limiter.admit(None) for _ in range(4)] == [True, True, True, False]
    # beyond two sessions, while both are busy: one rate for all the others
    assert limiter.admit("b") and limiter.admit("c")
    assert [limiter.admit("d") for _ in range(2)] == [True, False]
    now[0] += 1.0  # every rate is full again: the sessions kept are forgotten for new ones
    assert limiter.admit("e") and limiter.admit("f")
    stats = limiter.stats()
    assert stats.refused_by == {"a": 2, QueryLimiter.UNNAMED: 1, QueryLimiter.OTHERS: 1}
    assert stats.admitted == 12 and stats.refused == 4 and stats.sessions == 2


async def test_a_zenoh_query_names_the_session_that_asked() -> None:
    from hobs.node import session
    from hobs.node.bridge import Link

    listen = [session.endpoint(session.free_ports(1)[0])]
    seen: list[str | None] = []

    def answer(query) -> None:
        seen.append(query.source)
        query.reply(query.key, b"ok")
        query.finish()

    async with Link(session.config(listen, [])) as a, Link(session.config([], listen)) as b:
        a.queryable(KEYS.status("plant", 0), answer, direct=True)
        async with asyncio.timeout(20.0):
            while not await b.get(KEYS.status("plant", 0), timeout=0.5):
                pass  # until the queryable is known to b
        asker = str(b.session.info.zid())
    assert seen and set(seen) == {asker}


async def test_a_leaving_process_waits_for_the_recorder_and_knows_when_it_did_not_answer() -> None:
    """``drain``: answered by the recorder (or no recorder at all) is True at once; a
    recorder that holds the query without answering (frozen) is False at the timeout."""
    bus = MemoryBus()
    plant = bus.port(WIRE, "plant", 0)
    started = time.monotonic()
    assert await plant.drain(timeout=5.0)
    recorder = bus.port(WIRE, "recorder", 0)
    recorder.serve_status(
        lambda common: PlantStatus(**common, sample=0, t=0.0, total=1, waiting_for=[], held_at=None)
    )
    assert await plant.drain(timeout=5.0)
    assert time.monotonic() - started < 1.0
    frozen = MemoryBus()
    frozen.transport("recorder").queryable(KEYS.status("recorder", 0), lambda query: None)
    assert not await frozen.port(WIRE, "plant", 0).drain(timeout=0.2)


async def test_a_status_from_another_member_than_its_key_names_is_rejected() -> None:
    bus = MemoryBus()
    liar, asker = bus.port(WIRE, "agent", 3), bus.port(WIRE, "cli", 9)

    def answer(request) -> None:
        common = {**liar.common_status(), "role": "plant", "id": 0}
        request.reply(
            KEYS.status("agent", 3),
            PlantStatus(**common, sample=1, t=0.0, total=1, waiting_for=[], held_at=None),
        )

    liar.queryable(KEYS.status("agent", 3), answer)
    assert await asker.statuses(timeout=0.5) == {}
    assert dict(asker.rejected) == {"kind": 1}


async def test_supervise_returns_the_exit_status_a_process_asked_for() -> None:
    bus = MemoryBus()
    port = bus.port(WIRE, "agent", 1)

    async def body() -> None:
        port.ready()
        port.stop(runtime.EXIT_REJOIN, "cut off")
        await asyncio.sleep(10)

    async with asyncio.timeout(30):
        assert await runtime.supervise(port, body(), beat=False) == runtime.EXIT_REJOIN


async def test_supervise_lets_a_process_failure_through_and_ends_on_return() -> None:
    bus = MemoryBus()

    async def broken() -> None:
        raise OSError("disk gone")

    with pytest.raises(OSError, match="disk gone"):
        await runtime.supervise(bus.port(WIRE, "recorder", 0), broken(), beat=False)

    async def done() -> None:
        return None

    async with asyncio.timeout(30):
        assert await runtime.supervise(bus.port(WIRE, "plant", 0), done()) == 0


async def test_a_failed_process_exits_1_and_says_why() -> None:
    port = MemoryBus().port(WIRE, "agent", 1)

    async def body() -> None:
        port.fail("z not finite")
        await asyncio.sleep(10)

    async with asyncio.timeout(30):
        assert await runtime.supervise(port, body(), beat=False) == 1
    assert port.failure == "z not finite"


async def test_the_heartbeat_reports_a_pause_to_the_process(monkeypatch) -> None:
    port = MemoryBus().port(WIRE, "agent", 1)
    pauses: list[float] = []
    port.on_pause(pauses.append)

    async def body() -> None:
        await asyncio.sleep(0.15)
        time.sleep(runtime.FREEZE_NOTICE + 0.1)  # the loop does not run: as under SIGSTOP
        await until(lambda: bool(pauses))

    async with asyncio.timeout(30):
        await runtime.supervise(port, body())
    assert len(pauses) == 1 and pauses[0] >= runtime.FREEZE_NOTICE
    assert port.pauses == pauses


async def test_a_subscription_through_injected_faults_loses_a_partitioned_sender() -> None:
    from hobs.node.netfaults import NetFaults

    bus = MemoryBus()
    receiver = bus.port(WIRE, "agent", 1, faults=NetFaults({}, 1))
    sender = bus.port(WIRE, "agent", 3)
    got: list[Estimate] = []
    receiver.subscribe(KEYS.estimate(3), Estimate, got.append, sender=3)
    receiver.faults.partition(Partition([[1, 2], [3]]).groups)
    sender.publish(KEYS.estimate(3), Estimate(3, 1, 0.0, np.zeros(2)))
    await until(lambda: receiver.faults.counts["partitioned"] == 1)
    receiver.faults.partition(None)
    sender.publish(KEYS.estimate(3), Estimate(3, 2, 0.0, np.zeros(2)))
    await until(lambda: len(got) == 1)
    assert got[0].j == 2


def test_a_port_needs_no_zenoh() -> None:
    assert Port.__module__ == "hobs.node.port"


async def test_a_final_status_keeps_the_one_a_predecessor_left(tmp_path) -> None:
    """A member started again (cut off, or restarted) leaves its status where its
    predecessor did: the earlier one is kept beside it, so that what the member missed
    before still counts in the summary."""
    from hobs.files import versions
    from hobs.node.runtime import read_final_status, write_final_status

    path = tmp_path / "agent-2.status.json"
    assert versions(path) == []
    bus = MemoryBus()
    for n in (1, 2, 3):
        port = bus.port(WIRE, "plant", 0)
        port.serve_status(
            lambda common, n=n: PlantStatus(
                **common, sample=n, t=0.0, total=100, waiting_for=[], held_at=None
            )
        )
        write_final_status(port, path)
    (tmp_path / "agent-2.status.x.json").write_text("{}")  # not a kept version
    kept = versions(path)
    assert [p.name for p in kept] == [
        "agent-2.status.1.json",
        "agent-2.status.2.json",
        "agent-2.status.json",
    ]
    assert [read_final_status(p).sample for p in kept] == [1, 2, 3]
