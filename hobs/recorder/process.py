"""``hobs record CONFIG --out RUN``: writes the truth, estimates, graph and membership to SQLite.

Incoming rows are queued and written in one transaction at most ``FLUSH_EVERY`` seconds
after the first of a batch arrives (or once ``FLUSH_ROWS`` are queued), so a recorder
killed at any moment leaves everything up to its last batch in ``RUN/recording.db``.

A batch the disk refuses (full, I/O error) stays in memory and is retried with a backoff
(``RETRY_FIRST`` doubling up to ``RETRY_MAX`` seconds); the status says so. When writes
have failed for ``GIVE_UP_AFTER`` seconds, or more than ``MAX_UNWRITTEN`` rows wait, the
recorder ends with ``CannotWrite`` (exit status ``EXIT_CANNOT_WRITE``), and so does a stop
whose last write fails, or a start on a disk where the database cannot be created.

Given a live sink (``hobs record --foxglove``), every row it records also goes out live
(``hobs.recorder.live``), whether or not the disk takes it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hobs.core.design import Design
from hobs.errors import HobsError
from hobs.node.port import Port
from hobs.node.runtime import EXIT_REJOIN, HEARTBEAT
from hobs.node.session import LEASE_MS
from hobs.protocol.control import FaultRecord, MembershipSeen, RecorderStatus
from hobs.protocol.messages import Clock, Estimate, GraphUpdate, Truth
from hobs.recorder.live import Live, Sink
from hobs.recorder.store import FILENAME, Store, describe, vector

log = logging.getLogger("hobs")

SURELY_DROPPED = 0.9
"""A pause of this fraction of the lease or more: the others have dropped the recorder."""
RESUME_WINDOW = 0.5
"""Wall seconds before a noticed pause whose membership rows are dropped (they came in on
the thaw, before the pause was noticed)."""
CUT_OFF_AFTER = 3.0
"""Wall seconds after a pause in which membership changes are the recorder's own links."""
SAME_PAUSE = 0.2
"""Seconds within which two notices of a pause that began at the same time are one."""
FLUSH_EVERY = 0.1
FLUSH_ROWS = 2000
RETRY_FIRST = 0.25
RETRY_MAX = 1.0
GIVE_UP_AFTER = 5.0
"""Seconds of failing writes after which the recorder ends (a full disk rarely frees itself)."""
MAX_UNWRITTEN = 100_000
"""Rows held in memory while writes fail; see ``hobs.recorder.store.MAX_ROWS``."""


class CannotWrite(HobsError):
    """The recording cannot be written; ``hobs record`` ends with ``EXIT_CANNOT_WRITE``."""


@dataclass(frozen=True)
class RecorderSettings:
    """What ``hobs record`` is told besides the design: where the run directory is, the
    config's text (kept in the recording) and the realtime speed; ``supervised``: started by
    a launcher, which starts it again when it exits with ``EXIT_REJOIN``; ``before``: the
    final status of the recorder this one takes over from in the same run, whose counts
    its status goes on from (the run's account is one, however often it was restarted)."""

    out: Path
    config_text: str
    speed: float = 1.0
    supervised: bool = False
    before: RecorderStatus | None = None


class Recorder:
    """The recorder of one swarm on ``port``, writing to ``settings.out / FILENAME`` and, with
    a ``live`` sink, serving every row it adds there too.

    Raises ``CannotWrite`` if the database cannot be created or opened.
    """

    def __init__(
        self, port: Port, design: Design, settings: RecorderSettings, live: Sink | None = None
    ) -> None:
        self.port = port
        self.design = design
        self.settings = settings
        out = Path(settings.out)
        path = out / FILENAME
        existed = path.exists()
        try:
            out.mkdir(parents=True, exist_ok=True)
            self.store = Store(path, MAX_UNWRITTEN)
            seen = self.store.recorded_estimates()
            self.graph_seen = self.store.recorded_graph()
            self.faults_seen = self.store.recorded_faults()
            latest = self.store.latest_wall() if existed else None
            self.away = None if latest is None else (latest, time.time())
            """Between the recording's last row and this process's start (wall): what a
            recorder started again was not there to see."""
            until = self.store.recorded_until()
        except (sqlite3.Error, OSError) as exc:
            verb = "open" if existed else "create"
            raise CannotWrite(f"cannot {verb} {path}: {describe(exc)}") from None
        self.now = until
        """Simulated time as far as this recorder knows: a restarted one starts from what the
        recording holds (the members it sees before the first clock, it sees then, not at
        t = 0: a departure recorded before would otherwise seem to last to the end)."""
        self.clock: Clock | None = None
        self.timer: asyncio.TimerHandle | None = None
        self.failing_since: float | None = None
        self.failed_attempts = 0
        self.degraded_before = 0.0
        """Wall seconds writes failed in the spells of failing writes that ended."""
        self.backoff = RETRY_FIRST
        self.gave_up: str | None = None
        self.given_up = asyncio.Event()
        self.estimates_seen: dict[int, set[int]] = seen
        """The events of each agent's estimates recorded so far (by this recorder, or by
        the one it replaces, in the same file)."""
        self.last_estimate: dict[int, int] = {a: max(js) for a, js in self.estimates_seen.items()}
        self.live = Live(live, design) if live is not None else None
        for key, value in {
            "config": settings.config_text,
            "swarm": port.keys.swarm,
            "mode": port.mode,
            "speed": repr(settings.speed),
            "name": design.name,
            "duration": repr(design.duration),
            "started": repr(time.time()),
        }.items():
            self.store.add("meta", (key, value))
        self.blind_until = 0.0
        """Monotonic time until which membership changes are this recorder's own links
        going and coming back after it was paused, not the members'."""
        self.pause_from: float | None = None
        """Monotonic time the last pause noticed began (its heartbeat's last tick before)."""

    def _thawed(self) -> bool:
        """Whether this process is only now running again after a pause past most of the
        lease, before its heartbeat has said so: the tokens it sees go on the thaw can come
        first, and its flush timer can write them before the heartbeat ticks. Then the
        pause is taken as noticed now (``on_resumed``)."""
        beat = self.port.last_beat
        if beat is None:
            return False
        paused = time.monotonic() - beat - HEARTBEAT
        if paused < SURELY_DROPPED * LEASE_MS / 1000:
            return False
        self.on_resumed(paused)
        return True

    def on_resumed(self, paused: float) -> None:
        """The recorder did not run for ``paused`` seconds. Past most of the lease the
        others dropped it: what was sent meanwhile is not in the recording, and the tokens it
        now sees go and come back are its own links (not the members') going and coming
        back. Say so in the recording instead. (A shorter pause loses nothing: it was
        buffered.) A pause ``_thawed`` noticed first, that the heartbeat reports after, is
        the same one: recorded once."""
        if paused < SURELY_DROPPED * LEASE_MS / 1000:
            return
        began = time.monotonic() - paused - HEARTBEAT
        if self.pause_from is not None and abs(began - self.pause_from) < SAME_PAUSE:
            return
        self.pause_from = began
        with self.port.lock:
            now = time.time()
            rows = self.store.pending.get("membership", [])
            keep = [r for r in rows if r[0] < now - RESUME_WINDOW]
            self.store.pending["membership"] = keep
            self.store.queued -= len(rows) - len(keep)
            self.blind_until = time.monotonic() + CUT_OFF_AFTER
            t = self.sim_time()
            if self.port.mode == "realtime":
                t -= paused * self.settings.speed
            detail = (
                f"the recorder did not run for {paused:.3g} s: what was sent meanwhile is missing"
            )
            self._add("faults", (now - paused, t, "paused", detail))
            self._queued()
            if self.settings.supervised:
                # Zenoh does not always give back the links the others dropped (in CI the
                # thawed recorder heard nothing for 6 s): a new process connects to every
                # member, as a cut-off agent's does; it appends to this recording
                self.flush()
                self.port.stop(
                    EXIT_REJOIN,
                    "cut off from the swarm (the others counted the recorder dead): exiting, "
                    "for the launcher to start it again",
                )

    def status(self, common: dict[str, Any]) -> RecorderStatus:
        """``status/recorder/0``: what was written, what waits, and whether writes fail;
        the counts of the recorders before this one in the run included (``before``)."""
        store = self.store
        before = self.settings.before
        return RecorderStatus(
            **common,
            t=self.now,
            written=store.written + (before.written if before else 0),
            pending=len(store),
            path=str(store.path),
            estimates={str(a): j for a, j in self.last_estimate.items()},
            degraded=store.degraded,
            write_errors=store.write_errors + (before.write_errors if before else 0),
            last_write_error=store.last_error or (before.last_write_error if before else None),
            unwritten=len(store) if store.degraded else 0,
            lost=store.lost + (before.lost if before else 0),
            after_close=store.after_close + (before.after_close if before else 0),
            degraded_s=self.degraded_s() + (before.degraded_s if before else 0.0),
            closed=store.closed,
        )

    def degraded_s(self) -> float:
        """Wall seconds writes have failed, in all (up to now while they still fail; up to
        the close once closed)."""
        if self.failing_since is None:
            return self.degraded_before
        return self.degraded_before + time.monotonic() - self.failing_since

    # -- writing -------------------------------------------------------------------------
    def _add(self, table: str, row: tuple) -> None:
        if self.live is not None:
            self._serve(table, row)
        if not self.store.add(table, row) and not self.store.closed:
            self._give_up()

    def _serve(self, table: str, row: tuple) -> None:
        """The row to the live view; if that fails, the recording goes on without it."""
        assert self.live is not None
        try:
            self.live.row(table, row)
        except Exception:
            log.exception("the live view failed and is stopped; the recording goes on")
            self.live = None

    def _queued(self) -> None:
        if self.store.closed or self.gave_up is not None or self.failing_since is not None:
            return  # while writes fail, the retry timer writes
        if len(self.store) >= FLUSH_ROWS:
            self.flush()
        elif self.timer is None:
            self.timer = asyncio.get_running_loop().call_later(FLUSH_EVERY, self._timed_flush)

    def _timed_flush(self) -> None:
        with self.port.lock:
            self.flush()

    def flush(self) -> None:
        """Write what is queued; if the disk refuses, keep it and retry after a backoff."""
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        if self.store.closed or self.gave_up is not None:
            return
        try:
            count = self.store.flush()
        except (sqlite3.Error, OSError):
            self._failed()
            return
        if self.failing_since is not None:
            log.info(
                "writing %s again after %d failed attempts in %.1f s (%s): %d rows written",
                self.store.path,
                self.failed_attempts,
                time.monotonic() - self.failing_since,
                self.store.last_error,
                count,
            )
            self._end_spell()

    def _end_spell(self) -> None:
        """A write went through, or the recording is closed: a spell of failing writes
        ends, and its seconds are added up."""
        if self.failing_since is not None:
            self.degraded_before += time.monotonic() - self.failing_since
        self.failing_since = None
        self.failed_attempts = 0
        self.backoff = RETRY_FIRST

    def _failed(self) -> None:
        now = time.monotonic()
        self.failed_attempts += 1
        if self.failing_since is None:
            self.failing_since = now
            log.warning(
                "cannot write %s: %s; holding %d rows in memory and retrying",
                self.store.path,
                self.store.last_error,
                len(self.store),
            )
        elif now - self.failing_since >= GIVE_UP_AFTER:
            self._give_up()
            return
        self.timer = asyncio.get_running_loop().call_later(self.backoff, self._timed_flush)
        self.backoff = min(2 * self.backoff, RETRY_MAX)

    def _give_up(self) -> None:
        """Writes failed for too long, or too many rows wait: end the recorder."""
        if self.gave_up is None:
            self.gave_up = self.store.last_error or f"more than {self.store.max_rows} rows waiting"
            self.given_up.set()

    def close(self) -> None:
        """The last write, then close; ``CannotWrite`` if any row was not written. The
        seconds writes failed stop counting here: a last write that fails is the end of the
        spell, and one that goes through ends it too."""
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        reason = self.gave_up
        try:
            self.store.close()
        except (sqlite3.Error, OSError):
            reason = self.store.last_error
        self._end_spell()
        if reason is None and not self.store.lost:
            log.info("recorded %d rows to %s", self.store.written, self.store.path)
            return
        unwritten = len(self.store) + self.store.lost
        raise CannotWrite(
            f"cannot write {self.store.path}: {reason or self.store.last_error}; "
            f"{unwritten} rows not written"
        )

    # -- what is recorded ----------------------------------------------------------------
    def on_truth(self, truth: Truth) -> None:
        self.now = max(self.now, truth.t)
        self._add("truth", (truth.k, truth.t, vector(truth.x)))
        self._queued()

    def on_estimate(self, est: Estimate) -> None:
        seen = self.estimates_seen.setdefault(est.agent, set())
        if est.j > 1 and est.j - 1 not in seen and not self.store.closed:
            self.port.spawn(self._query_estimates(est.agent, est.j - 1))
        self._record_estimate(est)

    def _record_estimate(self, est: Estimate) -> None:
        self.estimates_seen.setdefault(est.agent, set()).add(est.j)
        self.last_estimate[est.agent] = max(self.last_estimate.get(est.agent, 0), est.j)
        self._add("estimates", (est.j, est.agent, est.t, vector(est.x), time.time()))
        self._queued()

    async def _query_estimates(self, agent: int, missing: int) -> None:
        """Agent ``agent``'s estimate of event ``missing`` did not come (it was sent before
        the agent's session knew of this recorder's subscription, or it was lost): ask the
        agent for its recent ones and record those not recorded yet. One that died since
        has nothing to say: the gap stays and the report names it."""
        found = await self.port.query(self.port.keys.estimate(agent), Estimate, timeout=1.0)
        with self.port.lock:
            seen = self.estimates_seen.setdefault(agent, set())
            new = [e for e in found if e.agent == agent and e.j not in seen]
            for est in new:
                self._record_estimate(est)
        if new:
            log.info(
                "agent %d's estimate of event %d had not come: %d recovered by asking it (%s)",
                agent,
                missing,
                len(new),
                ", ".join(f"event {e.j}" for e in sorted(new, key=lambda e: e.j)),
            )

    def on_graph(self, update: GraphUpdate) -> None:
        """Each version once (announced again by a restarted controller, asked for by a
        restarted recorder); a version number that comes back with another graph is kept as
        first recorded, and the conflict is a fault row (``graph_conflict``)."""
        for v in update.versions:
            row = (v.version, v.at, json.dumps(v.neighbors), json.dumps(v.absent), v.reason)
            known = self.graph_seen.get(v.version)
            if known == row:
                continue
            if known is not None:
                detail = (
                    f"graph version {v.version} came again as {v.neighbors} from t = {v.at:g} s "
                    f"({v.reason}); kept as first recorded"
                )
                log.warning("%s", detail)
                self._add("faults", (time.time(), v.at, "graph_conflict", detail))
                continue
            self.graph_seen[v.version] = row
            self._add("graph", row)
            if v.reason != "config":
                self._add("faults", (time.time(), v.at, "graph", v.reason))
        self._queued()

    def on_clock(self, clock: Clock) -> None:
        self.clock = clock
        self.now = max(self.now, clock.t)

    def sim_time(self) -> float:
        """Now in simulated seconds: by the wall clock in realtime (the plant may be down)."""
        c = self.clock
        if c is not None and c.mode == "realtime" and c.wall0:
            return max(self.now, (time.time() - c.wall0) * c.speed)
        return self.now

    def on_fault(self, fault: FaultRecord) -> None:
        """A fault the launcher injected: when it acted (``wall``, same host) and, in
        simulated time, when it was heard."""
        if (fault.wall, fault.action, fault.detail) in self.faults_seen:
            return
        self.faults_seen.add((fault.wall, fault.action, fault.detail))
        t = self.sim_time() if fault.t is None else fault.t
        self._add("faults", (fault.wall, t, fault.action, fault.detail))
        self._queued()

    async def _query_faults(self) -> None:
        """What happened before this recorder could hear it (it was killed, or started
        late), from the launcher (none on a hand-started swarm): every fault it lacks, and
        for a recorder started again the tokens that came and went between the recording's
        last row and its own start."""
        kinds = (FaultRecord, MembershipSeen)
        for answer in await self.port.query(self.port.keys.fault, kinds, timeout=1.0):
            with self.port.lock:
                if isinstance(answer, FaultRecord):
                    self.on_fault(answer)
                elif self.away is not None and self.away[0] < answer.wall < self.away[1]:
                    row = (answer.wall, answer.t, answer.role, answer.ident, int(answer.alive))
                    self._add("membership", row)
        with self.port.lock:
            self._queued()

    def on_alive(self, role: str, ident: int, alive: bool) -> None:
        if role in ("cli", "launcher"):
            return
        if time.monotonic() < self.blind_until or self._thawed():
            return
        self._add("membership", (time.time(), self.sim_time(), role, ident, int(alive)))
        self._queued()
        if role == "topology" and alive and not self.store.closed:
            self.port.spawn(self._query_graph())  # what it published before we could hear it

    async def _query_graph(self) -> None:
        for update in await self.port.query(self.port.keys.graph, GraphUpdate, timeout=1.0):
            with self.port.lock:
                self.on_graph(update)

    # -- lifetime ------------------------------------------------------------------------
    async def run(self) -> None:
        """Subscribe, take the graph published so far, say it is ready, and record until
        stopped or until writes fail for good (``CannotWrite``)."""
        port, keys = self.port, self.port.keys
        port.subscribe(keys.truth, Truth, self.on_truth)
        port.subscribe(keys.estimates, Estimate, self.on_estimate)
        port.subscribe(keys.graph, GraphUpdate, self.on_graph)
        port.subscribe(keys.fault, FaultRecord, self.on_fault)
        port.subscribe(keys.clock, Clock, self.on_clock)
        port.watch(self.on_alive)
        port.on_pause(self.on_resumed)
        port.serve_status(self.status)
        await self._query_graph()
        await self._query_faults()
        with port.lock:
            self.flush()
        port.ready()
        waits = {
            asyncio.ensure_future(port.stopped.wait()),
            asyncio.ensure_future(self.given_up.wait()),
        }
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for wait in waits:
                wait.cancel()
            with port.lock:
                self.close()


async def run(
    port: Port, design: Design, settings: RecorderSettings, live: Sink | None = None
) -> None:
    """The recorder process (``recorder/0``) on ``port`` until it is stopped, serving what it
    records on ``live`` if given; raises ``CannotWrite`` when the recording cannot be
    written."""
    await Recorder(port, design, settings, live).run()
