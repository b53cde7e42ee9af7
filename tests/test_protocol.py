"""The protocol and the agents' logic without processes: codecs, the agent node on a fake
transport, the graph timeline and the topology controller."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hobs.agent.node import BEFORE_START, AgentNode
from hobs.core.graph import is_strongly_connected
from hobs.protocol import codec
from hobs.protocol.codec import Rejected
from hobs.protocol.control import Command
from hobs.protocol.keys import Keys
from hobs.protocol.messages import (
    Clock,
    Estimate,
    GraphUpdate,
    GraphVersion,
    Numbering,
    Wire,
    Z,
)
from hobs.sim.simulator import simulate
from hobs.topology.controller import Controller, Refused
from tests.conftest import example


@pytest.fixture
def wire() -> Wire:
    return Wire("demo", n=4, outputs=[1, 1, 1], q=45, events=30)


def test_keys() -> None:
    keys = Keys("demo")
    assert keys.z(2, 7, 3) == "hobs/demo/agent/2/z/7/3"
    assert keys.parse(keys.z(2, 7, 3)) == ("agent", "2", "z", "7", "3")
    assert keys.parse("hobs/other/agent/2/estimate") is None
    with pytest.raises(ValueError, match="swarm name"):
        Keys("bad/name")


def test_round_trips(wire: Wire) -> None:
    z = np.array([1.0, -2.5, 3e-300, 4e300])
    got = wire.read_z(("agent", "2", "z", "7", "3"), wire.z(2, 7, 3, 6.6, z))
    assert (got.agent, got.j, got.k, got.t) == (2, 7, 3, 6.6)
    assert np.array_equal(got.z, z) and got.z.dtype == np.float64
    y = np.arange(12.0).reshape(12, 1)
    s = wire.read_samples(1, wire.samples(1, 500, 0.5, y))
    assert s.k0 == 500 and np.array_equal(s.y, y)
    e = wire.read_estimate(3, wire.estimate(3, 4, 4.0, z))
    assert e.j == 4 and np.array_equal(e.x, z)
    c = wire.read_clock(wire.clock(Clock(10, 0.01, "realtime", 2.0, 1.5e9, False)))
    assert c == Clock(10, 0.01, "realtime", 2.0, 1.5e9, False)
    v = GraphVersion(3, 2.5, [[1, 2], [2], [2, 3]], [], "set N_2 = [2]")
    assert wire.read_graph(wire.graph(GraphUpdate([v], 4.0))) == GraphUpdate([v], 4.0)
    cmd = Command("set", 2, [1, 2], 9.0, False)
    got = wire.read_control(Command, wire.encode(cmd, "cli/77", Numbering().next))
    assert (got.message, got.sender) == (cmd, "cli/77") and got.seq is not None


def body(**fields) -> bytes:
    base = {
        "v": codec.VERSION,
        "kind": "z",
        "swarm": "demo",
        "from": "agent/2",
        "t": 0.5,
        "j": 1,
        "k": 3,
        "z": codec.array(np.zeros(4)),
    }
    base.update(fields)
    return msgpack.packb({k: v for k, v in base.items() if v is not None}, use_bin_type=True)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\x00\x01garbage", "malformed"),
        (msgpack.packb([1, 2, 3]), "malformed"),
        (body()[:20], "malformed"),
        (body(v=7), "version"),
        (body(kind="y"), "kind"),
        (body(swarm="elsewhere"), "swarm"),
        (body(**{"from": "agent/3"}), "sender"),
        (body(j=2), "sender"),
        (body(t=float("nan")), "nonfinite"),
        (body(t=None), "malformed"),
        (body(z=codec.array(np.zeros(5))), "shape"),
        (body(z=codec.array(np.zeros((2, 2)))), "shape"),
        (body(z={"dtype": "<f8", "shape": [4], "data": b"\x00" * 31}), "shape"),
        (body(z={"dtype": ">f8", "shape": [4], "data": b"\x00" * 32}), "dtype"),
        (body(z=codec.array(np.array([0, np.nan, 0, 0]))), "nonfinite"),
        (body(z=[0.0, 0.0, 0.0, 0.0]), "malformed"),
        (body(j=True), "malformed"),
    ],
)
def test_every_malformed_z_is_rejected_with_its_reason(
    wire: Wire, payload: bytes, reason: str
) -> None:
    with pytest.raises(Rejected) as err:
        wire.read_z(("agent", "2", "z", "1", "3"), payload)
    assert err.value.reason == reason


@pytest.mark.parametrize("chunk", ["\u00b2", "+1", " 1", "1_0", "\u0661"])
def test_a_key_whose_index_is_not_ascii_digits_is_rejected_not_a_crash(
    wire: Wire, chunk: str
) -> None:
    """``'\u00b2'.isdigit()`` is true and ``int('\u00b2')`` fails; ``int('+1')`` is 1."""
    for chunks in (("agent", chunk, "z", "1", "3"), ("agent", "2", "z", chunk, "3")):
        with pytest.raises(Rejected) as err:
            wire.read_z(chunks, body())
        assert err.value.reason == "sender"
    with pytest.raises(Rejected):
        wire.decode(Estimate, f"hobs/demo/agent/{chunk}/estimate", body())


FIELDS = {
    "v": st.sampled_from([codec.VERSION, 2, "1", None]),
    "kind": st.sampled_from(["z", "y", None]),
    "swarm": st.sampled_from(["demo", "other"]),
    "from": st.sampled_from(["agent/2", "agent/3", None]),
    "t": st.one_of(st.floats(), st.integers(-2, 2), st.none()),
    "j": st.one_of(st.integers(-1, 40), st.booleans(), st.floats(0, 3), st.none()),
    "k": st.one_of(st.integers(-1, 50), st.booleans(), st.none()),
    "z": st.one_of(
        st.lists(st.floats(), min_size=3, max_size=5).map(lambda v: codec.array(np.array(v))),
        st.fixed_dictionaries(
            {
                "dtype": st.sampled_from(["<f8", ">f8", "<f4"]),
                "shape": st.sampled_from([[4], [2, 2], [4.0], "4"]),
                "data": st.binary(min_size=30, max_size=34),
            }
        ),
        st.none(),
    ),
}


CHUNKS = ["1", "2", "3", "02", "0", "9", "31", "45", "", "x", "+1", " 2", "\u0663", "\u00b2"]
"""Key chunks: digits, too large, empty, not digits, digits that are not ASCII."""


@settings(max_examples=1000, deadline=None)
@given(
    fields=st.fixed_dictionaries({}, optional=FIELDS),
    label=st.sampled_from(["2", *CHUNKS]),
    j=st.sampled_from(["1", "2", "31", *CHUNKS]),
    k=st.sampled_from(["3", *CHUNKS]),
)
def test_the_fast_z_path_takes_exactly_what_the_checks_take(fields, label, j, k) -> None:
    """The hot path's one-step check accepts a z only if every check accepts it, and then
    gives the same z; everything else goes to the checks, which say what is wrong."""
    wire = Wire("demo", n=4, outputs=[1, 1, 1], q=45, events=30)
    payload = body(**fields)
    chunks = ("agent", label, "z", j, k)
    fast = wire._well_formed_z(chunks, payload)
    try:
        checked = wire._checked_z(chunks, payload)
    except Rejected:
        assert fast is None
        return
    if fast is not None:
        assert (fast.agent, fast.j, fast.k, fast.t) == (
            checked.agent,
            checked.j,
            checked.k,
            checked.t,
        )
        assert fast.z.tobytes() == checked.z.tobytes()


def test_a_well_formed_z_takes_the_fast_path(wire: Wire) -> None:
    payload = wire.z(2, 1, 3, 0.5, np.arange(4.0))
    assert payload == codec.encode("z", "demo", "agent/2", 0.5, j=1, k=3, z=np.arange(4.0))
    got = wire._well_formed_z(("agent", "2", "z", "1", "3"), payload)
    assert got is not None and got.z.tolist() == [0.0, 1.0, 2.0, 3.0]


def test_implausible_indices_are_rejected(wire: Wire) -> None:
    with pytest.raises(Rejected, match="future"):
        wire.read_z(("agent", "2", "z", "1", "45"), body(k=45))
    with pytest.raises(Rejected, match="future"):
        wire.read_z(("agent", "2", "z", "31", "3"), body(j=31))
    with pytest.raises(Rejected, match="sender"):
        wire.read_z(("agent", "9", "z", "1", "3"), body(**{"from": "agent/9"}))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash_a_decoder(data: bytes) -> None:
    w = Wire("demo", n=4, outputs=[1, 2], q=5, events=3)
    for read in (
        lambda: w.read_z(("agent", "1", "z", "1", "1"), data),
        lambda: w.read_samples(2, data),
        lambda: w.read_graph(data),
        lambda: w.read_clock(data),
        lambda: w.read_control(Command, data),
        lambda: w.read_status("hobs/demo/status/agent/1", data),
        lambda: w.read_estimate(1, data),
        lambda: w.read_truth(data),
    ):
        with pytest.raises(Rejected):
            read()


class FakeTransport:
    """Delivers every published z to every node at once (lockstep) or drops chosen ones."""

    def __init__(self) -> None:
        self.nodes: dict[int, AgentNode] = {}
        self.estimates: dict[tuple[int, int], np.ndarray] = {}
        self.drop: set[tuple[int, int, int]] = set()
        self.queue: list[Z] = []

    def for_agent(self, i: int):
        transport = self

        class Out:
            def publish_z(self, j, k, t, z):
                if (i, j, k) not in transport.drop:
                    transport.queue.append(Z(i, j, k, t, z.copy()))

            def publish_estimate(self, j, t, x):
                transport.estimates[(j, i)] = x.copy()

            def listen_to(self, agents):
                pass

        return Out()

    def pump(self) -> None:
        while self.queue:
            msg = self.queue.pop(0)
            for i, node in self.nodes.items():
                if i != msg.agent:
                    node.on_z(msg)


def run_nodes(
    design, lockstep: bool = True, drop=(), transport=None
) -> dict[tuple[int, int], np.ndarray]:
    """All agents' nodes in one process, fed samples by the plant model and graph by the controller."""
    from hobs.core.plant import Plant

    transport = transport or FakeTransport()
    transport.drop = set(drop)
    controller = Controller(design)
    plant = Plant(design)
    for a in design.agents:
        node = AgentNode(design, a.id, lockstep, transport.for_agent(a.id))
        transport.nodes[a.id] = node
    for node in transport.nodes.values():
        node.alive = set(transport.nodes) - {node.id}
    splits = np.cumsum([a.s_i for a in design.agents])[:-1]
    total = design.events * design.event_samples
    update = controller.advance(0.0)
    for node in transport.nodes.values():
        node.on_graph(update)
        node.start()
    transport.pump()
    block = 50
    while plant.k < total:
        k0 = plant.k
        _, ys = plant.advance(block)
        for a, y in zip(design.agents, np.split(ys, splits, axis=1), strict=True):
            transport.nodes[a.id].on_samples(k0, y)
        update = controller.advance(plant.k * design.h)
        for node in transport.nodes.values():
            if update is not None:
                node.on_graph(update)
        transport.pump()
        if not lockstep:  # every slot that has ended by now, slot by slot, all agents in step
            d = design
            while True:
                pending = [n for n in transport.nodes.values() if not n.finished]
                due = [n for n in pending if n.tau_k(n.done + 1) + d.tau / d.q <= plant.k * d.h]
                if not due:
                    break
                slot = min((n.event, n.done + 1) for n in due)
                for n in due:
                    if (n.event, n.done + 1) == slot:
                        n.on_slot(*slot, deadline=True)
                transport.pump()
    return transport.estimates


@pytest.mark.parametrize("name", ["paper", "switching", "random6"])
def test_agent_nodes_on_a_fake_transport_equal_the_simulator(name: str) -> None:
    design = example(name, run={"duration": 8.0})
    estimates = run_nodes(design)
    sim = simulate(design)
    got = np.array(
        [[estimates[(j, a.id)] for a in design.agents] for j in range(1, design.events + 1)]
    )
    scale = np.linalg.norm(sim.event_x, axis=1)[:, None, None]
    assert np.max(np.abs(got - sim.event_xhat) / scale) < 1e-12


def test_realtime_node_leaves_a_missing_z_out_of_that_average() -> None:
    """Dropping agent 2's z_2(3) of event 1: agents 1 and 3 average without it at iteration 4."""
    design = example("paper", run={"duration": 3.0})
    intact = run_nodes(design, lockstep=False)
    assert np.allclose(
        [intact[(3, a.id)] for a in design.agents],
        simulate(design).event_xhat[2],
        rtol=0,
        atol=1e-9,
    )
    transport = FakeTransport()
    hurt = run_nodes(design, lockstep=False, drop={(2, 1, 3)}, transport=transport)
    assert not np.allclose(hurt[(1, 1)], intact[(1, 1)])
    # its neighbours 1 and 3 missed it once; agent 2's own z is always in its own average
    assert {i: n.counts["missing"] for i, n in transport.nodes.items()} == {1: 1, 2: 0, 3: 1}
    assert all(n.finished for n in transport.nodes.values())


class NoOutputs:
    """A node's outputs, thrown away."""

    def publish_z(self, *a):
        pass

    def publish_estimate(self, *a):
        pass

    def listen_to(self, agents):
        pass


def test_node_counts_stale_duplicate_and_future() -> None:
    design = example("paper", run={"duration": 3.0})

    node = AgentNode(design, 1, True, NoOutputs())
    z = np.zeros(4)
    for j in range(1, 200):  # before it starts, a node cannot tell the future: it keeps a few
        node.on_z(Z(3, j, 0, 0.5, z))
    assert len(node.inbox) == BEFORE_START
    node.start()
    assert list(node.inbox) == [(1, 0)]  # only its own z(0): event 1 is the first
    node.on_z(Z(2, 1, 0, 0.5, z))
    node.on_z(Z(2, 1, 0, 0.5, z))
    node.on_z(Z(2, 9, 0, 0.5, z))
    assert node.counts["rejected_duplicate"] == 1
    assert node.counts["rejected_future"] == 1
    node.on_samples(0, np.zeros((10, 1)))
    node.on_samples(5, np.zeros((3, 1)))
    assert node.counts["samples_stale"] == 3 and node.next_sample == 10


def test_controller_refuses_a_graph_that_is_not_strongly_connected() -> None:
    c = Controller(example("paper"))
    c.advance(1.0)
    with pytest.raises(Refused, match="information from agent 3 would never reach agents 1, 2"):
        c.apply(Command("set", 2, [1, 2], 5.0, False))
    with pytest.raises(Refused, match="too late"):
        c.apply(Command("set", 1, [1, 2, 3], 2.0, False))
    change = c.apply(Command("set", 2, [1, 2], 5.0, True))  # --force
    assert change.at == 5.0
    c.advance(10.0)
    assert [v.at for v in c.versions] == [0.0, 5.0]
    assert c.versions[1].neighbors == [[1, 2], [1, 2], [2, 3]]


def test_controller_refuses_a_set_that_changes_nothing_and_takes_one_that_pins_a_list() -> None:
    """``hobs soak`` seed 8 (resilient4): a set of N_3 to the list it had was accepted, made
    no graph version (there was none to make) and said nothing of it. Now it is refused,
    saying why; on a switching graph the same list, which the base graph later switches
    away from, is a change (it keeps N_i so from then on)."""
    c = Controller(example("resilient4"))
    c.advance(1.0)
    with pytest.raises(
        Refused, match=r"^N_3 is \[1, 2, 3, 4\] from t = 5 s already: nothing to change$"
    ):
        c.apply(Command("set", 3, [1, 2, 4], 5.0, False))
    switching = Controller(example("switching"))
    switching.advance(0.5)
    change = switching.apply(Command("set", 2, [1], 3.0, True))  # N_2 = [1, 2] until 5.55 s
    assert change.neighbors == (1, 2)


def test_controller_default_time_is_the_next_window_after_the_horizon() -> None:
    design = example("paper")
    c = Controller(design)
    c.advance(3.2)  # horizon 5.2 = 3.2 + 2 T
    change = c.apply(Command("remove", 1, None, None, False))
    assert change.at == 5.5  # the window [5.5, 6) opens after 5.2


def test_removing_an_agent_keeps_random_graphs_strongly_connected() -> None:
    design = example("random6")
    c = Controller(design)
    c.advance(0.0)
    c.apply(Command("remove", 4, None, 3.0, False))
    c.apply(Command("add", 4, None, 6.0, False))
    c.advance(8.0)
    for v in c.versions:
        present = [i for i in range(6) if i + 1 not in v.absent]
        from hobs.core.graph import from_neighbor_lists

        adj = from_neighbor_lists(v.neighbors, 6)[np.ix_(present, present)]
        assert is_strongly_connected(adj)
        if 3.0 <= v.at < 6.0:
            assert v.absent == [4] and all(4 not in n for k, n in enumerate(v.neighbors) if k != 3)
        else:
            assert v.absent == []


def test_lockstep_node_waits_for_a_block_that_was_overtaken() -> None:
    design = example("paper", run={"duration": 3.0})
    nodes = {}
    ys = np.arange(40.0).reshape(40, 1)

    for lockstep in (True, False):
        node = nodes[lockstep] = AgentNode(design, 1, lockstep, NoOutputs())
        node.on_samples(0, ys[:10])
        node.on_samples(20, ys[20:30])  # came before the block it follows
        node.on_samples(10, ys[10:20])
        node.on_samples(30, ys[30:])
    assert nodes[True].next_sample == 40 and nodes[True].counts["samples_missing"] == 0
    assert nodes[False].counts["samples_missing"] == 10  # realtime does not wait: time moves on
    stuck = nodes[True]
    stuck.on_samples(50, ys[:10])  # 40..49 never come
    assert stuck.next_sample == 40
    stuck.skip_gap()
    assert stuck.next_sample == 60 and stuck.counts["samples_missing"] == 10


def test_unreachable_agents_beyond_the_few_named_are_counted_in_words() -> None:
    """It ended '; and 3 more source(s)'."""
    import numpy as np

    from hobs.core.graph import describe_unreachable

    adjacency = np.eye(4, dtype=bool)
    assert describe_unreachable(adjacency, limit=1) == (
        "information from agent 1 never reaches agents 2, 3, 4 (and from 3 other agents)"
    )


BOMB = b"\xdd" + (5_000_000).to_bytes(4, "big") + b"\xc0" * 5_000_000
"""Well-formed msgpack: an array of five million nils. Decoding it took 0.3-0.6 s and 200 MB:
a handful a second on an agent's own keys (or as query payloads) stalled its neighbours
past their lease."""


def test_a_payload_larger_than_its_kind_may_be_is_refused_before_it_is_decoded(
    wire: Wire,
) -> None:
    for read in (
        lambda: wire.read_z(("agent", "2", "z", "1", "3"), BOMB),
        lambda: wire.read_estimate(2, BOMB),
        lambda: wire.read_truth(BOMB),
        lambda: wire.read_control(Command, BOMB),
    ):
        started = time.perf_counter()
        with pytest.raises(Rejected) as err:
            read()
        assert time.perf_counter() - started < 0.05
        assert err.value.reason == "malformed" and "(not decoded)" in str(err.value)


async def test_a_query_payload_of_more_than_a_few_kilobytes_is_refused_undecoded() -> None:
    from hobs.node.memory import MemoryBus

    bus = MemoryBus()
    agent = bus.port(Wire("demo", 4, [1, 1, 1], 45, 30), "agent", 2)
    seen = []
    agent.queryable("hobs/demo/agent/2/estimate", lambda r: seen.append(r.error), kinds=Command)
    asker = bus.port(Wire("demo", 4, [1, 1, 1], 45, 30), "agent", 1)
    started = time.perf_counter()
    await asker.transport.get("hobs/demo/agent/2/estimate", BOMB, timeout=0.5)
    assert time.perf_counter() - started < 0.3
    assert [str(e) for e in seen] == ["malformed: a query of 5000005 bytes"]
    assert agent.rejected == {"malformed": 1}
