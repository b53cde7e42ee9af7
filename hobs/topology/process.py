"""``hobs topology CONFIG``: publishes the graph's versions ahead of use and takes runtime changes.

Versions go out on ``topology/graph`` with the horizon, which follows the plant's clock;
``topology/graph`` is also a queryable for processes that join late. Runtime changes
(``Command``) arrive as queries on ``topology/command`` and are answered with a
``CommandReply``: accepted from ``at`` on, refused and why, or rejected (a malformed or
replayed command, counted in the status under its reason). An agent whose liveliness
token goes is taken out of the graph, and put back when it comes again.
"""

from __future__ import annotations

import logging
from typing import Any

from hobs.core.design import Design
from hobs.node.port import Port, Request
from hobs.protocol.control import Command, CommandReply, TopologyStatus
from hobs.protocol.messages import Clock
from hobs.topology.controller import Controller, Refused

log = logging.getLogger("hobs")


class Topology:
    """The topology controller of one swarm on ``port``: ``Controller`` (the logic) wired
    to the clock, the membership and the command queryable."""

    def __init__(self, port: Port, design: Design) -> None:
        self.port = port
        self.design = design
        self.controller = Controller(design)
        self.now = 0.0
        self.accepted: list[str] = []
        self.refused = 0
        self.alive: set[int] = set()
        self.removed: set[int] = set()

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
        )

    # -- the graph -----------------------------------------------------------------------
    def publish(self, now: float) -> None:
        """Publish the versions up to ``now + lead`` and the new horizon."""
        c = self.controller
        if now + c.lead < c.horizon + self.design.T / 4 and c.versions:
            return  # the horizon moves in steps of T/4: often enough for anyone waiting on it
        update = c.advance(now)
        if update is None:
            return
        self.port.publish(self.port.keys.graph, update)
        for v in update.versions:
            log.info(
                "graph version %d from t = %.6g s (%s): %s", v.version, v.at, v.reason, v.neighbors
            )

    def on_clock(self, clock: Clock) -> None:
        self.now = clock.t
        self.publish(clock.t)

    def on_graph_query(self, request: Request) -> None:
        """A process joining late: every version in force from one period ago on."""
        update = self.controller.snapshot(self.now - self.design.T)
        request.reply(self.port.keys.graph, update)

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
        self.accepted.append(text)
        log.info("accepted %s", text)
        request.reply(key, CommandReply(True, text, change.at))

    def on_alive(self, role: str, agent: int, alive: bool) -> None:
        """An agent died: take it out of the graph (and say if the rest cannot estimate x);
        it came back: put it in again. Both from the first window after the horizon."""
        if role != "agent" or not 1 <= agent <= self.design.m:
            return
        # past the last window agents leave when they are done: who is alive is still kept
        # (the launcher waits on it), the graph is no longer changed
        over = self.controller.default_time() > self.design.duration
        if alive:
            self.alive.add(agent)
            if agent in self.removed and not over:
                self.removed.discard(agent)
                self._change(Command("add", agent, None, None, True), "came back")
            return
        if agent not in self.alive:
            return
        self.alive.discard(agent)
        if over:
            return
        self.removed.add(agent)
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
        self.accepted.append(text)
        log.info("%s", text)

    # -- lifetime ------------------------------------------------------------------------
    async def run(self) -> None:
        """Publish the config's first versions, declare everything, then serve until stopped."""
        port, keys = self.port, self.port.keys
        self.publish(0.0)
        port.watch(self.on_alive, role="agent")
        port.queryable(keys.graph, self.on_graph_query)
        port.queryable(keys.command, self.on_command, kinds=Command)
        port.subscribe(keys.clock, Clock, self.on_clock)
        port.serve_status(self.status)
        port.ready()
        await port.stopped.wait()


async def run(port: Port, design: Design) -> None:
    """The topology controller process (``topology/0``) on ``port`` until it is stopped."""
    await Topology(port, design).run()
