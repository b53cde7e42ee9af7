"""The recorder's live view (``hobs record --foxglove``, ``hobs swarm up --foxglove``): every
row it records, served as it comes over the Foxglove WebSocket protocol on the channels of
``hobs.report.channels``, plus each agent's error once the true state at its event is in.

``Live`` turns rows into channel messages on a ``Sink``: ``FoxgloveSink`` is the server of
foxglove-sdk (an optional extra, imported only here), a unit test's fake is a list. A
message's log time is its simulated ``t`` in nanoseconds, as in the MCAP export. Logging
never blocks the recorder: the server queues up to ``BACKLOG`` messages per client and drops
a slow client's oldest, and a channel nobody subscribes to encodes nothing. Clients see what
is logged after they subscribe (the server keeps no history: the recording does), except
the graph: a client that subscribes to it mid-run is sent the version in force and any
announced after it at once (the other subscribers see them again), since a graph that
changes seldom would otherwise stay blank.
"""

from __future__ import annotations

import errno
import json
import math
import socket
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from hobs.errors import ConfigError, HobsError
from hobs.report import channels

if TYPE_CHECKING:
    from hobs.core.design import Design

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
BACKLOG = 1024
"""Messages the server holds per client before it drops that client's oldest."""
KEEP_EVENTS = 64
"""Events whose true state is kept for estimates still to come, and as far back as estimates
wait for their true state (an agent publishes ``x_i(t_j)`` shortly after ``t_j``)."""
NEEDS_SDK = "--foxglove needs foxglove-sdk: pip install 'hobs[live]'"


def address(text: str, flag: str = "--foxglove") -> tuple[str, int]:
    """``[HOST:]PORT`` as ``(host, port)``; the host defaults to ``DEFAULT_HOST`` (an IPv6
    host in brackets: ``[::1]:8765``). Raises ``ConfigError`` naming ``flag``."""
    host, colon, port = text.rpartition(":")
    host = host.removeprefix("[").removesuffix("]") if colon else DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise ConfigError(flag, f"{text!r} is not a port or HOST:PORT") from None
    if not 1 <= number <= 65535:
        raise ConfigError(flag, f"port {number} is not in 1..65535")
    if not host:
        raise ConfigError(flag, f"{text!r} has an empty host")
    return host, number


def hostport(host: str, port: int) -> str:
    """``HOST:PORT`` as ``address`` reads it (an IPv6 host in brackets)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def url(host: str, port: int) -> str:
    """Where a Foxglove client connects: ``ws://HOST:PORT``."""
    return f"ws://{hostport(host, port)}"


def require_sdk() -> None:
    """Raises ``HobsError`` (``NEEDS_SDK``) if foxglove-sdk is not installed."""
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise HobsError(NEEDS_SDK) from None


def _cannot_listen(host: str, port: int, reason: str) -> ConfigError:
    return ConfigError("--foxglove", f"cannot listen on {host}:{port}: {reason}")


def check_free(host: str, port: int) -> None:
    """Raises ``ConfigError`` if the live view could not listen on ``host:port`` now (in use,
    or not an address of this machine): one line before anything starts, rather than a
    recorder that exits. Binds as the server does (``SO_REUSEADDR``)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise _cannot_listen(host, port, exc.strerror or str(exc)) from None
    family, kind, proto, _, where = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(where)
        except OSError as exc:
            reason = "the port is in use" if exc.errno == errno.EADDRINUSE else exc.strerror
            raise _cannot_listen(host, port, str(reason)) from None


class Sink(Protocol):
    """Where ``Live`` sends messages: a Foxglove server, or a test's list."""

    def advertise(self, topics: dict[str, str]) -> None:
        """Open these topics, each with its schema's name (``channels.SCHEMAS``)."""

    def log(self, topic: str, message: dict[str, Any], t: float) -> None:
        """Send ``message`` on ``topic``, at simulated time ``t``; never blocks."""

    def close(self) -> None: ...


class FoxgloveSink:
    """A Foxglove WebSocket server on ``host:port`` (foxglove-sdk; port 0: any free one), on
    its own context (two in one process share no channel), with ``topics`` open before it
    listens, so that a client's first ``advertise`` lists them all. Raises ``HobsError``
    without the SDK, and ``ConfigError`` if it cannot listen there."""

    def __init__(
        self, host: str, port: int, topics: dict[str, str] | None = None, name: str = "hobs"
    ) -> None:
        require_sdk()
        import foxglove
        from foxglove.websocket import ServerListener

        sink = self

        class Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:  # the server's thread
                if sink.on_subscribe is not None:
                    sink.on_subscribe(channel.topic)

        self.context = foxglove.Context()
        self.channels: dict[str, Any] = {}
        self.on_subscribe: Callable[[str], None] | None = None
        """Called with a topic when a client subscribes to it."""
        self.advertise(topics or {})
        try:
            self.server = foxglove.start_server(
                name=name,
                host=host,
                port=port,
                context=self.context,
                server_listener=Listener(),
                message_backlog_size=BACKLOG,
            )
        except RuntimeError as exc:  # "FoxgloveError: Failed to bind port: <the OS's reason>"
            text = str(exc)
            reason = "the port is in use" if "in use" in text else text.rsplit(": ", 1)[-1]
            raise _cannot_listen(host, port, reason) from None

    @property
    def port(self) -> int:
        return self.server.port

    def advertise(self, topics: dict[str, str]) -> None:
        import foxglove

        for topic, schema in topics.items():
            if topic not in self.channels:
                self.channels[topic] = foxglove.Channel(
                    topic, schema=channels.SCHEMAS[schema], context=self.context
                )

    def log(self, topic: str, message: dict[str, Any], t: float) -> None:
        channel = self.channels[topic]
        if channel.has_sinks():  # someone subscribes: only then is it encoded
            channel.log(message, log_time=channels.log_time(t))

    def close(self) -> None:
        self.server.stop()


class Live:
    """The recorder's rows (``hobs.recorder.store``'s tables) as channel messages on
    ``sink``; the error of an estimate goes out once both it and the true state at its
    event are in, whichever comes first."""

    def __init__(self, sink: Sink, design: Design) -> None:
        self.sink = sink
        self.event_samples = design.event_samples
        self.truth: dict[int, np.ndarray] = {}
        """``x(t_j)`` of the last ``KEEP_EVENTS`` events, by ``j``."""
        self.waiting: dict[int, list[tuple[int, float, np.ndarray]]] = {}
        """Estimates ``(agent, t, x)`` by ``j`` whose true state is not in yet."""
        self.newest = -1
        self.graphs: dict[int, tuple] = {}
        """The graph versions served that are in force or to come, by version."""
        self.served: set[int] = set()
        """Every graph version served."""
        self.now = -math.inf
        """The latest simulated time of a true state served."""
        sink.advertise(channels.topics([a.id for a in design.agents]))
        if hasattr(sink, "on_subscribe"):
            sink.on_subscribe = self.subscribed

    def subscribed(self, topic: str) -> None:
        """A client subscribed to ``topic`` (on the server's thread): a graph subscriber is
        sent the versions in force."""
        if topic == channels.GRAPH:
            for row in self._in_force():
                self._send_graph(*row)

    def _in_force(self) -> list[tuple]:
        """The graph version in force at ``now`` and those announced after it, by time."""
        rows = sorted(list(self.graphs.values()), key=lambda r: (r[1], r[0]))
        passed = [r for r in rows if r[1] <= self.now]
        return passed[-1:] + [r for r in rows if r[1] > self.now]

    def row(self, table: str, row: tuple) -> None:
        """One row the recorder adds to ``table`` (other tables are not served)."""
        handler = getattr(self, f"_{table}", None)
        if handler is not None:
            handler(*row)

    def _truth(self, k: int, t: float, x: bytes) -> None:
        self.now = max(self.now, t)
        state = np.frombuffer(x, "<f8")
        self.sink.log(channels.TRUTH, channels.truth_message(k, t, state.tolist()), t)
        if k % self.event_samples:
            return
        j = k // self.event_samples
        self.truth[j] = state
        self.newest = max(self.newest, j)
        for agent, te, xi in self.waiting.pop(j, []):
            self._error(j, agent, te, xi, state)
        self._forget()

    def _estimates(self, j: int, agent: int, t: float, x: bytes, wall: float) -> None:
        xi = np.frombuffer(x, "<f8")
        message = channels.estimate_message(j, agent, t, xi.tolist(), wall)
        self.sink.log(channels.estimate(agent), message, t)
        state = self.truth.get(j)
        if state is not None:
            self._error(j, agent, t, xi, state)
        elif j > self.newest - KEEP_EVENTS:
            self.waiting.setdefault(j, []).append((agent, t, xi))
            self._forget()

    def _error(self, j: int, agent: int, t: float, xi: np.ndarray, x: np.ndarray) -> None:
        error = float(np.linalg.norm(xi - x))
        scale = float(np.linalg.norm(x))
        relative = error / scale if scale > 0 else math.inf
        self.sink.log(
            channels.error(agent), channels.error_message(j, agent, t, error, relative), t
        )

    def _forget(self) -> None:
        """Keep the true state and waiting estimates of the last ``KEEP_EVENTS`` events."""
        oldest = self.newest - KEEP_EVENTS
        for held in (self.truth, self.waiting):
            while len(held) > KEEP_EVENTS or (held and min(held) <= oldest):
                del held[min(held)]

    def _graph(self, version: int, at: float, neighbors: str, absent: str, reason: str) -> None:
        row = (version, at, neighbors, absent, reason)
        if self.graphs.get(version) == row or (
            version in self.served and version not in self.graphs
        ):
            return  # heard again (the recorder asks for the graph, and hears it published)
        self.graphs[version] = row
        self.served.add(version)
        self._send_graph(*row)
        self.graphs = {r[0]: r for r in self._in_force()}  # a new dict: read on another thread

    def _send_graph(
        self, version: int, at: float, neighbors: str, absent: str, reason: str
    ) -> None:
        message = channels.graph_message(
            version, at, json.loads(neighbors), json.loads(absent), reason
        )
        self.sink.log(channels.GRAPH, message, at)

    def _faults(self, wall: float, t: float, kind: str, detail: str) -> None:
        self.sink.log(channels.FAULTS, channels.fault_message(wall, t, kind, detail), t)

    def _membership(self, wall: float, t: float, role: str, ident: int, alive: int) -> None:
        message = channels.membership_message(wall, t, role, ident, bool(alive))
        self.sink.log(channels.MEMBERSHIP, message, t)
