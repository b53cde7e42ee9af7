"""``hobs plant CONFIG``: integrates the true system exactly and streams ``y_i`` every ``h``.

It waits until every agent and the topology controller are alive (and the recorder, when
the launcher says one is coming), then streams. In lockstep mode the samples go out as
fast as the agents use them: never more than ``LOOKAHEAD`` events ahead of the slowest
live agent, so simulated time is carried by the stream and memory stays bounded. In
realtime mode sample ``k`` is due at wall time ``wall0 + k h / speed``; due samples go out
together every ``FLUSH_WALL`` seconds, and at once when a sample is the last one before an
iteration window opens (the agents need it for ``w_i(t_j - tau)``), which keeps the
message rate low without delaying what the estimators wait for.

The true state goes to the recorder (``plant/truth``) at the instants the simulator
records and at every event; ``plant/clock`` tells the others how far the stream is, after
each block that crosses a multiple of ``CLOCK_EVERY``, and at each hold.

Lockstep faults happen at their simulated time exactly: the launcher gives the plant the
times of its scripted faults (``--hold-at``), and the plant stops the stream there (after
sample ``k = t / h - 1``, with a clock at ``t``) until the launcher, having waited for the
swarm to settle, carried out the faults and seen their effects, releases it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import msgpack
import numpy as np
import zenoh

from hobs.core.design import Design
from hobs.deploy.runtime import Process
from hobs.protocol.codec import Rejected
from hobs.protocol.keys import member
from hobs.protocol.messages import Clock
from hobs.sim.simulator import record_stride

log = logging.getLogger("hobs")

LOOKAHEAD = 2
"""Lockstep: events the stream may run ahead of the slowest live agent."""
BLOCK = 250
"""Lockstep: samples per message."""
CLOCK_EVERY = 0.05
"""Simulated seconds between clock messages."""
START_DELAY = 0.2
HOLD_TIMEOUT = 10.0
"""Lockstep: wall seconds the stream waits at most for a member the launcher restarts."""
RELEASE_ASK = 0.5
"""Lockstep: wall seconds a scripted hold waits for its release before asking the
launcher's status (the release may have been sent while this plant was cut off)."""
ROUTE_WAIT = 5.0
"""Seconds the plant waits, before the first sample, for every agent's samples to have a
route to it (its token may arrive before its subscription)."""
RESUME_WAIT = 0.5
"""Seconds a starting plant looks for running agents before it starts the run afresh."""
FLUSH_WALL = 0.02
"""Realtime: most wall seconds a due sample waits to be sent."""
"""Realtime: wall seconds between announcing the start and sample 0."""


class Plant:
    """The true system: ``x(t_k + h) = Ad x(t_k) + bd nu(t_k)``, ``y_i = C_i x + v_i``."""

    def __init__(self, design: Design) -> None:
        self.design = design
        self.C = np.vstack([a.C for a in design.agents])
        self.splits = np.cumsum([a.s_i for a in design.agents])[:-1]
        self.x = design.x0.copy()
        self.k = 0

    def skip(self, until: int) -> None:
        """Advance the true state to sample ``until`` without producing measurements."""
        while self.k < until:
            self.advance(min(until - self.k, 10_000), measure=False)

    def advance(self, count: int, measure: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The next ``count`` samples: states ``(count, n)`` and stacked outputs ``(count, sum s_i)``."""
        d = self.design
        xs = np.empty((count, d.n))
        nu = (
            d.disturbance(d.h * np.arange(self.k, self.k + count)) if d.disturbance.active else None
        )
        x = self.x
        for r in range(count):
            xs[r] = x
            x = d.Ad @ x + (d.bd * nu[r] if nu is not None else 0.0)
        self.x = x
        if not measure:
            self.k += count
            return xs, np.zeros((0, self.C.shape[0]))
        ys = xs @ self.C.T
        if d.noise is not None:
            ys = ys + d.noise.samples(self.k, count)
        self.k += count
        return xs, ys


class PlantShell:
    def __init__(
        self, proc: Process, expect_recorder: bool, hold_at: list[float] | None = None
    ) -> None:
        self.proc = proc
        d = proc.design
        self.design = d
        self.plant = Plant(d)
        self.total = round(d.duration / d.h)
        self.stride = record_stride(d, self.total)
        self.clock_every = max(1, round(CLOCK_EVERY / d.h))
        self.alive: set[str] = set()
        self.expected = {f"agent/{a.id}" for a in d.agents} | {"topology/0"}
        if expect_recorder:
            self.expected.add("recorder/0")
        self.changed = asyncio.Event()
        self.done_events: dict[int, int] = {}
        self.members: list[int] = []
        """Agents alive when the stream started; the throttle waits for them from the start,
        and for an agent that joins later from the moment it is alive."""
        self.holding: dict[str, float] = {}
        """Members being restarted, and until when (monotonic) the stream waits for them."""
        self.wall0 = 0.0
        self.last_clock = -1
        self.holds = sorted({round(t / d.h) for t in hold_at or []})
        """Lockstep: the samples before which the stream stops for a scripted fault."""
        if self.holds:
            self.expected.add("launcher/0")
        self.released: set[int] = set()
        proc.status_extra = lambda: {
            "sample": self.plant.k,
            "t": self.plant.k * d.h,
            "total": self.total,
            "waiting_for": sorted(self.expected - self.alive) if self.plant.k == 0 else [],
            "held_at": self.held_at(),
        }

    def held_at(self) -> int | None:
        """The scripted hold the stream stands at now, if any."""
        k = self.plant.k
        return k if k in self.holds and k not in self.released else None

    def on_alive(self, key: str, alive: bool) -> None:
        who = member(self.proc.keys.parse(key) or ())
        if who is None:
            return
        name = f"{who[0]}/{who[1]}"
        (self.alive.add if alive else self.alive.discard)(name)
        if alive and who[0] == "agent" and self.plant.k > 0:
            # a newcomer joins at about the current sample: pace the stream by it from now
            self.done_events.setdefault(who[1], self.plant.k // self.design.event_samples)
        if not alive and who[0] == "agent":
            self.done_events.pop(who[1], None)
            if who[1] in self.members:
                self.members.remove(who[1])
        self.changed.set()

    def on_estimate(self, sample: zenoh.Sample) -> None:
        chunks = self.proc.keys.parse(str(sample.key_expr)) or ()
        if len(chunks) != 3 or not chunks[1].isdigit():
            return
        try:
            est = self.proc.wire.read_estimate(int(chunks[1]), sample.payload.to_bytes())
        except Rejected as exc:
            self.proc.reject(str(sample.key_expr), exc)
            return
        self.done_events[est.agent] = max(self.done_events.get(est.agent, 0), est.j)
        self.changed.set()

    def on_hold(self, sample: zenoh.Sample) -> None:
        """Lockstep: the launcher restarts a member; hold the stream until it is alive (at most
        ``HOLD_TIMEOUT`` s), so that it can join where the agents are. Or it releases a
        scripted hold (``{"release": k}``)."""
        with contextlib.suppress(Exception):
            body = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            if "release" in body:
                self.released.add(int(body["release"]))
                self.changed.set()
                return
            name = str(body["hold_for"])
            if member(tuple(["alive", *name.split("/")])):
                self.holding[name] = time.monotonic() + HOLD_TIMEOUT
                asyncio.get_running_loop().call_later(HOLD_TIMEOUT, self.changed.set)
                log.info("holding the stream for %s", name)

    def allowed(self) -> int:
        """Lockstep: how far the stream may go now."""
        now = time.monotonic()
        for name, until in list(self.holding.items()):
            if name in self.alive or now > until:
                del self.holding[name]
        if self.holding:
            return self.plant.k
        limit = self.total
        hold = next((k for k in self.holds if k >= self.plant.k and k not in self.released), None)
        if hold is not None:
            limit = hold
        live = [int(a.split("/")[1]) for a in self.alive if a.startswith("agent/")]
        pacing = [a for a in live if a in self.members or a in self.done_events]
        if not pacing:
            return limit
        slowest = min(self.done_events.get(a, 0) for a in pacing)
        return min(limit, (slowest + LOOKAHEAD) * self.design.event_samples)

    def publish(self, count: int) -> None:
        d, proc = self.design, self.proc
        link, keys, wire = proc.link, proc.keys, proc.wire
        k0 = self.plant.k
        xs, ys = self.plant.advance(count)
        block = proc.mode == "lockstep"
        for a, y in zip(d.agents, np.split(ys, self.plant.splits, axis=1), strict=True):
            link.put(keys.y(a.id), wire.samples(a.id, k0, k0 * d.h, y), block=block)
        E = d.event_samples
        for r in range(count):
            k = k0 + r
            if k % self.stride == 0 or (k % E == 0 and k > 0):
                link.put(keys.truth, wire.truth(k, k * d.h, xs[r]), block=True)
        end = self.plant.k
        crossed = end // self.clock_every > self.last_clock // self.clock_every
        if end >= self.total or crossed or end in self.holds:
            self._clock(end)
        if end >= self.total:
            # the state at the last instant, which no sample carries
            link.put(keys.truth, wire.truth(end, end * d.h, self.plant.x), block=True)

    def _clock(self, k: int, end: bool = False) -> None:
        d, proc = self.design, self.proc
        self.last_clock = k
        clock = Clock(
            k, k * d.h, proc.mode, proc.speed, self.wall0, end or k >= self.total, self.members
        )
        proc.link.put(proc.keys.clock, proc.wire.clock(clock), block=True)

    async def run(self) -> None:
        proc = self.proc
        link, keys = proc.link, proc.keys
        link.watch_liveliness(keys.all_alive, self.on_alive)
        link.subscribe(keys.estimates, self.on_estimate)
        link.subscribe(keys.hold, self.on_hold)
        link.token(keys.alive("plant"))
        resumed = await self._resume()
        if not resumed:
            await self._wait_for_members()
            self.members = sorted(
                int(a.split("/")[1]) for a in self.alive if a.startswith("agent/")
            )
            unrouted = await link.routed([keys.y(a) for a in self.members], ROUTE_WAIT)
            if unrouted:
                log.warning("no route yet to %s: streaming anyway", ", ".join(unrouted))
        d = self.design
        if proc.mode == "lockstep":
            self._clock(self.plant.k)
            while self.plant.k < self.total:
                room = self.allowed() - self.plant.k
                if room <= 0:
                    await self._wait_for_room()
                    continue
                self.publish(min(BLOCK, room))
                await asyncio.sleep(0)
        else:
            if not resumed:
                self.wall0 = time.time() + START_DELAY
            self._clock(self.plant.k)
            step = d.h / proc.speed
            E, W = d.event_samples, d.window_samples
            while self.plant.k < self.total:
                elapsed = time.time() - self.wall0
                due = min(self.total, int(elapsed / step) + 1) if elapsed >= 0 else 0
                if due > self.plant.k:
                    self.publish(due - self.plant.k)
                k = self.plant.k
                critical = (
                    -(-(k + 1 + W) // E) * E - W - 1
                )  # the last sample before the next window
                wake = self.wall0 + min(critical * step, k * step + FLUSH_WALL)
                await asyncio.sleep(max(0.0, wake - time.time()))
        log.info("plant streamed %d samples (%.6g s)", self.plant.k, self.plant.k * d.h)

    async def _wait_for_room(self) -> None:
        """Lockstep: until the stream may go on. At a scripted hold, once it is released,
        until every live agent's samples have a route (one restarted at the hold must get
        its first block at the hold's sample)."""
        hold = self.held_at()
        self.changed.clear()
        if hold is None:
            await self.changed.wait()
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.changed.wait(), RELEASE_ASK)
        if hold not in self.released:
            self._clock(hold)  # again, for a launcher that joined after it went out
            await self._ask_release(hold)
        if hold in self.released:
            live = sorted(int(a.split("/")[1]) for a in self.alive if a.startswith("agent/"))
            link, keys = self.proc.link, self.proc.keys
            unrouted = await link.routed([keys.y(a) for a in live], ROUTE_WAIT)
            if unrouted:
                log.warning("no route yet to %s: streaming anyway", ", ".join(unrouted))

    async def _ask_release(self, hold: int) -> None:
        """The launcher's status lists the holds it released (a release sent while this
        plant was cut off is not received)."""
        proc = self.proc
        for sample in await proc.link.get(proc.keys.status("launcher"), timeout=0.5):
            with contextlib.suppress(Exception):
                status = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
                if hold in status.get("released", []):
                    self.released.add(hold)

    async def _resume(self) -> bool:
        """A plant started while the agents are already running (it died and came back) picks
        up the true system where it is now: at the wall clock's time in realtime, where the
        slowest agent is in lockstep. Returns whether it resumed."""
        proc, d = self.proc, self.design
        try:  # the agents, if any are running, show up within the first moments
            self.changed.clear()
            await asyncio.wait_for(self._agent_seen(), RESUME_WAIT)
        except TimeoutError:
            return False
        statuses = []
        for sample in await proc.link.get(proc.keys.all_status, timeout=1.0):
            with contextlib.suppress(Exception):
                status = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
                if (
                    isinstance(status, dict)
                    and status.get("role") == "agent"
                    and status.get("sample", 0) > 0
                ):
                    statuses.append(status)
        if not statuses:
            return False
        if proc.mode == "realtime":
            clock = next((s["clock"] for s in statuses if s.get("clock")), None)
            if clock is None:
                return False
            self.wall0 = float(clock["wall0"])
            k = int((time.time() - self.wall0) * proc.speed / d.h) + 1
        else:
            k = min(int(s["sample"]) for s in statuses)
            for s in statuses:
                self.done_events[int(s["id"])] = max(0, int(s["event"]) - 1)
        k = min(max(k, 0), self.total)
        self.plant.skip(k)
        self.members = sorted(int(s["id"]) for s in statuses)
        log.info("resumed the running swarm at sample %d (t = %.6g s)", k, k * d.h)
        return True

    async def _agent_seen(self) -> None:
        while not any(a.startswith("agent/") for a in self.alive):
            self.changed.clear()
            await self.changed.wait()

    async def _wait_for_members(self) -> None:
        announced = time.monotonic()
        while not self.expected <= self.alive:
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), 5.0)
            except TimeoutError:
                log.info("waiting for %s", ", ".join(sorted(self.expected - self.alive)))
        log.info(
            "all %d members alive after %.2f s; streaming",
            len(self.expected),
            time.monotonic() - announced,
        )


async def main(
    proc: Process, expect_recorder: bool = False, hold_at: list[float] | None = None
) -> None:
    await PlantShell(proc, expect_recorder, hold_at).run()
