"""``hobs record CONFIG --out RUN``: writes the truth, estimates, graph and membership to SQLite.

Incoming rows are queued and written in one transaction at most ``FLUSH_EVERY`` seconds
after the first of a batch arrives (or once ``FLUSH_ROWS`` are queued), so a recorder
killed at any moment leaves everything up to its last batch in ``RUN/recording.db``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from pathlib import Path

import zenoh

from hobs.deploy.runtime import Process
from hobs.protocol import codec
from hobs.protocol.codec import Rejected
from hobs.protocol.keys import member
from hobs.recorder.store import FILENAME, Store, vector

log = logging.getLogger("hobs")

FLUSH_EVERY = 0.1
FLUSH_ROWS = 2000


class RecorderShell:
    def __init__(self, proc: Process, out: Path, config_text: str) -> None:
        self.proc = proc
        out.mkdir(parents=True, exist_ok=True)
        self.store = Store(out / FILENAME)
        self.now = 0.0
        self.clock = None
        self.timer: asyncio.TimerHandle | None = None
        self.last_estimate: dict[int, int] = {}
        for key, value in {
            "config": config_text,
            "swarm": proc.swarm,
            "mode": proc.mode,
            "speed": repr(proc.speed),
            "name": proc.design.name,
            "started": repr(time.time()),
        }.items():
            self.store.add("meta", (key, value))
        proc.status_extra = lambda: {
            "t": self.now,
            "written": self.store.written,
            "pending": len(self.store),
            "path": str(self.store.path),
            "estimates": {str(a): j for a, j in self.last_estimate.items()},
        }

    def _queued(self) -> None:
        if len(self.store) >= FLUSH_ROWS:
            self.flush()
        elif self.timer is None:
            self.timer = asyncio.get_running_loop().call_later(FLUSH_EVERY, self.flush)

    def flush(self) -> None:
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        self.store.flush()

    def on_truth(self, sample: zenoh.Sample) -> None:
        try:
            truth = self.proc.wire.read_truth(sample.payload.to_bytes())
        except Rejected as exc:
            self.proc.reject(str(sample.key_expr), exc)
            return
        self.now = max(self.now, truth.t)
        self.store.add("truth", (truth.k, truth.t, vector(truth.x)))
        self._queued()

    def on_estimate(self, sample: zenoh.Sample) -> None:
        chunks = self.proc.keys.parse(str(sample.key_expr)) or ()
        try:
            if (
                len(chunks) != 3
                or not chunks[1].isdigit()
                or not 1 <= int(chunks[1]) <= self.proc.design.m
            ):
                raise Rejected("sender", str(sample.key_expr))
            est = self.proc.wire.read_estimate(int(chunks[1]), sample.payload.to_bytes())
        except Rejected as exc:
            self.proc.reject(str(sample.key_expr), exc)
            return
        self.last_estimate[est.agent] = est.j
        self.store.add("estimates", (est.j, est.agent, est.t, vector(est.x), time.time()))
        self._queued()

    def on_graph(self, sample: zenoh.Sample) -> None:
        try:
            update = self.proc.wire.read_graph(sample.payload.to_bytes())
        except Rejected as exc:
            self.proc.reject(str(sample.key_expr), exc)
            return
        for v in update.versions:
            self.store.add(
                "graph", (v.version, v.at, json.dumps(v.neighbors), json.dumps(v.absent), v.reason)
            )
            if v.reason != "config":
                self.store.add("faults", (time.time(), v.at, "graph", v.reason))
        self._queued()

    def on_clock(self, sample: zenoh.Sample) -> None:
        try:
            self.clock = self.proc.wire.read_clock(sample.payload.to_bytes())
        except Rejected as exc:
            self.proc.reject(str(sample.key_expr), exc)
            return
        self.now = max(self.now, self.clock.t)

    def sim_time(self) -> float:
        """Now in simulated seconds: by the wall clock in realtime (the plant may be down)."""
        c = self.clock
        if c is not None and c.mode == "realtime" and c.wall0:
            return max(self.now, (time.time() - c.wall0) * c.speed)
        return self.now

    def on_fault(self, sample: zenoh.Sample) -> None:
        try:
            body = codec.decode(sample.payload.to_bytes(), "fault", self.proc.swarm, "launcher/0")
            detail = body.get("detail")
            if not isinstance(detail, str) or not isinstance(body.get("action"), str):
                raise Rejected("malformed", "fault")
        except Rejected as exc:
            self.proc.reject(str(sample.key_expr), exc)
            return
        wall = body.get("wall")  # when the launcher acted (same host)
        if not isinstance(wall, float) or not math.isfinite(wall):
            wall = time.time()
        self.store.add("faults", (wall, body["t"], body["action"], detail))
        self._queued()

    def on_alive(self, key: str, alive: bool) -> None:
        who = member(self.proc.keys.parse(key) or ())
        if who is None or who[0] in ("cli", "launcher"):
            return
        self.store.add("membership", (time.time(), self.sim_time(), who[0], who[1], int(alive)))
        self._queued()
        if who[0] == "topology" and alive:  # what it published before we could hear it
            self.proc.link.spawn(self._query_graph())

    async def _query_graph(self) -> None:
        for sample in await self.proc.link.get(self.proc.keys.graph, timeout=1.0):
            self.on_graph(sample)

    async def run(self) -> None:
        link, keys = self.proc.link, self.proc.keys
        link.subscribe(keys.truth, self.on_truth)
        link.subscribe(keys.estimates, self.on_estimate)
        link.subscribe(keys.graph, self.on_graph)
        link.subscribe(keys.fault, self.on_fault)
        link.subscribe(keys.clock, self.on_clock)
        link.watch_liveliness(keys.all_alive, self.on_alive)
        await self._query_graph()
        self.flush()
        link.token(keys.alive("recorder"))
        try:
            await self.proc.stop.wait()
        finally:
            self.store.close()
            log.info("recorded %d rows to %s", self.store.written, self.store.path)


async def main(proc: Process, out: Path, config_text: str) -> None:
    await RecorderShell(proc, out, config_text).run()
