"""The seam every swarm process sees: typed messages in and out, queries, liveliness.

A process is ``async def run(port, ...)``. The ``Port`` encodes what it publishes and
decodes and checks what it receives (``hobs.protocol.messages.Wire``): a handler only
ever sees a well-formed message of the kind it asked for, and everything else is counted
in ``Port.rejected`` under its reason. Control messages must be newer than the last one
from their sender (``stale`` otherwise).

Below the port is a ``Transport`` that moves bytes: ``hobs.node.bridge.Link`` over Zenoh,
or ``hobs.node.memory.MemoryTransport`` for unit tests. Handlers run holding
``Port.lock`` (on the event loop, or inline on the transport's thread for the hot path: the
neighbours' z), so state they share is never touched by two threads at once; what only the
loop may do (timers, tasks, asyncio events) an inline handler asks for with ``on_loop``.

Queries are admitted on the transport's thread, before they cost the process anything:
each asking Zenoh session has a rate (``QueryLimiter``), and what it asks beyond it is
refused unanswered and counted. A status query never runs the status provider itself: the
queries that come while a status is due share the next one built, at most one every
``STATUS_EVERY`` seconds however many ask, so a reader cannot starve the hot path.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import math
import os
import socket
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, Protocol, TypeVar

from hobs.node.netfaults import NetFaults
from hobs.protocol.codec import Rejected
from hobs.protocol.control import InboxStats, ProcessStatus, QueryStats
from hobs.protocol.keys import Keys, member
from hobs.protocol.messages import ControlWire, Numbering, Sequences

log = logging.getLogger("hobs")

DRAIN_TIMEOUT = 0.3
"""Seconds a process leaving gives the recorder to confirm what it sent last (``drain``)."""
QUERY_BYTES = 4096
"""The most bytes a query's payload may have (a command or a launcher request is about
150): a larger one is refused before it is decoded."""
RECOUNT_AFTER = (2.0, 2.0, 4.0, 8.0, 15.0)
"""Seconds between the looks ``watch`` takes at the tokens alive (a liveliness query), the
last repeated for as long as the process lives: Zenoh can fail to announce a token to a
process that is starting among many (a plant of a 30-agent mesh started under load waited
for agent 1 for ten minutes while everyone else saw it)."""

TWIN_POLL = 0.05
"""Seconds between two looks at the tokens alive while a starting process checks that none
has its own name."""
LEARN_SWARM = 3.0
"""Seconds a starting process gives its new session at most to learn the swarm's tokens."""
STATUS_EVERY = 0.05
"""Seconds between two statuses built to answer queries. An agent's status takes about
0.4 ms to build, holding the lock its hot path needs, and 0.4 ms more to encode, without
it (``python bench/bench_dos.py --part status``): built at most once every 50 ms however
many ask, a flood of status queries costs the hot path at most one 0.4 ms wait in 50 ms.
Every answer is built after its query came (it says everything done before it was asked):
a query that comes within 50 ms of the last build waits for the next one."""
QUERY_RATE = 50.0
"""Queries a second one asking session may have admitted by one process, its queryables
together (``QUERY_BURST`` at once), set from what the legitimate askers were measured to
send one member (``python bench/bench_dos.py --part needs``): ``hobs swarm up`` with its
live view, settling a lockstep run around a restart and a stop, 11 in its busiest second;
``hobs swarm watch`` 4; ``hobs get`` 6 (it asks again until its links are up); ``hobs ls``
1. Fifty leaves four times that, and bounds what one reader's admitted queries cost: 50
replies a second, and no more status builds than ``STATUS_EVERY`` allows all askers
together. (A query refused still costs what Zenoh spends to deliver it, about 0.3 ms of
CPU here: beyond this rate only a limit inside Zenoh would help.)"""
QUERY_BURST = 50
"""Queries one session may have admitted at once before its rate applies."""
ASKERS = 256
"""Asking sessions whose rate is kept at most; beyond, a new one shares one rate with the
others left over (a session names itself: a peer can claim many names)."""

M = TypeVar("M")
Kinds = type | tuple[type, ...]


class TransportQuery(Protocol):
    """A query as a transport delivers it; ``source`` names the asking session (None: it
    did not say)."""

    key: str
    payload: bytes | None
    source: str | None

    def reply(self, key: str, payload: bytes) -> None: ...

    def finish(self) -> None: ...


class Transport(Protocol):
    """What moves bytes for a ``Port``: publish, subscribe, query, liveliness."""

    lock: threading.RLock
    loop: asyncio.AbstractEventLoop | None
    closed: bool

    def subscribe(
        self, key: str, handler: Callable[[str, bytes], None], inline: bool = False
    ) -> None: ...

    def unsubscribe(self, key: str) -> None: ...

    def put(
        self, key: str, payload: bytes, *, block: bool = True, express: bool = False
    ) -> None: ...

    def queryable(
        self, key: str, handler: Callable[[TransportQuery], None], direct: bool = False
    ) -> None: ...

    def defer(self, fn: Callable[[], None]) -> None: ...

    async def get(
        self, key: str, payload: bytes | None = None, timeout: float = 1.0
    ) -> list[tuple[str, bytes]]: ...

    def watch_liveliness(self, key: str, handler: Callable[[str, bool], None]) -> None: ...

    def token(self, key: str) -> None: ...

    def untoken(self, key: str) -> None: ...

    async def liveliness_get(self, key: str, timeout: float = 1.0) -> list[str]: ...

    async def routed(self, keys: list[str], timeout: float) -> list[str]: ...

    def spawn(self, coro: Coroutine[Any, Any, Any]) -> asyncio.Task: ...

    def inbox_stats(self) -> InboxStats: ...

    @property
    def queryables(self) -> list[str]: ...


class QueryLimiter:
    """What one asking session's queries may cost this process: at most ``rate`` queries a
    second admitted, ``burst`` at once (a token bucket per session, named by the query's
    source), the rest refused. Thread-safe: queries are admitted on the transport's
    threads, the counts read on the loop. ``clock`` is ``time.monotonic`` but for tests."""

    UNNAMED = "(unnamed)"
    """The one rate shared by queries that do not name their session."""
    OTHERS = "(others)"
    """The one rate shared by sessions beyond ``ASKERS`` while every kept one is busy."""
    SHOWN = 8
    """Sessions named in the status (the ones that asked, or were refused, most)."""

    def __init__(
        self,
        rate: float = QUERY_RATE,
        burst: int = QUERY_BURST,
        sessions: int = ASKERS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rate = rate
        self.burst = burst
        self.sessions = sessions
        self.clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[str, list[float]] = {}
        """Session -> [tokens, when they were counted]."""
        self.admitted: Counter[str] = Counter()
        self.refused: Counter[str] = Counter()
        self.status_builds = 0

    def admit(self, source: str | None) -> bool:
        """Whether a query from session ``source`` is taken up (counted either way)."""
        now = self.clock()
        with self._lock:
            name = self._bucket_for(source or self.UNNAMED, now)
            bucket = self._buckets[name]
            tokens = min(float(self.burst), bucket[0] + (now - bucket[1]) * self.rate)
            ok = tokens >= 1.0
            bucket[0], bucket[1] = tokens - 1.0 if ok else tokens, now
            counts = self.admitted if ok else self.refused
            counts[name if name in counts or len(counts) < self.sessions else self.OTHERS] += 1
            return ok

    def _bucket_for(self, name: str, now: float) -> str:
        if name in self._buckets:
            return name
        if len(self._buckets) >= self.sessions:  # forget sessions whose bucket is full again
            full = self.burst / self.rate
            for old in [k for k, (_, at) in self._buckets.items() if now - at >= full]:
                del self._buckets[old]
        if len(self._buckets) >= self.sessions:
            name = self.OTHERS
        self._buckets.setdefault(name, [float(self.burst), now])
        return name

    def stats(self) -> QueryStats:
        with self._lock:
            return QueryStats(
                admitted=sum(self.admitted.values()),
                refused=sum(self.refused.values()),
                status_builds=self.status_builds,
                sessions=len(self._buckets),
                admitted_by=dict(self.admitted.most_common(self.SHOWN)),
                refused_by=dict(self.refused.most_common(self.SHOWN)),
            )


class Request:
    """A query to one of this process's queryables: its checked ``message`` (None without
    a payload), or the ``error`` that turned it away; ``reply`` answers it."""

    def __init__(
        self,
        port: Port,
        query: TransportQuery,
        message: Any = None,
        error: Rejected | None = None,
        sender: str | None = None,
    ) -> None:
        self.port = port
        self.key = query.key
        self.message = message
        self.error = error
        self.sender = sender
        self._query = query

    def reply(self, key: str, msg: Any) -> None:
        self._query.reply(key, self.port.encode(msg))

    def reply_payload(self, key: str, payload: bytes) -> None:
        self._query.reply(key, payload)


class Port:
    """One process's view of the swarm (see the module docstring)."""

    def __init__(
        self,
        transport: Transport,
        wire: ControlWire,
        role: str,
        ident: int = 0,
        *,
        mode: str = "",
        faults: NetFaults | None = None,
    ) -> None:
        self.transport = transport
        self.wire = wire
        self.keys: Keys = wire.keys
        self.role = role
        self.ident = ident
        self.name = f"{role}/{ident}"
        self.mode = mode
        self.faults = faults
        """Injected network faults on subscriptions that name their sender (None: off)."""
        self.lock = transport.lock
        self.rejected: Counter[str] = Counter()
        self._subscribed: set[tuple[str, Callable[[Any], None]]] = set()
        self._status_provider: Callable[[dict[str, Any]], ProcessStatus] | None = None
        self.queries = QueryLimiter()
        """The rate of each asking session, and what was admitted and refused."""
        self._status_lock = threading.Lock()
        self._status_waiting: list[TransportQuery] = []
        """Status queries admitted and waiting for the next status built."""
        self._status_due = False
        self._status_built = -math.inf
        """``loop.time()`` of the last status built for queries."""
        self.sequences = Sequences()
        self._numbering = Numbering()
        self.started_wall = time.time()
        self.pauses: list[float] = []
        self.last_beat: float | None = None
        """``time.monotonic()`` of the runtime's last heartbeat (None: no heartbeat)."""
        self._pause_handlers: list[Callable[[float], None]] = []
        self.stopped = asyncio.Event()
        self.exit_status = 0
        self.failure: str | None = None
        self.ready_event = asyncio.Event()
        """Set once the process said it is ready (``ready``): its token is declared."""
        self._watchers: list[_Watcher] = []

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        assert self.transport.loop is not None
        return self.transport.loop

    # -- lifetime ------------------------------------------------------------------------
    def stop(self, status: int | None = None, why: str | None = None) -> None:
        """End this process (from any thread), with exit ``status`` if given."""
        if status is not None and not self.stopped.is_set():
            self.exit_status = status
        if why:
            log.warning("%s", why)
        self.loop.call_soon_threadsafe(self.stopped.set)

    def fail(self, why: str) -> None:
        """Stop as failed (exit status 1): what it would send next cannot be trusted."""
        if self.failure is None:
            self.failure = why
            self.exit_status = 1
            log.error("%s: stopping", why)
        self.loop.call_soon_threadsafe(self.stopped.set)

    def ready(self) -> None:
        """The process is ready: declare its liveliness token (the others now count it)."""
        self.transport.token(self.keys.alive(self.role, self.ident))
        self.ready_event.set()

    def withdraw(self) -> None:
        """Undeclare the token: the others see this process leave (it may come back)."""
        self.transport.untoken(self.keys.alive(self.role, self.ident))

    def spawn(self, coro: Coroutine[Any, Any, Any]) -> asyncio.Task | None:
        """Run ``coro`` for as long as the port lives (cancelled when it closes); from an
        inline handler (off the loop) it is handed to the loop, and None is returned."""
        self.on_loop(self.transport.spawn, coro)
        return None

    def on_loop(self, fn: Callable[..., Any], *args: Any) -> None:
        """``fn(*args)`` on the loop: now, if this is the loop's thread, else as soon as the
        loop runs (from an inline handler, on the transport's thread)."""
        loop = self.loop
        try:
            here = asyncio.get_running_loop()
        except RuntimeError:
            here = None
        if here is loop:
            fn(*args)
        else:
            try:
                loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:  # the loop has closed: the process is ending
                pass

    def on_pause(self, handler: Callable[[float], None]) -> None:
        """``handler(seconds)`` after this process did not run for a while."""
        self._pause_handlers.append(handler)

    def paused(self, seconds: float) -> None:
        """The runtime noticed a pause of ``seconds`` (or a test pretends one)."""
        self.pauses.append(seconds)
        for handler in self._pause_handlers:
            handler(seconds)

    # -- messages ------------------------------------------------------------------------
    def encode(self, msg: Any, t: float = 0.0) -> bytes:
        return self.wire.encode(msg, self.name, self._numbering.next, t)

    def publish(
        self, key: str, msg: Any, *, block: bool = True, express: bool = False, t: float = 0.0
    ) -> bytes:
        """Encode ``msg`` and put it on ``key``; returns the payload."""
        payload = self.encode(msg, t)
        self.transport.put(key, payload, block=block, express=express)
        return payload

    def publish_payload(
        self, key: str, payload: bytes, *, block: bool = True, express: bool = False
    ) -> None:
        """Put an already encoded message (one kept to answer queries)."""
        self.transport.put(key, payload, block=block, express=express)

    def decode(self, kinds: Kinds, key: str, payload: bytes) -> Any:
        """The message on ``key``, checked (stale control messages too); raises ``Rejected``."""
        envelope = self.wire.decode(kinds, key, payload)
        if envelope.seq is not None:
            self.sequences.take(envelope)
        return envelope.message

    def reject(self, key: str, error: Rejected) -> None:
        """Count a rejected message by reason; log each reason the first time only."""
        self.rejected[error.reason] += 1
        if self.rejected[error.reason] == 1:
            log.warning(
                "rejected a message on %s: %s (further %s rejects are counted, not logged)",
                key,
                error,
                error.reason,
            )

    def subscribe(
        self,
        key: str,
        kinds: Kinds,
        handler: Callable[[Any], None],
        *,
        inline: bool = False,
        sender: int | None = None,
    ) -> None:
        """``handler(message)`` for every well-formed ``kinds`` message on ``key``: on the
        loop, or ``inline`` on the transport's thread (z: no hand-over). ``sender``
        names the link for injected network faults (an agent label, 0 for the plant).
        Subscribing the same handler to the same key again changes nothing."""
        if (key, handler) in self._subscribed:
            return
        self._subscribed.add((key, handler))
        read = self.wire.reader(kinds) or (lambda k, payload: self.decode(kinds, k, payload))

        def deliver(k: str, payload: bytes) -> None:
            try:
                msg = read(k, payload)
            except Rejected as exc:
                self.reject(k, exc)
                return
            handler(msg)

        self.transport.subscribe(key, self._through_faults(deliver, sender), inline)

    def subscribe_payload(self, key: str, handler: Callable[[str, bytes], None]) -> None:
        """``handler(key, payload)`` unchecked (for tools that show any message)."""
        self.transport.subscribe(key, handler)

    def unsubscribe(self, key: str) -> None:
        """Every subscription on ``key``."""
        self._subscribed = {(k, h) for k, h in self._subscribed if k != key}
        self.transport.unsubscribe(key)

    def _through_faults(
        self, deliver: Callable[[str, bytes], None], sender: int | None
    ) -> Callable[[str, bytes], None]:
        faults = self.faults
        if faults is None or sender is None:
            return deliver
        lock = self.lock

        def later(k: str, payload: bytes) -> None:
            with lock:
                if not self.transport.closed:
                    deliver(k, payload)

        def arrive(k: str, payload: bytes) -> None:
            if not faults.active:
                deliver(k, payload)
                return
            for delay in faults.decide(sender):
                if delay <= 0:
                    deliver(k, payload)
                else:
                    loop = self.loop
                    loop.call_soon_threadsafe(loop.call_later, delay, later, k, payload)

        return arrive

    # -- queries -------------------------------------------------------------------------
    def queryable(
        self,
        key: str,
        handler: Callable[[Request], Awaitable[None] | None],
        kinds: Kinds | None = None,
    ) -> None:
        """Answer queries on ``key``: ``handler(request)`` replies at once or, as a
        coroutine, when it is done. A payload is decoded as one of ``kinds``; a query whose
        payload is not one is counted and handed over with its ``error`` (to answer why)."""

        def on_query(query: TransportQuery) -> None:
            message, error = None, None
            if query.payload is not None and len(query.payload) > QUERY_BYTES:
                error = Rejected("malformed", f"a query of {len(query.payload)} bytes")
                self.reject(query.key, error)
            elif query.payload is not None and kinds is not None:
                try:
                    message = self.decode(kinds, query.key, query.payload)
                except Rejected as exc:
                    self.reject(query.key, exc)
                    error = exc
            elif query.payload is not None:
                error = Rejected("malformed", "this queryable takes no payload")
                self.reject(query.key, error)
            result = handler(Request(self, query, message, error))
            if inspect.isawaitable(result):

                async def finish() -> None:
                    try:
                        await result
                    finally:
                        query.finish()

                self.spawn(finish())
            else:
                query.finish()

        def on_arrival(query: TransportQuery) -> None:  # the transport's thread, no lock
            if self.queries.admit(query.source):
                self.transport.defer(lambda: on_query(query))
            else:
                query.finish()

        self.transport.queryable(key, on_arrival, direct=True)

    async def query(
        self, key: str, kinds: Kinds, request: Any = None, timeout: float = 1.0
    ) -> list[Any]:
        """The well-formed ``kinds`` replies to a query on ``key`` within ``timeout`` s."""
        payload = None if request is None else self.encode(request)
        out = []
        for k, body in await self.transport.get(key, payload, timeout):
            try:
                out.append(self.decode(kinds, k, body))
            except Rejected as exc:
                self.reject(k, exc)
        return out

    async def query_payloads(
        self, key: str, payload: bytes | None = None, timeout: float = 1.0
    ) -> list[tuple[str, bytes]]:
        """The raw replies ``(key, payload)`` to a query (for tools)."""
        return await self.transport.get(key, payload, timeout)

    async def statuses(
        self, key: str | None = None, timeout: float = 1.0
    ) -> dict[str, ProcessStatus]:
        """Every process's status (or those matching ``key``), by ``role/id``."""
        out: dict[str, ProcessStatus] = {}
        for k, body in await self.transport.get(key or self.keys.all_status, None, timeout):
            try:
                status = self.wire.read_status(k, body)
            except Rejected as exc:
                self.reject(k, exc)
                continue
            out[f"{status.role}/{status.id}"] = status
        return out

    async def drain(self, timeout: float = DRAIN_TIMEOUT) -> bool:
        """Before leaving: wait until what this process published has reached the recorder.
        A query to the recorder's status travels behind every put made before it on the
        same links, so its reply says they all arrived; a session closed right after its
        last put can lose what is still in Zenoh's send queue (the plant's last 0.3 s of
        truth, once in CI). True when the recorder answered or there is none (the query
        ends at once then); False when it did not answer within ``timeout`` seconds."""
        started = time.monotonic()
        replies = await self.transport.get(self.keys.status("recorder", 0), None, timeout)
        return bool(replies) or time.monotonic() - started < timeout * 0.9

    async def status_of(self, name: str, timeout: float = 1.0) -> ProcessStatus | None:
        role, _, ident = name.partition("/")
        found = await self.statuses(self.keys.status(role, int(ident)), timeout)
        return found.get(name)

    def serve_status(self, provider: Callable[[dict[str, Any]], ProcessStatus]) -> None:
        """Answer ``status/<role>/<id>`` with ``provider(common)``, where ``common`` holds the
        fields every process status has (``ProcessStatus``): the queries admitted while a
        status is due share the next one built (see ``STATUS_EVERY``)."""
        self._status_provider = provider
        self.transport.queryable(
            self.keys.status(self.role, self.ident), self._on_status_query, direct=True
        )

    def _on_status_query(self, query: TransportQuery) -> None:
        """On the transport's thread, holding no lock the hot path needs: admit the query,
        and have a status built for it unless one is due already."""
        if query.payload is not None:  # counted, and answered all the same
            size = len(query.payload)
            why = (
                f"a query of {size} bytes"
                if size > QUERY_BYTES
                else "this queryable takes no payload"
            )
            self.transport.defer(lambda: self.reject(query.key, Rejected("malformed", why)))
        if not self.queries.admit(query.source):
            query.finish()
            return
        with self._status_lock:
            self._status_waiting.append(query)
            if self._status_due:
                return
            self._status_due = True
        try:
            self.loop.call_soon_threadsafe(self._build_status)
        except RuntimeError:  # the loop has closed: the process is ending
            pass

    def _build_status(self) -> None:
        """On the loop: one status for every query waiting, no sooner than ``STATUS_EVERY``
        after the last (built holding the lock, encoded and sent without it)."""
        loop = self.loop
        wait = self._status_built + STATUS_EVERY - loop.time()
        if wait > 0:
            loop.call_later(wait, self._build_status)
            return
        with self._status_lock:
            waiting, self._status_waiting = self._status_waiting, []
            self._status_due = False
        payload = None
        if not self.transport.closed and self._status_provider is not None:
            try:
                with self.lock:
                    status = self._status_provider(self.common_status())
                payload = self.encode(status)  # a status holds copies: no lock needed
            except Exception:
                log.exception("could not build the status")
        self._status_built = loop.time()
        self.queries.status_builds += 1
        key = self.keys.status(self.role, self.ident)
        for query in waiting:
            if payload is not None:
                with contextlib.suppress(Exception):  # the asker may have gone
                    query.reply(key, payload)
            query.finish()

    def status(self) -> ProcessStatus | None:
        """This process's status now (None before it serves one)."""
        if self._status_provider is None:
            return None
        with self.lock:
            return self._status_provider(self.common_status())

    def common_status(self) -> dict[str, Any]:
        now = time.time()
        return {
            "role": self.role,
            "id": self.ident,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": self.started_wall,
            "uptime_s": now - self.started_wall,
            "mode": self.mode,
            "rejected": dict(self.rejected),
            "queryables": list(self.transport.queryables),
            "pauses": len(self.pauses),
            "paused_s": float(sum(self.pauses)),
            "inbox": self.transport.inbox_stats(),
            "queries": self.queries.stats(),
            "cpu_s": cpu_seconds(),
            **memory_kb(),
        }

    # -- membership ----------------------------------------------------------------------
    def watch(self, handler: Callable[[str, int, bool], None], role: str = "*") -> None:
        """``handler(role, id, alive)`` for every member's token (``role``: one role
        only), the ones alive now included. A token Zenoh never announced here is found
        by asking (``RECOUNT_AFTER``), logged, and passed on as alive."""
        watcher = _Watcher(self.keys, role, handler)
        self.transport.watch_liveliness(f"{self.keys.prefix}/alive/{role}/*", watcher.announced)
        self._watchers.append(watcher)
        if len(self._watchers) == 1:
            self.spawn(self._recount())

    async def _recount(self) -> None:
        """Ask which tokens are alive, now and then, and pass on each that a watcher was
        never told of. Only those: a token announced and then gone may still be answered
        for a while, and a member is not brought back from the dead."""
        pauses, began = iter(RECOUNT_AFTER), time.monotonic()
        while True:
            await asyncio.sleep(next(pauses, RECOUNT_AFTER[-1]))
            try:
                alive = await self.transport.liveliness_get(self.keys.all_alive, timeout=1.0)
            except Exception as exc:  # the session is closing, or Zenoh refused: look again
                log.debug("could not ask which tokens are alive: %s", exc)
                continue
            for key in alive:
                with self.lock:
                    missed = [w for w in self._watchers if w.missed(key)]
                    if missed:
                        log.warning(
                            "the liveliness token of %s had not been announced to this "
                            "process %.0f s after it began to watch: found by asking",
                            key.removeprefix(f"{self.keys.prefix}/alive/"),
                            time.monotonic() - began,
                        )
                    for w in missed:
                        w.recover(key)

    async def twin(self, within: float) -> str | None:
        """Another process of this role and id whose token is alive, waited for to go for
        up to ``within`` seconds (a frozen one goes at the lease, a killed one at once):
        None when there is none, else who it is (``pid 12 on host vm``, from its status).

        A session just opened knows no tokens yet (they come as its links form): the tokens
        alive are asked for until two answers in a row agree and name someone (the
        launcher's is there before any member starts), at most ``LEARN_SWARM`` seconds."""
        mine = self.keys.alive(self.role, self.ident)
        began, last = time.monotonic(), None
        while time.monotonic() - began < LEARN_SWARM:
            alive = sorted(await self.transport.liveliness_get(self.keys.all_alive, timeout=1.0))
            if alive and alive == last:
                break
            last = alive
            await asyncio.sleep(TWIN_POLL)
        deadline = time.monotonic() + within
        while mine in (last or ()) or await self.transport.liveliness_get(mine, timeout=1.0):
            last = None
            if time.monotonic() >= deadline:
                status = await self.status_of(self.name, timeout=1.0)
                if status is None:
                    return "its status does not answer"
                return f"pid {status.pid} on host {status.host}"
            await asyncio.sleep(TWIN_POLL)
        return None

    async def alive_now(self, timeout: float = 1.0) -> set[str]:
        """``role/id`` of every member whose token is alive now."""
        out = set()
        for key in await self.transport.liveliness_get(self.keys.all_alive, timeout):
            who = member(self.keys.parse(key) or ())
            if who is not None:
                out.add(f"{who[0]}/{who[1]}")
        return out

    async def routed(self, keys: list[str], timeout: float) -> list[str]:
        """Wait until each of ``keys`` has a subscriber; returns those still without one."""
        return await self.transport.routed(keys, timeout)


class _Watcher:
    """One ``Port.watch``: its handler, and the tokens it was told of."""

    def __init__(self, keys: Keys, role: str, handler: Callable[[str, int, bool], None]) -> None:
        self.keys = keys
        self.role = role
        self.handler = handler
        self.heard: dict[str, bool] = {}
        """Each token announced, and whether it was alive at its last announcement."""
        self.recovered: set[str] = set()
        """Tokens found by asking: their announcement, should it come late, is not passed
        on a second time."""

    def announced(self, key: str, alive: bool) -> None:
        who = member(self.keys.parse(key) or ())
        if who is None:
            return
        if key in self.recovered:
            self.recovered.discard(key)
            if alive and self.heard.get(key):
                return
        self.heard[key] = alive
        self.handler(who[0], who[1], alive)

    def missed(self, key: str) -> bool:
        who = member(self.keys.parse(key) or ())
        return who is not None and self.role in ("*", who[0]) and key not in self.heard

    def recover(self, key: str) -> None:
        self.announced(key, True)
        self.recovered.add(key)


def cpu_seconds() -> float:
    """User and system CPU of this process, all threads (Zenoh's included)."""
    t = os.times()
    return t.user + t.system


def memory_kb() -> dict[str, int]:
    """``rss_kb`` and ``peak_rss_kb`` from ``/proc/self/status`` (0 where unknown)."""
    out = {"rss_kb": 0, "peak_rss_kb": 0}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    out["rss_kb"] = int(line.split()[1])
                elif line.startswith("VmHWM:"):
                    out["peak_rss_kb"] = int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return out
