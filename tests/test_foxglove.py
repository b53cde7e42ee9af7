"""The live view in Foxglove: the recorder's rows as channel messages (``Live``, on a list),
served by foxglove-sdk to a WebSocket client speaking the Foxglove protocol, the flags'
errors as one line before anything starts, and a swarm watched live whose messages equal
its recording."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import struct
import sys
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hobs.cli import main
from hobs.core.design import Design
from hobs.errors import ConfigError
from hobs.recorder import live as live_module
from hobs.recorder.live import KEEP_EVENTS, FoxgloveSink, Live, address, url
from hobs.recorder.store import Recording, vector
from hobs.report import channels
from tests.conftest import EXAMPLES, example
from tests.swarm import swarm_up
from tests.test_recorder_process import ListSink

PAPER = str(EXAMPLES / "paper.toml")
SUBPROTOCOL = "foxglove.sdk.v1"
"""What foxglove-sdk's server speaks (the Foxglove WebSocket protocol, v1 messages)."""
BOUND = 10.0
"""Seconds any one wait on the in-process server may take (each takes milliseconds)."""

websockets = pytest.importorskip("websockets")


@pytest.fixture(scope="module")
def design() -> Design:
    return example("paper")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- the rows as messages ----------------------------------------------------------------

JSON_TYPES = {
    "number": (int, float),
    "integer": (int,),
    "string": (str,),
    "boolean": (bool,),
    "array": (list,),
    "null": (type(None),),
}


def conforms(value: Any, schema: dict[str, Any]) -> bool:
    """``value`` against the small part of JSON Schema that ``channels.SCHEMAS`` uses."""
    kinds = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
    if isinstance(value, bool) and "boolean" not in kinds:
        return False
    if not any(isinstance(value, JSON_TYPES[k]) for k in kinds if k != "object"):
        if "object" not in kinds or not isinstance(value, dict):
            return False
        fields = schema["properties"]
        return set(schema["required"]) <= set(value) <= set(fields) and all(
            conforms(v, fields[k]) for k, v in value.items()
        )
    if isinstance(value, list):
        return all(conforms(v, schema["items"]) for v in value)
    return True


def truth_row(design: Design, j: int, x: np.ndarray) -> tuple[str, tuple]:
    k = j * design.event_samples
    return "truth", (k, k * design.h, vector(x))


def estimate_row(design: Design, j: int, agent: int, x: np.ndarray) -> tuple[str, tuple]:
    return "estimates", (j, agent, j * design.T, vector(x), 1_700_000_000.0 + j)


rows_of_a_run = st.integers(1, 5).flatmap(
    lambda events: st.tuples(
        st.just(events),
        st.lists(st.sampled_from([1, 2, 3]), min_size=1, max_size=3, unique=True),
        st.lists(st.floats(-1e3, 1e3), min_size=4 * (events + 1), max_size=4 * (events + 1)),
        st.randoms(use_true_random=False),
    )
)


@settings(max_examples=60, deadline=None)
@given(rows_of_a_run)
def test_each_estimate_gets_its_error_once_whichever_comes_first(design: Design, run) -> None:
    events, agents, numbers, rng = run
    x = np.array(numbers).reshape(events + 1, 4)
    xhat = {(j, a): x[j] + a for j in range(1, events + 1) for a in agents}
    rows = [truth_row(design, j, x[j]) for j in range(1, events + 1)]
    rows += [estimate_row(design, j, a, xi) for (j, a), xi in xhat.items()]
    rng.shuffle(rows)
    sink = ListSink()
    live = Live(sink, design)
    for table, row in rows:
        live.row(table, row)
    for a in agents:
        served = {m["j"]: m["x"] for m in sink.on(channels.estimate(a))}
        assert served == {j: xhat[j, a].tolist() for j in range(1, events + 1)}
        errors = sorted((m["j"], m["error"], m.get("relative")) for m in sink.on(channels.error(a)))
        expected = []
        for j in range(1, events + 1):
            error = float(np.linalg.norm(xhat[j, a] - x[j]))
            scale = float(np.linalg.norm(x[j]))
            expected.append((j, error, error / scale if scale > 0 else None))
        assert errors == expected
    assert sorted(m["k"] for m in sink.on(channels.TRUTH)) == [
        j * design.event_samples for j in range(1, events + 1)
    ]
    for topic, message, t in sink.sent:
        assert conforms(message, channels.SCHEMAS[sink.topics[topic]]), (topic, message)
        assert t == message["t"]


def test_what_is_kept_for_the_errors_is_bounded(design: Design) -> None:
    sink = ListSink()
    live = Live(sink, design)
    x = np.ones(design.n)
    for j in range(1, 500):
        live.row(*estimate_row(design, j + 1000, 1, x))  # their true state never comes
        live.row(*truth_row(design, j, x))
    assert len(live.truth) == KEEP_EVENTS and len(live.waiting) == KEEP_EVENTS
    live.row(*estimate_row(design, 499 - KEEP_EVENTS + 1, 2, 2 * x))  # still kept
    live.row(*estimate_row(design, 499 - KEEP_EVENTS, 2, 2 * x))  # forgotten
    assert [m["j"] for m in sink.on(channels.error(2))] == [499 - KEEP_EVENTS + 1]
    assert len(sink.on(channels.estimate(2))) == 2  # served all the same


KILL = "kill agent/2 (pid 42)"
PAUSE = "the recorder did not run for 0.95 s"


def test_graph_faults_and_membership_are_served_as_recorded(design: Design) -> None:
    sink = ListSink()
    live = Live(sink, design)
    live.row("graph", (3, 7.5, "[[1, 2], [1, 2], [3]]", "[]", "set 3"))
    live.row("graph", (3, 7.5, "[[1, 2], [1, 2], [3]]", "[]", "set 3"))  # heard twice
    live.row("faults", (1_700_000_000.5, 7.0, "kill", KILL))
    live.row("faults", (1_700_000_001.5, -0.4, "paused", PAUSE))
    live.row("membership", (1_700_000_002.5, 8.0, "agent", 2, 0))
    live.row("meta", ("config", "name = 'paper'"))
    assert sink.sent == [
        (channels.GRAPH, channels.graph_message(3, 7.5, [[1, 2], [1, 2], [3]], [], "set 3"), 7.5),
        (channels.FAULTS, channels.fault_message(1_700_000_000.5, 7.0, "kill", KILL), 7.0),
        (channels.FAULTS, channels.fault_message(1_700_000_001.5, -0.4, "paused", PAUSE), -0.4),
        (
            channels.MEMBERSHIP,
            channels.membership_message(1_700_000_002.5, 8.0, "agent", 2, False),
            8.0,
        ),
    ]
    assert all(conforms(m, channels.SCHEMAS[sink.topics[to]]) for to, m, _ in sink.sent)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("8765", ("127.0.0.1", 8765)),
        ("0.0.0.0:9000", ("0.0.0.0", 9000)),
        ("localhost:1", ("localhost", 1)),
        ("[::1]:65535", ("::1", 65535)),
    ],
)
def test_an_address_is_a_port_or_host_and_port(text: str, expected: tuple[str, int]) -> None:
    assert address(text) == expected
    assert url(*expected).removeprefix("ws://").endswith(text.rpartition(":")[2])
    assert address(url(*expected).removeprefix("ws://")) == expected


# --- the server, to a client -----------------------------------------------------------


class Client:
    """A Foxglove WebSocket client: what the server advertised, and what it received on the
    topics it subscribed to, as ``(topic, log time in ns, message)``."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.advertised: dict[str, dict[str, Any]] = {}
        self.topic_of: dict[int, str] = {}
        self.received: list[tuple[str, int, dict[str, Any]]] = []

    async def hello(self) -> dict[str, Any]:
        """The ``serverInfo``, and the first ``advertise``."""
        info = json.loads(await self.ws.recv())
        self.on_text(json.loads(await self.ws.recv()))
        return info

    def on_text(self, message: dict[str, Any]) -> None:
        if message["op"] == "advertise":
            self.advertised |= {c["topic"]: c for c in message["channels"]}

    async def subscribe(self, *topics: str) -> None:
        subscriptions = []
        for topic in topics:
            sid = len(self.topic_of) + 1
            self.topic_of[sid] = topic
            subscriptions.append({"id": sid, "channelId": self.advertised[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    async def receive(self, count: int | None = None) -> None:
        """Until ``count`` messages are in (None: until the server closes)."""
        with contextlib.suppress(websockets.ConnectionClosed):
            while count is None or len(self.received) < count:
                frame = await self.ws.recv()
                if isinstance(frame, str):
                    self.on_text(json.loads(frame))
                    continue
                assert frame[0] == 0x01  # message data
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                self.received.append((self.topic_of[sid], log_time, json.loads(frame[13:])))

    def on(self, topic: str) -> list[tuple[int, dict[str, Any]]]:
        return [(ns, m) for to, ns, m in self.received if to == topic]


@contextlib.asynccontextmanager
async def connected(port: int) -> AsyncIterator[Client]:
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL]) as ws:
        yield Client(ws)


@pytest.fixture
def server(design: Design) -> Iterator[FoxgloveSink]:
    sink = FoxgloveSink("127.0.0.1", 0, channels.topics([a.id for a in design.agents]))
    yield sink
    sink.close()


async def subscribed(sink: FoxgloveSink, topics: list[str]) -> None:
    """Until the server has the client's subscriptions."""
    async with asyncio.timeout(BOUND):
        while not all(sink.channels[t].has_sinks() for t in topics):
            await asyncio.sleep(0.01)


async def test_a_client_is_told_every_channel_and_gets_what_it_subscribed_to(
    design: Design, server: FoxgloveSink
) -> None:
    live = Live(server, design)
    x, xi = np.array([3.0, 2.0, 4.0, 1.0]), np.array([-4.0, -4.0, -4.0, 0.1])
    async with connected(server.port) as client:
        async with asyncio.timeout(BOUND):
            info = await client.hello()
        assert info["op"] == "serverInfo" and info["name"] == "hobs"
        expected = channels.topics([1, 2, 3])
        assert {t: c["schemaName"] for t, c in client.advertised.items()} == expected
        for topic, channel in client.advertised.items():
            assert (channel["encoding"], channel["schemaEncoding"]) == ("json", "jsonschema")
            assert json.loads(channel["schema"]) == channels.SCHEMAS[expected[topic]]
        wanted = [channels.TRUTH, channels.estimate(1), channels.error(1)]
        await client.subscribe(*wanted)
        await subscribed(server, wanted)
        live.row(*estimate_row(design, 1, 1, xi))
        live.row(*estimate_row(design, 1, 2, xi))  # nobody subscribed
        live.row(*truth_row(design, 1, x))
        async with asyncio.timeout(BOUND):
            await client.receive(count=3)
    error = float(np.linalg.norm(xi - x))
    assert client.received == [
        (channels.estimate(1), 10**9, channels.estimate_message(1, 1, 1.0, xi, 1_700_000_001.0)),
        (channels.TRUTH, 10**9, {"k": design.event_samples, "t": 1.0, "x": x.tolist()}),
        (
            channels.error(1),
            10**9,
            channels.error_message(1, 1, 1.0, error, error / np.linalg.norm(x)),
        ),
    ]


async def test_a_client_that_subscribes_mid_run_gets_the_graph_in_force(
    design: Design, server: FoxgloveSink
) -> None:
    """The graph may not change for the rest of the run: a client that subscribes after it
    was published is sent the version in force and the ones announced after it, not the
    superseded ones, and then what comes, once."""
    live = Live(server, design)
    x = np.array([3.0, 2.0, 4.0, 1.0])
    versions = [
        (1, 0.0, "[[1, 2], [1, 2, 3], [2, 3]]", "[]", "initial"),
        (2, 3.0, "[[1, 2], [1, 2], [3]]", "[]", "set 2"),
        (3, 8.0, "[[1], [2], [3]]", "[]", "set 3"),
    ]
    live.row("graph", versions[0])
    live.row("graph", versions[1])
    live.row(*truth_row(design, 5, x))  # t = 5 s: version 2 is in force, 3 is to come
    live.row("graph", versions[2])
    later = (4, 9.0, "[[1, 2], [1, 2], [3]]", "[]", "set 4")
    async with connected(server.port) as client:
        async with asyncio.timeout(BOUND):
            await client.hello()
            await client.subscribe(channels.GRAPH)
            await client.receive(count=2)
        live.row("graph", later)
        live.row("graph", versions[2])  # heard again: not sent again
        async with asyncio.timeout(BOUND):
            await client.receive(count=3)
        await asyncio.sleep(0.2)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(0.3):
                await client.receive(count=4)

    def message(v: tuple) -> dict:
        return channels.graph_message(v[0], v[1], json.loads(v[2]), json.loads(v[3]), v[4])

    assert [m for _, m in client.on(channels.GRAPH)] == [
        message(versions[1]),
        message(versions[2]),
        message(later),
    ]


def test_a_second_server_on_the_same_port_is_refused_in_one_line(server: FoxgloveSink) -> None:
    with pytest.raises(ConfigError) as refused:
        FoxgloveSink("127.0.0.1", server.port)
    assert str(refused.value) == (
        f"--foxglove: cannot listen on 127.0.0.1:{server.port}: the port is in use"
    )


# --- the command line ------------------------------------------------------------------


class Started(Exception):
    """Raised by the trap: something would have started."""


@pytest.fixture
def nothing_starts(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A private registry, and a trap on the launcher's loop and on a member's."""
    import hobs.cli.swarm_cmd
    import hobs.node.runtime

    def trap(coroutine: Any, *args: object, **kwargs: object) -> None:
        coroutine.close()
        raise Started

    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(tmp_path / "registry"))
    monkeypatch.setattr(hobs.cli.swarm_cmd.asyncio, "run", trap)
    monkeypatch.setattr(hobs.node.runtime.asyncio, "run", trap)


def one_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """``hobs ARGV`` exits 2 with one line on stderr (returned), and starts nothing."""
    status = main(argv)
    out, err = capsys.readouterr()
    assert status == 2 and out == "" and len(err.splitlines()) == 1, err
    return err.rstrip("\n")


@pytest.mark.usefixtures("nothing_starts")
@pytest.mark.parametrize(
    ("value", "line"),
    [
        ("0", "port 0 is not in 1..65535"),
        ("65536", "port 65536 is not in 1..65535"),
        ("eighty", "'eighty' is not a port or HOST:PORT"),
        (":8765", "':8765' has an empty host"),
        ("no-such-host.invalid:8765", "cannot listen on no-such-host.invalid:8765: "),
    ],
)
def test_a_bad_foxglove_address_is_one_line(
    value: str, line: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["swarm", "up", PAPER, "--out", str(tmp_path / "run"), "--foxglove", value]
    assert one_error(argv, capsys).startswith(f"hobs: error: --foxglove: {line}")
    assert not (tmp_path / "run").exists()


@pytest.mark.usefixtures("nothing_starts")
def test_a_port_in_use_is_one_line_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        in_use = f"hobs: error: --foxglove: cannot listen on 127.0.0.1:{port}: the port is in use"
        up = ["swarm", "up", PAPER, "--out", str(tmp_path / "run"), "--foxglove", str(port)]
        assert one_error(up, capsys) == in_use
        assert not (tmp_path / "run").exists()
        record = ["record", PAPER, "--out", str(tmp_path / "rec"), "--connect", "tcp/127.0.0.1:9"]
        assert one_error([*record, "--foxglove", f"127.0.0.1:{port}"], capsys) == in_use


@pytest.mark.usefixtures("nothing_starts")
def test_without_the_sdk_foxglove_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove: ImportError
    argv = ["swarm", "up", PAPER, "--out", str(tmp_path / "run"), "--foxglove"]
    assert one_error(argv, capsys) == (
        "hobs: error: --foxglove needs foxglove-sdk: pip install 'hobs[live]'"
    )
    assert live_module.NEEDS_SDK in one_error([*argv[:-1], "--foxglove", "9"], capsys)


# --- a swarm, watched live ---------------------------------------------------------------


def wait_for_line(run, text: str, timeout: float = 30.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = run.lines.get(timeout=max(0.0, deadline - time.monotonic()))
        if line is None:
            raise AssertionError(f"swarm exited before saying {text!r}:\n{''.join(run.stderr)}")
        if text in line:
            return line
    raise AssertionError(f"no {text!r} within {timeout} s:\n{''.join(run.stderr)}")


@pytest.mark.untimed
def test_a_client_receives_the_estimates_while_the_swarm_runs(
    design: Design, tmp_path: Path
) -> None:
    port = free_port()
    wanted = [channels.estimate(1), channels.TRUTH, channels.error(1)]

    async def watch() -> Client:
        async with connected(port) as client:
            await client.hello()
            await client.subscribe(*wanted)
            async with asyncio.timeout(90):
                await client.receive()  # until the recorder stops
            return client

    args = ("--duration", "8", "--speed", "2", "--foxglove", str(port))
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, *args) as run:
        run.wait_ready()
        line = wait_for_line(run, "foxglove live view on")
        assert line == f"foxglove live view on ws://127.0.0.1:{port}\n"
        client = asyncio.run(watch())
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    recording = Recording(run.out)
    recorded = {(j, a): np.frombuffer(x, "<f8") for j, a, _, x in recording.estimates}
    truth = dict(zip(recording.truth_k.tolist(), recording.truth_x, strict=True))
    estimates = client.on(channels.estimate(1))
    assert estimates, "no estimate arrived while the swarm ran"
    for ns, m in estimates:
        assert (m["agent"], ns) == (1, round(m["t"] * 1e9))
        assert m["x"] == recorded[m["j"], 1].tolist()  # the same numbers, to the last bit
    states = client.on(channels.TRUTH)
    assert len(states) > len(estimates)
    assert all(m["x"] == truth[m["k"]].tolist() for _, m in states)
    errors = {m["j"]: m["error"] for _, m in client.on(channels.error(1))}
    assert errors
    for j, error in errors.items():
        x = truth[j * design.event_samples]
        assert error == float(np.linalg.norm(recorded[j, 1] - x))
