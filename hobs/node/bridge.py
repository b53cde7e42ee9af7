"""One Zenoh session bridged into one asyncio loop: the only place callbacks meet the loop.

Zenoh delivers samples, liveliness changes, queries and replies on its own threads. Every
callback here only appends ``(handler, item)`` to one shared inbox; the first append after
a drain wakes the loop with a single ``call_soon_threadsafe``, and the loop then runs every
pending handler in one go. Under load a wake-up carries many messages (one per batch, not
per message), and an idle process costs nothing: there is no polling and no sleeping.

One exception, for the hot path (neighbours' z): ``subscribe(..., inline=True)`` runs the
handler on the Zenoh callback thread itself. Waking the loop for every neighbour's ``z``
costs a thread hand-over per message; measured with three processes on two cores, a
consensus iteration takes about 630 us through the loop and 200 us inline. Handlers, on the
loop or inline, always run holding ``Link.lock``, so the state they share is never touched
by two threads at once; loop code outside handlers (timers) takes ``Link.lock`` itself.
An inline handler must not block (it holds up that subscription's deliveries).

``Link`` owns the session and everything declared on it, and undeclares all of it, then
closes the session, on every exit path (``async with Link(...)``): a Zenoh process with live
callbacks does not exit otherwise.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from hobs.protocol.control import InboxStats

log = logging.getLogger(__name__)

MAX_PENDING = 1_000_000
"""Items the inbox holds before it drops (a flood must not exhaust memory); counted."""
UNFINISHED_CLOSES: list[threading.Thread] = []
"""Closes still running in the background: a process with one must leave with ``os._exit``
(the interpreter aborts at exit on a thread still inside Zenoh)."""
CLOSE_TIMEOUT = 1.0
"""Seconds ``Link.close`` waits for Zenoh to close the session. Closing blocks on a peer
that is frozen (SIGSTOP) until its lease expires, and a process that is stopping must not
wait for that: past the timeout the close goes on in a background thread and the process
may exit (``Link.closed_cleanly`` is False)."""


class Inbox:
    """Zenoh threads -> asyncio loop, one wake-up per batch."""

    def __init__(self, loop: asyncio.AbstractEventLoop, handler_lock: threading.RLock) -> None:
        self._loop = loop
        self._handler_lock = handler_lock
        self._lock = threading.Lock()
        self._items: collections.deque[tuple[Callable[[Any], None], Any]] = collections.deque()
        self._scheduled = False
        self.closed = False
        self.dropped = 0
        self.wakeups = 0
        self.delivered = 0

    def push(self, handler: Callable[[Any], None], item: Any) -> None:
        """Called on Zenoh's threads."""
        with self._lock:
            if self.closed:
                return
            if len(self._items) >= MAX_PENDING:
                self.dropped += 1
                return
            self._items.append((handler, item))
            if self._scheduled:
                return
            self._scheduled = True
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop closed under us: we are shutting down
            pass

    def _drain(self) -> None:
        with self._lock:
            items, self._items = self._items, collections.deque()
            self._scheduled = False
        self.wakeups += 1
        self.delivered += len(items)
        with self._handler_lock:
            for handler, item in items:
                if type(item) is tuple:
                    run_handler(handler, *item)
                else:
                    run_handler(handler, item)

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self._items.clear()


def run_handler(handler: Callable[..., None], *item: Any) -> None:
    try:
        handler(*item)
    except Exception:  # a handler's bug must not stop the others, the loop or Zenoh's thread
        log.exception("handler %s failed", getattr(handler, "__qualname__", handler))


class Link:
    """A peer session on loopback with its subscriptions, tokens and queryables."""

    def __init__(self, config: zenoh.Config) -> None:
        self._config = config
        self.lock = threading.RLock()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.session: zenoh.Session | None = None
        self.inbox: Inbox | None = None
        self._declared: list[Any] = []
        self._subscriptions: dict[tuple[str, Any], Any] = {}
        self._tokens: dict[str, Any] = {}
        self.queryables: list[str] = []
        """The key expressions this link answers queries on (for ``hobs keys``)."""
        self._tasks: set[asyncio.Task] = set()
        self.closed = False
        self.closed_cleanly = True
        """False when Zenoh's close did not return within ``CLOSE_TIMEOUT``."""
        self.dropped_after_close = 0
        """Puts asked for after the link closed (a timer that fired during shutdown)."""
        self._query_numbers = itertools.count()

    async def __aenter__(self) -> Link:
        loop = asyncio.get_running_loop()
        self.loop = loop
        self.inbox = Inbox(loop, self.lock)
        self.session = await loop.run_in_executor(None, zenoh.open, self._config)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def spawn(self, coro: Any) -> asyncio.Task:
        """Run ``coro`` in the background for as long as the link lives."""
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    def close(self, timeout: float = CLOSE_TIMEOUT) -> None:
        """Undeclare everything and close the session, waiting at most ``timeout`` seconds."""
        if self.closed:
            return
        self.closed = True
        for task in list(self._tasks):
            task.cancel()
        if self.inbox is not None:
            self.inbox.close()
        declared, session = list(reversed(self._declared)), self.session
        self._declared.clear()
        self._subscriptions.clear()
        self._tokens.clear()
        self.session = None

        def close_all() -> None:
            for obj in declared:
                with contextlib.suppress(Exception):
                    obj.undeclare()
            if session is not None:
                with contextlib.suppress(Exception):
                    session.close()

        closer = threading.Thread(target=close_all, name="zenoh-close", daemon=True)
        closer.start()
        closer.join(timeout)
        if closer.is_alive():
            self.closed_cleanly = False
            UNFINISHED_CLOSES.append(closer)
            log.warning(
                "the Zenoh session did not close within %.1f s (a peer is frozen?): not waiting",
                timeout,
            )

    def _callback(self, handler: Callable[[Any], None]) -> zenoh.handlers.Callback:
        inbox = self.inbox
        assert inbox is not None
        return zenoh.handlers.Callback(lambda item: inbox.push(handler, item), indirect=True)

    def _inline(self, handler: Callable[[str, bytes], None]) -> Callable[[zenoh.Sample], None]:
        """``handler(key, payload)`` on Zenoh's thread, holding the lock."""
        lock, inbox = self.lock, self.inbox
        assert inbox is not None

        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                if not inbox.closed:
                    run_handler(handler, str(sample.key_expr), sample.payload.to_bytes())

        return on_sample

    def _queued(self, handler: Callable[[str, bytes], None]) -> Callable[[zenoh.Sample], None]:
        inbox = self.inbox
        assert inbox is not None

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.push(handler, (str(sample.key_expr), sample.payload.to_bytes()))

        return on_sample

    # -- declarations --------------------------------------------------------------------
    def subscribe(
        self, key: str, handler: Callable[[str, bytes], None], inline: bool = False
    ) -> None:
        """``handler(key, payload)`` for every sample on ``key``: on the loop, or ``inline``
        on Zenoh's callback thread (see the module docstring). Idempotent per key and
        handler; several handlers on one key each get every sample."""
        if (key, handler) in self._subscriptions:
            return
        on_sample = self._inline(handler) if inline else self._queued(handler)

        sub = self.session.declare_subscriber(
            key, zenoh.handlers.Callback(on_sample, indirect=True)
        )
        self._subscriptions[(key, handler)] = sub
        self._declared.append(sub)

    def unsubscribe(self, key: str) -> None:
        """Every subscription on ``key``."""
        for entry in [e for e in self._subscriptions if e[0] == key]:
            sub = self._subscriptions.pop(entry)
            self._declared.remove(sub)
            with contextlib.suppress(Exception):
                sub.undeclare()

    def watch_liveliness(self, key: str, handler: Callable[[str, bool], None]) -> None:
        """``handler(key, alive)`` for every token on ``key``, current ones included."""

        def on_sample(sample: zenoh.Sample) -> None:
            handler(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(
            key, self._callback(on_sample), history=True
        )
        self._declared.append(sub)

    def token(self, key: str) -> None:
        """Declare the liveliness token ``key`` (again, if it was: the others then see it go
        and come back, as for a process that restarted)."""
        self.untoken(key)
        token = self.session.liveliness().declare_token(key)
        self._tokens[key] = token
        self._declared.append(token)

    def untoken(self, key: str) -> None:
        """Undeclare the liveliness token ``key``, if declared."""
        old = self._tokens.pop(key, None)
        if old is not None:
            self._declared.remove(old)
            with contextlib.suppress(Exception):
                old.undeclare()

    def queryable(
        self, key: str, handler: Callable[[ZenohQuery], None], direct: bool = False
    ) -> None:
        """``handler(query)`` on the loop holding the lock, or, ``direct``, at once on the
        queryable's own callback thread holding no lock (to admit or refuse a query before
        it costs the loop anything); it replies, then calls ``query.finish()``."""
        if direct:
            callback = zenoh.handlers.Callback(
                lambda query: run_handler(handler, ZenohQuery(query)), indirect=True
            )
        else:
            callback = self._callback(lambda query: handler(ZenohQuery(query)))
        self._declared.append(self.session.declare_queryable(key, callback))
        self.queryables.append(key)

    def defer(self, fn: Callable[[], None]) -> None:
        """``fn()`` on the loop holding the lock, after what has come in before (from any
        thread; nothing once the link has closed)."""
        inbox = self.inbox
        if inbox is not None:
            inbox.push(fn, ())

    def inbox_stats(self) -> InboxStats:
        inbox = self.inbox
        return InboxStats(inbox.wakeups, inbox.delivered, inbox.dropped)

    # -- traffic -------------------------------------------------------------------------
    def put(self, key: str, payload: bytes, *, block: bool = True, express: bool = False) -> None:
        """Publish reliably; ``block`` waits out congestion instead of dropping. After the
        link has closed (a timer firing during shutdown) nothing is sent; it is counted."""
        if self.session is None:
            self.dropped_after_close += 1
            return
        self.session.put(
            key,
            payload,
            congestion_control=zenoh.CongestionControl.BLOCK
            if block
            else zenoh.CongestionControl.DROP,
            express=express,
        )

    async def routed(self, keys: list[str], timeout: float) -> list[str]:
        """Wait until a subscriber somewhere matches each of ``keys`` (at most ``timeout``
        seconds); returns the keys still without one. A peer's liveliness token can reach us
        before its subscriptions do, and what is published before they do is lost."""
        pending: dict[str, Any] = {}
        changed = asyncio.Event()
        try:
            for key in keys:
                pub = self.session.declare_publisher(key)
                listener = pub.declare_matching_listener(self._callback(lambda _: changed.set()))
                pending[key] = (pub, listener)
            deadline = self.loop.time() + timeout
            while waiting := [k for k, (p, _) in pending.items() if not p.matching_status.matching]:
                changed.clear()
                left = deadline - self.loop.time()
                if left <= 0:
                    return waiting
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(left):
                        await changed.wait()
            return []
        finally:
            for pub, listener in pending.values():
                with contextlib.suppress(Exception):
                    listener.undeclare()
                    pub.undeclare()

    async def get(
        self, key: str, payload: bytes | None = None, timeout: float = 1.0
    ) -> list[tuple[str, bytes]]:
        """Query ``key``; the replies ``(key, payload)`` that came within ``timeout`` seconds.
        The query names this session (its source), by which the queryables limit its rate."""
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        replies: list[tuple[str, bytes]] = []

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                replies.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))

        def on_end(_: object = None) -> None:
            if not done.done():
                done.set_result(None)

        inbox = self.inbox
        callback = zenoh.handlers.Callback(
            lambda r: inbox.push(on_reply, r), drop=lambda: inbox.push(on_end, None), indirect=True
        )
        self.session.get(
            key,
            callback,
            payload=payload,
            timeout=timeout,
            consolidation=zenoh.ConsolidationMode.NONE,
            source_info=zenoh.SourceInfo(self.session.id, next(self._query_numbers)),
        )
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout + 0.5):
                await done
        return replies

    async def liveliness_get(self, key: str, timeout: float = 1.0) -> list[str]:
        """The keys of the tokens alive on ``key`` now."""
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        keys: list[str] = []
        inbox = self.inbox

        def on_end(_: object = None) -> None:
            if not done.done():
                done.set_result(None)

        callback = zenoh.handlers.Callback(
            lambda r: inbox.push(lambda rr: keys.append(str(rr.ok.key_expr)) if rr.ok else None, r),
            drop=lambda: inbox.push(on_end, None),
            indirect=True,
        )
        self.session.liveliness().get(key, callback, timeout=timeout)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout + 0.5):
                await done
        return keys


class ZenohQuery:
    """A Zenoh query as a ``Port`` sees it: ``source`` is the Zenoh id of the session that
    asked, as it says itself (None when it did not: hobs sessions always do)."""

    __slots__ = ("_query", "key", "payload", "source")

    def __init__(self, query: zenoh.Query) -> None:
        self._query = query
        self.key = str(query.key_expr)
        self.payload = query.payload.to_bytes() if query.payload is not None else None
        info = query.source_info
        self.source = None if info is None else str(info.source_id.zid)

    def reply(self, key: str, payload: bytes) -> None:
        self._query.reply(key, payload)

    def finish(self) -> None:
        """The query is answered: Zenoh ends it for the asker now, not when it is collected."""
        with contextlib.suppress(Exception):
            self._query.drop()
