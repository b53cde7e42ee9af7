"""``hobs plant CONFIG``: streams the true system's ``y_i`` every ``h`` (``run(port, ...)``).

The true system is the math core's model (``hobs.core.plant.Plant``, exact sampling), the
one the simulator steps too. This process waits until every agent and the topology
controller are alive (and the recorder, when the launcher says one is coming), then
streams. In lockstep mode the samples go out as fast as the agents use them: never more
than ``LOOKAHEAD`` events ahead of the slowest live agent, so simulated time is carried by
the stream and memory stays bounded. In realtime mode sample ``k`` is due at wall time
``wall0 + k h / speed``; due samples go out together every ``FLUSH_WALL`` seconds, and at
once when a sample is the last one before an iteration window opens (the agents need it
for ``w_i(t_j - tau)``), which keeps the message rate low without delaying what the
estimators wait for.

The true state goes to the recorder (``plant/truth``) at the instants the simulator
records and at every event; ``plant/clock`` tells the others how far the stream is, after
each block that crosses a multiple of ``CLOCK_EVERY``, and at each hold.

Lockstep faults happen at their simulated time exactly: the launcher gives the plant the
times of its scripted faults (``hold_at``), and the plant stops the stream there (after
sample ``k = t / h - 1``, with a clock at ``t``) until the launcher, having waited for the
swarm to settle, carried out the faults and seen their effects, releases it
(``Release(k)`` on ``control/plant``). ``HoldFor(member)`` there holds the stream until a
member the launcher restarts is alive again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass
from typing import Any

from hobs.core.design import Design
from hobs.core.plant import Plant, record_stride
from hobs.node.port import Port
from hobs.protocol.control import AgentStatus, HoldFor, LauncherStatus, PlantStatus, Release
from hobs.protocol.messages import Clock, Estimate, Samples, Truth

log = logging.getLogger("hobs")

LOOKAHEAD = 2
"""Lockstep: events the stream may run ahead of the slowest live agent."""
BLOCK = 250
"""Lockstep: samples per message."""
CLOCK_EVERY = 0.05
"""Simulated seconds between clock messages."""
START_DELAY = 0.2
"""Realtime: wall seconds between announcing the start and sample 0."""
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
MEMBERS_NOTICE = 5.0
"""Seconds between the log lines that say which members the start still waits for."""
FLUSH_WALL = 0.05
"""Realtime: most wall seconds a due sample waits to be sent."""


@dataclass(frozen=True)
class PlantSettings:
    """How this plant runs (its mode is the port's)."""

    speed: float = 1.0
    """Realtime: simulated seconds per wall second."""
    expect_recorder: bool = False
    """Wait for the recorder too before the first sample."""
    hold_at: tuple[float, ...] = ()
    """Lockstep: simulated times at which the stream stops until the launcher releases it."""


class PlantShell:
    """The plant process's state: the true system, who is alive, how far each agent is."""

    def __init__(self, port: Port, design: Design, settings: PlantSettings) -> None:
        self.port = port
        self.design = d = design
        self.settings = settings
        self.plant = Plant(d)
        self.total = round(d.duration / d.h)
        self.stride = record_stride(d, self.total)
        self.clock_every = max(1, round(CLOCK_EVERY / d.h))
        self.alive: set[str] = set()
        self.expected = {f"agent/{a.id}" for a in d.agents} | {"topology/0"}
        if settings.expect_recorder:
            self.expected.add("recorder/0")
        self.changed = asyncio.Event()
        self.done_events: dict[int, int] = {}
        """The newest event ``j`` each agent published its estimate of."""
        self.members: list[int] = []
        """Agents alive when the stream started; the throttle waits for them from the start,
        and for an agent that joins later from the moment it is alive."""
        self.holding: dict[str, float] = {}
        """Members being restarted, and until when (monotonic) the stream waits for them."""
        self.wall0 = 0.0
        self.last_clock = -1
        self.holds = sorted({round(t / d.h) for t in settings.hold_at})
        """Lockstep: the samples before which the stream stops for a scripted fault."""
        if self.holds:
            self.expected.add("launcher/0")
        self.released: set[int] = set()

    # -- what the others see -------------------------------------------------------------
    def status(self, common: dict[str, Any]) -> PlantStatus:
        k = self.plant.k
        return PlantStatus(
            **common,
            sample=k,
            t=k * self.design.h,
            total=self.total,
            waiting_for=sorted(self.expected - self.alive) if k == 0 else [],
            held_at=self.held_at(),
        )

    def held_at(self) -> int | None:
        """The scripted hold the stream stands at now, if any."""
        k = self.plant.k
        return k if k in self.holds and k not in self.released else None

    # -- what it hears -------------------------------------------------------------------
    def on_member(self, role: str, ident: int, alive: bool) -> None:
        name = f"{role}/{ident}"
        (self.alive.add if alive else self.alive.discard)(name)
        if alive and self.holding.pop(name, None) is not None:
            log.info("%s is back: the stream goes on", name)
        if alive and role == "agent" and self.plant.k > 0:
            # a newcomer joins at about the current sample: pace the stream by it from now
            self.done_events.setdefault(ident, self.plant.k // self.design.event_samples)
        if not alive and role == "agent":
            self.done_events.pop(ident, None)
            if ident in self.members:
                self.members.remove(ident)
        self.changed.set()

    def on_estimate(self, est: Estimate) -> None:
        self.done_events[est.agent] = max(self.done_events.get(est.agent, 0), est.j)
        self.changed.set()

    def on_hold(self, msg: HoldFor | Release) -> None:
        """Lockstep: the launcher restarts a member (``HoldFor``): hold the stream until its
        token appears after the hold (at most ``HOLD_TIMEOUT`` s), so that it can join where
        the agents are, or (the recorder) miss nothing; the token of the process it replaces
        may still be here. Or it releases a scripted hold (``Release``)."""
        if isinstance(msg, Release):
            self.released.add(msg.k)
            self.changed.set()
            return
        self.holding[msg.member] = time.monotonic() + HOLD_TIMEOUT
        self.port.loop.call_later(HOLD_TIMEOUT, self.changed.set)
        log.info("holding the stream for %s", msg.member)

    # -- the stream ----------------------------------------------------------------------
    def live_agents(self) -> list[int]:
        return sorted(int(a.split("/")[1]) for a in self.alive if a.startswith("agent/"))

    def allowed(self) -> int:
        """Lockstep: how far the stream may go now."""
        now = time.monotonic()
        for name, until in list(self.holding.items()):
            if now > until:
                log.warning("%s was not back within %g s: the stream goes on", name, HOLD_TIMEOUT)
                del self.holding[name]
        if self.holding:
            return self.plant.k
        limit = self.total
        hold = next((k for k in self.holds if k >= self.plant.k and k not in self.released), None)
        if hold is not None:
            limit = hold
        pacing = [a for a in self.live_agents() if a in self.members or a in self.done_events]
        if not pacing:
            return limit
        slowest = min(self.done_events.get(a, 0) for a in pacing)
        return min(limit, (slowest + LOOKAHEAD) * self.design.event_samples)

    def publish(self, count: int) -> None:
        """The next ``count`` samples to every agent, the true state to the recorder at its
        instants, and a clock when due."""
        d, port = self.design, self.port
        keys = port.keys
        k0 = self.plant.k
        xs, ys = self.plant.advance(count)
        block = port.mode == "lockstep"
        for a, y in zip(d.agents, self.plant.per_agent(ys), strict=True):
            port.publish(keys.y(a.id), Samples(a.id, k0, y), t=k0 * d.h, block=block)
        E = d.event_samples
        for r in range(count):
            k = k0 + r
            if k % self.stride == 0 or (k % E == 0 and k > 0):
                port.publish(keys.truth, Truth(k, k * d.h, xs[r]))
        end = self.plant.k
        crossed = end // self.clock_every > self.last_clock // self.clock_every
        if end >= self.total or crossed or end in self.holds:
            self._clock(end)
        if end >= self.total:
            # the state at the last instant, which no sample carries
            port.publish(keys.truth, Truth(end, end * d.h, self.plant.x))

    def _clock(self, k: int) -> None:
        port = self.port
        self.last_clock = k
        clock = Clock(
            k,
            k * self.design.h,
            port.mode,
            self.settings.speed,
            self.wall0,
            k >= self.total,
            list(self.members),
        )
        port.publish(port.keys.clock, clock)

    async def run(self) -> None:
        """Declare what it hears and serves, say it is ready, then stream to the end."""
        port = self.port
        keys = port.keys
        port.watch(self.on_member)
        port.subscribe(keys.estimates, Estimate, self.on_estimate)
        port.subscribe(keys.hold, (HoldFor, Release), self.on_hold)
        port.serve_status(self.status)
        port.ready()
        resumed = await self._resume()
        if not resumed:
            await self._wait_for_members()
            self.members = self.live_agents()
            await self._routes(self.members)
        d = self.design
        if port.mode == "lockstep":
            self._clock(self.plant.k)
            while self.plant.k < self.total:
                room = self.allowed() - self.plant.k
                if room <= 0:
                    await self._wait_for_room()
                    continue
                self.publish(min(BLOCK, room))
                await asyncio.sleep(0)  # let the handlers run between blocks
        else:
            if not resumed:
                self.wall0 = time.time() + START_DELAY
            self._clock(self.plant.k)
            step = d.h / self.settings.speed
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
                await asyncio.sleep(max(0.0, wake - time.time()))  # realtime pacing
        log.info("plant streamed %d samples (%.6g s)", self.plant.k, self.plant.k * d.h)

    async def _routes(self, agents: list[int]) -> None:
        keys = self.port.keys
        unrouted = await self.port.routed([keys.y(a) for a in agents], ROUTE_WAIT)
        if unrouted:
            log.warning("no route yet to %s: streaming anyway", ", ".join(unrouted))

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
            await self._routes(self.live_agents())

    async def _ask_release(self, hold: int) -> None:
        """The launcher's status lists the holds it released (a release sent while this
        plant was cut off is not received)."""
        status = await self.port.status_of("launcher/0", timeout=0.5)
        if isinstance(status, LauncherStatus) and hold in status.released:
            self.released.add(hold)

    async def _resume(self) -> bool:
        """A plant started while the agents are already running (it died and came back) picks
        up the true system where it is now: at the wall clock's time in realtime, where the
        slowest agent is in lockstep. Returns whether it resumed."""
        d, port = self.design, self.port
        try:  # the agents, if any are running, show up within the first moments
            await asyncio.wait_for(self._agent_seen(), RESUME_WAIT)
        except TimeoutError:
            return False
        running = [
            s
            for s in (await port.statuses(timeout=1.0)).values()
            if isinstance(s, AgentStatus) and s.sample > 0
        ]
        if not running:
            return False
        if port.mode == "realtime":
            clock = next((s.clock for s in running if s.clock is not None), None)
            if clock is None:
                return False
            self.wall0 = clock.wall0
            k = int((time.time() - self.wall0) * self.settings.speed / d.h) + 1
        else:
            k = min(s.sample for s in running)
            for s in running:
                self.done_events[s.id] = max(0, s.event - 1)
        k = min(max(k, 0), self.total)
        self.plant.skip(k)
        self.members = sorted(s.id for s in running)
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
                await asyncio.wait_for(self.changed.wait(), MEMBERS_NOTICE)
            except TimeoutError:
                log.info("waiting for %s", ", ".join(sorted(self.expected - self.alive)))
        log.info(
            "all %d members alive after %.2f s; streaming",
            len(self.expected),
            time.monotonic() - announced,
        )


async def run(port: Port, design: Design, settings: PlantSettings) -> None:
    """The plant process: streams ``design``'s true system on ``port`` until the end of the
    run (returns then)."""
    await PlantShell(port, design, settings).run()
