"""An in-memory bus with the semantics hobs relies on from Zenoh, for unit tests.

Every process of a test gets a ``MemoryTransport`` on one ``MemoryBus`` and a ``Port`` on
it (``bus.port(...)``). Puts reach every matching subscription (the sender's own too) in
the order they were put, on the next turns of the event loop; liveliness tokens appear and
disappear for every watcher, the ones alive when it starts watching included; a query
reaches every matching queryable and ends when each has finished (or at its timeout).
``kill`` drops a transport the way a killed process vanishes: its tokens go, its
subscriptions and queryables with them, and it is not told.

Key expressions match chunk by chunk: ``*`` is one chunk, ``**`` any number of them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any

from hobs.node.netfaults import NetFaults
from hobs.node.port import Port
from hobs.protocol.control import InboxStats
from hobs.protocol.messages import ControlWire

log = logging.getLogger("hobs")


def intersects(a: str, b: str) -> bool:
    """Whether two key expressions share a key."""
    return _meet(a.split("/"), b.split("/"))


def _meet(a: list[str], b: list[str]) -> bool:
    if not a or not b:
        return (not a or a == ["**"]) and (not b or b == ["**"])
    if a[0] == "**":
        return _meet(a[1:], b) or _meet(a, b[1:])
    if b[0] == "**":
        return _meet(a, b[1:]) or _meet(a[1:], b)
    if a[0] == "*" or b[0] == "*" or a[0] == b[0]:
        return _meet(a[1:], b[1:])
    return False


@dataclass
class _Query:
    key: str
    payload: bytes | None
    replies: list[tuple[str, bytes]]
    pending: list[int]
    done: asyncio.Event
    source: str | None = None
    """The asking transport's name (its session)."""
    finished: bool = False

    def reply(self, key: str, payload: bytes) -> None:
        if not self.finished:
            self.replies.append((key, payload))

    def finish(self) -> None:
        if not self.finished:
            self.finished = True
            self.pending[0] -= 1
            if self.pending[0] <= 0:
                self.done.set()


@dataclass
class MemoryBus:
    """The shared medium of one test's processes."""

    transports: list[MemoryTransport] = field(default_factory=list)
    tokens: dict[str, MemoryTransport] = field(default_factory=dict)
    changed: asyncio.Event = field(default_factory=asyncio.Event)
    puts: list[tuple[str, str, bytes]] = field(default_factory=list)
    """Every put, as ``(sender name, key, payload)``: what tests read back."""

    def transport(self, name: str = "") -> MemoryTransport:
        t = MemoryTransport(self, name)
        self.transports.append(t)
        return t

    def port(
        self,
        wire: ControlWire,
        role: str,
        ident: int = 0,
        *,
        mode: str = "lockstep",
        faults: NetFaults | None = None,
    ) -> Port:
        """A process's port on this bus."""
        return Port(self.transport(f"{role}/{ident}"), wire, role, ident, mode=mode, faults=faults)

    def kill(self, port: Port) -> None:
        """The process of ``port`` vanishes (as on SIGKILL)."""
        transport = port.transport
        assert isinstance(transport, MemoryTransport)
        transport.close()

    def _notify(self, key: str, alive: bool) -> None:
        for t in self.transports:
            for pattern, handler in t._watchers:
                if intersects(pattern, key):
                    t._later(handler, key, alive)
        self._changed()

    def _changed(self) -> None:
        self.changed.set()
        self.changed = asyncio.Event()


class MemoryTransport:
    """One process's endpoint on a ``MemoryBus`` (a ``hobs.node.port.Transport``)."""

    def __init__(self, bus: MemoryBus, name: str) -> None:
        self.bus = bus
        self.name = name
        self.lock = threading.RLock()
        self.loop: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        self.closed = False
        self._subs: list[tuple[str, Callable[[str, bytes], None]]] = []
        self._queryables: list[tuple[str, Callable[[Any], None]]] = []
        self._watchers: list[tuple[str, Callable[[str, bool], None]]] = []
        self._tasks: set[asyncio.Task] = set()
        self.delivered = 0

    @property
    def queryables(self) -> list[str]:
        return [k for k, _ in self._queryables]

    def _later(self, handler: Callable[..., None], *args: Any) -> None:
        def run() -> None:
            if self.closed:
                return
            self.delivered += 1
            with self.lock:
                try:
                    handler(*args)
                except Exception:
                    log.exception("handler %s failed", getattr(handler, "__qualname__", handler))

        self.loop.call_soon(run)

    # -- the Transport protocol ----------------------------------------------------------
    def subscribe(
        self, key: str, handler: Callable[[str, bytes], None], inline: bool = False
    ) -> None:
        if not any(k == key and h is handler for k, h in self._subs):
            self._subs.append((key, handler))
            self.bus._changed()

    def unsubscribe(self, key: str) -> None:
        self._subs = [(k, h) for k, h in self._subs if k != key]
        self.bus._changed()

    def put(self, key: str, payload: bytes, *, block: bool = True, express: bool = False) -> None:
        if self.closed:
            return
        self.bus.puts.append((self.name, key, payload))
        for t in self.bus.transports:
            for pattern, handler in t._subs:
                if intersects(pattern, key):
                    t._later(handler, key, payload)

    def queryable(self, key: str, handler: Callable[[Any], None], direct: bool = False) -> None:
        """``direct`` changes nothing here: every handler runs on the loop."""
        self._queryables.append((key, handler))

    def defer(self, fn: Callable[[], None]) -> None:
        self._later(fn)

    async def get(
        self, key: str, payload: bytes | None = None, timeout: float = 1.0
    ) -> list[tuple[str, bytes]]:
        targets = [
            (t, h)
            for t in self.bus.transports
            if not t.closed
            for pattern, h in t._queryables
            if intersects(pattern, key)
        ]
        replies: list[tuple[str, bytes]] = []
        pending, done = [len(targets)], asyncio.Event()
        if not targets:
            return replies
        for t, handler in targets:
            t._later(handler, _Query(key, payload, replies, pending, done, self.name))
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout):
                await done.wait()
        return list(replies)

    def watch_liveliness(self, key: str, handler: Callable[[str, bool], None]) -> None:
        self._watchers.append((key, handler))
        for token in list(self.bus.tokens):
            if intersects(key, token):
                self._later(handler, token, True)

    def token(self, key: str) -> None:
        self.untoken(key)
        self.bus.tokens[key] = self
        self.bus._notify(key, True)

    def untoken(self, key: str) -> None:
        if self.bus.tokens.get(key) is self:
            del self.bus.tokens[key]
            self.bus._notify(key, False)

    async def liveliness_get(self, key: str, timeout: float = 1.0) -> list[str]:
        await asyncio.sleep(0)
        return [k for k in self.bus.tokens if intersects(key, k)]

    async def routed(self, keys: list[str], timeout: float) -> list[str]:
        deadline = self.loop.time() + timeout
        while True:
            waiting = [
                k
                for k in keys
                if not any(
                    intersects(p, k)
                    for t in self.bus.transports
                    if t is not self
                    for p, _ in t._subs
                )
            ]
            left = deadline - self.loop.time()
            if not waiting or left <= 0:
                return waiting
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(left):
                    await self.bus.changed.wait()

    def spawn(self, coro: Coroutine[Any, Any, Any]) -> asyncio.Task:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def inbox_stats(self) -> InboxStats:
        return InboxStats(self.delivered, self.delivered, 0)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for task in list(self._tasks):
            task.cancel()
        self._subs.clear()
        self._queryables.clear()
        self._watchers.clear()
        for key in [k for k, t in self.bus.tokens.items() if t is self]:
            del self.bus.tokens[key]
            self.bus._notify(key, False)
        self.bus._changed()
