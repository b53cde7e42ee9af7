"""``hobs topology CONFIG``: publishes the graph's versions ahead of use and takes runtime changes.

Versions go out on ``topology/graph`` with the horizon, which follows the plant's clock;
``topology/graph`` is also a queryable for processes that join late. Runtime changes
arrive as queries on ``topology/command`` and are answered with the outcome.
"""

from __future__ import annotations

import logging

import msgpack
import zenoh

from hobs.deploy.runtime import Process
from hobs.protocol.codec import Rejected
from hobs.protocol.keys import member
from hobs.protocol.messages import Command
from hobs.topology.controller import Controller, Refused

log = logging.getLogger("hobs")


class TopologyShell:
    def __init__(self, proc: Process) -> None:
        self.proc = proc
        self.controller = Controller(proc.design)
        self.now = 0.0
        self.accepted: list[str] = []
        self.refused = 0
        self.alive: set[int] = set()
        self.removed: set[int] = set()
        proc.status_extra = self.status

    def status(self) -> dict:
        c = self.controller
        latest = c.versions[-1] if c.versions else None
        return {
            "t": self.now,
            "horizon": c.horizon,
            "versions": len(c.versions),
            "graph_version": latest.version if latest else None,
            "neighbors": latest.neighbors if latest else None,
            "absent": latest.absent if latest else [],
            "changes": self.accepted,
            "refused": self.refused,
            "alive": sorted(self.alive),
        }

    def publish(self, now: float) -> None:
        c = self.controller
        if now + c.lead < c.horizon + self.proc.design.T / 4 and c.versions:
            return  # the horizon moves in steps of T/4: often enough for anyone waiting on it
        update = c.advance(now)
        if update is not None:
            self.proc.link.put(self.proc.keys.graph, self.proc.wire.graph(update), block=True)
            for v in update.versions:
                log.info(
                    "graph version %d from t = %.6g s (%s): %s",
                    v.version,
                    v.at,
                    v.reason,
                    v.neighbors,
                )

    def on_clock(self, sample: zenoh.Sample) -> None:
        try:
            clock = self.proc.wire.read_clock(sample.payload.to_bytes())
        except Rejected as exc:
            self.proc.reject(str(sample.key_expr), exc)
            return
        self.now = clock.t
        self.publish(clock.t)

    def on_graph_query(self, query: zenoh.Query) -> None:
        update = self.controller.snapshot(self.now - self.proc.design.T)
        query.reply(self.proc.keys.graph, self.proc.wire.graph(update))

    def on_command(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            cmd = self.proc.wire.read_command(payload)
        except Rejected as exc:
            self.proc.reject(str(query.key_expr), exc)
            reply = {"ok": False, "message": f"malformed command: {exc}"}
        else:
            try:
                change = self.controller.apply(cmd)
            except Refused as exc:
                self.refused += 1
                log.warning("refused %s %d: %s", cmd.op, cmd.agent, exc)
                reply = {"ok": False, "message": str(exc)}
            else:
                text = f"{change.describe()} from t = {change.at:.6g} s"
                self.accepted.append(text)
                log.info("accepted %s", text)
                reply = {"ok": True, "message": text, "at": change.at}
        query.reply(self.proc.keys.command, msgpack.packb(reply, use_bin_type=True))

    def on_alive(self, key: str, alive: bool) -> None:
        """An agent died: take it out of the graph (and say if the rest cannot estimate x);
        it came back: put it in again. Both from the first window after the horizon."""
        who = member(self.proc.keys.parse(key) or ())
        if who is None or who[0] != "agent" or not 1 <= who[1] <= self.proc.design.m:
            return
        agent = who[1]
        if self.controller.default_time() > self.proc.design.duration:
            return  # the run is over (agents leave when they are done)
        if alive:
            self.alive.add(agent)
            if agent in self.removed:
                self.removed.discard(agent)
                self._change(Command("add", agent, None, None, True), "came back")
            return
        if agent not in self.alive:
            return
        self.alive.discard(agent)
        self.removed.add(agent)
        self._change(Command("remove", agent, None, None, True), "died")
        from hobs.core.resilience import check_loss

        loss = check_loss(self.proc.design, set(self.removed), certify=False)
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

    async def run(self) -> None:
        link, keys = self.proc.link, self.proc.keys
        self.publish(0.0)
        link.watch_liveliness(f"{keys.prefix}/alive/agent/*", self.on_alive)
        link.queryable(keys.graph, self.on_graph_query)
        link.queryable(keys.command, self.on_command)
        link.subscribe(keys.clock, self.on_clock)
        link.token(keys.alive("topology"))
        await self.proc.stop.wait()


async def main(proc: Process) -> None:
    await TopologyShell(proc).run()
