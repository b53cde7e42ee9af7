"""``hobs topology CONFIG``: publishes the graph's versions ahead of use and takes runtime changes.

Versions go out on ``topology/graph`` with the horizon, which follows the plant's clock;
``topology/graph`` is also a queryable for processes that join late. Runtime changes
(``Command``) arrive as queries on ``topology/command`` and are answered with a
``CommandReply``: accepted from ``at`` on, refused and why, or rejected (a malformed or
replayed command, counted in the status under its reason). An agent whose liveliness
token goes is taken out of the graph, and put back when it comes again.

With a run directory, what it publishes and accepts is journaled first
(``hobs.topology.journal``); a controller that finds a journal there goes on from it: it
announces the versions again, asks the plant where the stream is and publishes up to there
(a lockstep plant waiting for the agents sends no clock, and the agents wait for the
horizon), and takes out of the graph the agents that died while there was no controller.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from hobs.core.design import Design
from hobs.node.port import Port, Request
from hobs.protocol.control import Command, CommandReply, PlantStatus, TopologyStatus
from hobs.protocol.messages import Clock, GraphUpdate
from hobs.topology import journal
from hobs.topology.controller import Change, Controller, Refused
from hobs.topology.journal import Entry, Journal, JournaledChange

log = logging.getLogger("hobs")


class Topology:
    """The topology controller of one swarm on ``port``: ``Controller`` (the logic) wired
    to the clock, the membership and the command queryable."""

    def __init__(self, port: Port, design: Design, run_dir: Path | None = None) -> None:
        self.port = port
        self.design = design
        self.controller = Controller(design)
        self.now = 0.0
        self.accepted: list[str] = []
        self.refused = 0
        self.alive: set[int] = set()
        self.removed: set[int] = set()
        self.journal = Journal(run_dir / journal.FILENAME) if run_dir is not None else None
        self.journal_error: str | None = None
        """Why the journal could not be written (a successor would not know it all)."""
        self.taken_up: str | None = None
        """What this controller went on from: ``RUN/topology.journal`` (None: the config)."""
        self.expected: set[int] = set()
        """Agents alive when the predecessor last looked, to be seen alive again."""

    def status(self, common: dict[str, Any]) -> TopologyStatus:
        """``status/topology/0``: the horizon, the latest version, the changes taken."""
        c = self.controller
        latest = c.versions[-1] if c.versions else None
        return TopologyStatus(
            **common,
            t=self.now,
            horizon=c.horizon,
            versions=len(c.versions),
            graph_version=latest.version if latest else None,
            neighbors=latest.neighbors if latest else None,
            absent=list(latest.absent) if latest else [],
            changes=list(self.accepted),
            refused=self.refused,
            alive=sorted(self.alive),
            taken_up=self.taken_up,
            journal_error=self.journal_error,
        )

    # -- the journal ---------------------------------------------------------------------
    def write(self, *entries: Entry) -> bool:
        """Journal ``entries`` before they are said; False (logged once, and in the
        status) when the disk refuses: a successor would then start from less."""
        if self.journal is None:
            return True
        try:
            self.journal.append(*entries)
        except OSError as exc:
            if self.journal_error is None:
                log.error(
                    "cannot write %s: %s; a restarted controller would not know what follows",
                    self.journal.path,
                    exc.strerror,
                )
            self.journal_error = f"{self.journal.path}: {exc.strerror}"
            return False
        return True

    def take_up(self) -> bool:
        """Go on from the journal a predecessor left, if any; returns whether there was one."""
        if self.journal is None:
            return False
        try:
            entries = journal.read(self.journal.path)
        except journal.JournalError as exc:
            log.error("%s: starting from the config's graph instead", exc)
            return False
        if not entries:
            return False
        versions = {e.version.version: e.version for e in entries if e.version is not None}
        changes = [e.change for e in entries if e.change is not None]
        horizons = [e.horizon for e in entries if e.horizon is not None]
        self.controller.take_up(
            list(versions.values()),
            [
                Change(
                    c.at, c.seq, c.op, c.agent, None if c.neighbors is None else tuple(c.neighbors)
                )
                for c in changes
            ],
            max(horizons, default=-float("inf")),
        )
        self.accepted = [c.text for c in changes]
        removed = [e.removed for e in entries if e.removed is not None]
        self.removed = set(removed[-1]) if removed else set()
        alive = [e.alive for e in entries if e.alive is not None]
        self.expected = set(alive[-1]) if alive else set()
        c = self.controller
        self.taken_up = str(self.journal.path)
        log.info(
            "took up the graph from %s: %d versions up to t = %.6g s, %d changes, agents %s "
            "out of the graph",
            self.journal.path,
            len(c.versions),
            c.horizon,
            len(c.changes),
            sorted(self.removed) or "none",
        )
        return True

    async def catch_up(self) -> None:
        """A controller that took up a journal: publish up to where the plant's stream is
        (its status says), and take out of the graph the agents that died meanwhile."""
        port = self.port
        for _ in range(CATCH_UP_TRIES):
            status = await port.status_of("plant/0", timeout=1.0)
            if isinstance(status, PlantStatus):
                with port.lock:
                    self.now = max(self.now, status.t)
                    self.publish(self.now)
                break
        for agent in sorted(self.expected - self.alive):
            if await port.status_of(f"agent/{agent}", timeout=1.0) is not None:
                continue  # it answers: its token will be announced
            with port.lock:
                if agent in self.alive or agent in self.removed:
                    continue
                self.alive.add(agent)
                self.on_alive("agent", agent, False)

    # -- the graph -----------------------------------------------------------------------
    def publish(self, now: float) -> None:
        """Publish the versions up to ``now + lead`` and the new horizon."""
        c = self.controller
        if now + c.lead < c.horizon + self.design.T / 4 and c.versions:
            return  # the horizon moves in steps of T/4: often enough for anyone waiting on it
        update = c.advance(now)
        if update is None:
            return
        self.write(*(Entry(version=v) for v in update.versions), Entry(horizon=update.horizon))
        self.port.publish(self.port.keys.graph, update)
        for v in update.versions:
            log.info(
                "graph version %d from t = %.6g s (%s): %s", v.version, v.at, v.reason, v.neighbors
            )

    def on_clock(self, clock: Clock) -> None:
        self.now = clock.t
        self.publish(clock.t)

    def on_graph_query(self, request: Request) -> None:
        """A process joining late: every version published (a recorder started again must
        miss none; a joining agent keeps what it needs)."""
        c = self.controller
        request.reply(self.port.keys.graph, GraphUpdate(list(c.versions), c.horizon))

    # -- runtime changes -----------------------------------------------------------------
    def on_command(self, request: Request) -> None:
        """Apply a ``Command`` and answer with the outcome (``CommandReply``)."""
        key = self.port.keys.command
        cmd = request.message
        if request.error is not None:
            request.reply(key, CommandReply(False, f"rejected: {request.error}"))
            return
        if not isinstance(cmd, Command):
            request.reply(key, CommandReply(False, "rejected: a command query needs a command"))
            return
        try:
            change = self.controller.apply(cmd)
        except Refused as exc:
            self.refused += 1
            log.warning("refused %s %d: %s", cmd.op, cmd.agent, exc)
            request.reply(key, CommandReply(False, str(exc), cmd.at))  # the time refused
            return
        text = f"{change.describe()} from t = {change.at:.6g} s"
        if not self._accept(change, text):
            self.refused += 1
            why = f"not applied: it could not be journaled ({self.journal_error})"
            request.reply(key, CommandReply(False, why, cmd.at))
            return
        log.info("accepted %s", text)
        request.reply(key, CommandReply(True, text, change.at))

    def _accept(self, change: Change, text: str) -> bool:
        """Keep an applied change (journaled first); undo it if the journal refuses."""
        neighbors = None if change.neighbors is None else list(change.neighbors)
        entry = JournaledChange(change.at, change.seq, change.op, change.agent, neighbors, text)
        if not self.write(Entry(change=entry)):
            self.controller.changes.remove(change)
            return False
        self.accepted.append(text)
        return True

    def on_alive(self, role: str, agent: int, alive: bool) -> None:
        """An agent died: take it out of the graph (and say if the rest cannot estimate x);
        it came back: put it in again. Both from the first window after the horizon."""
        if role != "agent" or not 1 <= agent <= self.design.m:
            return
        # past the last window agents leave when they are done: who is alive is still kept
        # (the launcher waits on it), the graph is no longer changed
        over = self.controller.default_time() > self.design.duration
        if alive:
            if agent not in self.alive:
                self.alive.add(agent)
                self.write(Entry(alive=sorted(self.alive)))
            if agent in self.removed and not over:
                self.removed.discard(agent)
                self.write(Entry(removed=sorted(self.removed)))
                self._change(Command("add", agent, None, None, True), "came back")
            return
        if agent not in self.alive:
            return
        self.alive.discard(agent)
        self.write(Entry(alive=sorted(self.alive)))
        if over:
            return
        self.removed.add(agent)
        self.write(Entry(removed=sorted(self.removed)))
        self._change(Command("remove", agent, None, None, True), "died")
        from hobs.core.resilience import check_loss

        loss = check_loss(self.design, set(self.removed), certify=False)
        if not loss.survivable:
            log.warning(
                "without agent%s %s the swarm cannot estimate the whole state: %s",
                "s" if len(self.removed) > 1 else "",
                ", ".join(map(str, sorted(self.removed))),
                loss.reason(),
            )
        else:
            log.info("agents %s can still estimate the whole state", sorted(self.alive))

    def _change(self, cmd: Command, why: str) -> None:
        try:
            change = self.controller.apply(cmd)
        except Refused as exc:
            log.warning("agent %d %s, but the graph is not changed: %s", cmd.agent, why, exc)
            return
        text = f"{change.describe()} from t = {change.at:.6g} s (agent {cmd.agent} {why})"
        if self._accept(change, text):
            log.info("%s", text)

    # -- lifetime ------------------------------------------------------------------------
    async def run(self) -> None:
        """Publish the config's first versions (or announce again a predecessor's), declare
        everything, then serve until stopped."""
        port, keys = self.port, self.port.keys
        taken_up = self.take_up()
        if taken_up:
            c = self.controller
            port.publish(keys.graph, GraphUpdate(list(c.versions), c.horizon))
        else:
            self.publish(0.0)
        port.watch(self.on_alive, role="agent")
        port.queryable(keys.graph, self.on_graph_query)
        port.queryable(keys.command, self.on_command, kinds=Command)
        port.subscribe(keys.clock, Clock, self.on_clock)
        port.serve_status(self.status)
        port.ready()
        try:
            if taken_up:
                await self.catch_up()
            await port.stopped.wait()
        finally:
            if self.journal is not None:
                self.journal.close()


CATCH_UP_TRIES = 5
"""Status queries (of a second each) a controller that took up a journal makes for the
plant's stream position; without an answer the plant's next clock moves it on."""


async def run(port: Port, design: Design, run_dir: Path | None = None) -> None:
    """The topology controller process (``topology/0``) on ``port`` until it is stopped;
    with ``run_dir`` it journals there, and goes on from a journal it finds."""
    await Topology(port, design, run_dir).run()
