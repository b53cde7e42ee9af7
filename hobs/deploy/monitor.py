"""A live view of a running swarm: time, each agent's error against the truth, rates, counts.

``Monitor`` listens like the recorder (truth, estimates, clock, graph, liveliness) and asks
every process's status a few times a second; ``render`` draws one rich table of it. It is
the view of ``hobs swarm up`` and of ``hobs swarm watch``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import time
from typing import Any

import msgpack
import numpy as np
import zenoh
from rich.table import Table
from rich.text import Text

from hobs.core.design import Design
from hobs.protocol import codec
from hobs.protocol.codec import Rejected
from hobs.protocol.keys import Keys, member
from hobs.node.bridge import Link
from hobs.protocol.messages import Wire


async def statuses(
    link: Link, keys: Keys, timeout: float, key: str | None = None
) -> dict[str, dict[str, Any]]:
    """Every process's status (or those matching ``key``), by ``role/id``: one query to
    all of them; an unreadable answer is left out."""
    out: dict[str, dict[str, Any]] = {}
    for sample in await link.get(key or keys.all_status, timeout=timeout):
        try:
            status = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:
            continue
        if isinstance(status, dict):
            out[f"{status.get('role')}/{status.get('id')}"] = status
    return out


RATE_WINDOW = 2.0
"""Wall seconds the iteration rate is averaged over (iterations come in bursts)."""


class Monitor:
    def __init__(self, link: Link, keys: Keys, design: Design, wire: Wire) -> None:
        self.link, self.keys, self.design, self.wire = link, keys, design, wire
        self.truth: dict[int, np.ndarray] = {}
        self.estimates: dict[int, tuple[int, np.ndarray]] = {}
        self.alive: dict[str, bool] = {}
        self.status: dict[str, dict[str, Any]] = {}
        self.previous: dict[str, collections.deque[tuple[float, int]]] = {}
        self.rates: dict[str, float] = {}
        self.t = 0.0
        self.ended = False
        self.graph_version: int | None = None
        self.events: list[str] = []
        self.started = time.monotonic()
        self.settled = False
        """Whether every live member has been heard of (an agent without a token is dead)."""

    def attach(self) -> None:
        keys, link = self.keys, self.link
        link.subscribe(keys.truth, self._on_truth)
        link.subscribe(keys.estimates, self._on_estimate)
        link.subscribe(keys.clock, self._on_clock)
        link.subscribe(keys.graph, self._on_graph)
        link.subscribe(keys.fault, self._on_fault)
        link.watch_liveliness(keys.all_alive, self._on_alive)

    def _on_fault(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(Rejected):
            body = codec.decode(sample.payload.to_bytes(), "fault", self.keys.swarm, "launcher/0")
            self.events.append(
                f"{body.get('action')} at t = {body['t']:.4g} s: {body.get('detail')}"
            )

    def _on_truth(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(Rejected):
            truth = self.wire.read_truth(sample.payload.to_bytes())
            if truth.k % self.design.event_samples == 0:
                self.truth[truth.k] = truth.x

    def _on_estimate(self, sample: zenoh.Sample) -> None:
        chunks = self.keys.parse(str(sample.key_expr)) or ()
        if len(chunks) == 3 and chunks[1].isdigit() and 1 <= int(chunks[1]) <= self.design.m:
            with contextlib.suppress(Rejected):
                est = self.wire.read_estimate(int(chunks[1]), sample.payload.to_bytes())
                self.estimates[est.agent] = (est.j, est.x)

    def _on_clock(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(Rejected):
            clock = self.wire.read_clock(sample.payload.to_bytes())
            self.t = max(self.t, clock.t)
            self.ended = self.ended or clock.end

    def _on_graph(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(Rejected):
            update = self.wire.read_graph(sample.payload.to_bytes())
            for v in update.versions:
                if v.reason != "config":
                    self.events.append(f"graph at t = {v.at:.4g} s: {v.reason}")

    def _on_alive(self, key: str, alive: bool) -> None:
        who = member(self.keys.parse(key) or ())
        if who is None or who[0] in ("cli", "launcher"):
            return
        name = f"{who[0]}/{who[1]}"
        last = self.estimates.get(who[1], (0, None))[0] if who[0] == "agent" else 0
        done = self.ended or last >= self.design.events  # leaving after its work is no event
        if name in self.alive and self.alive[name] != alive and not done:
            self.events.append(f"{name} {'is back' if alive else 'left'} at t = {self.t:.4g} s")
        self.alive[name] = alive

    async def poll(self, timeout: float = 0.5) -> None:
        """Refresh every process's status (one query to all of them)."""
        now = time.monotonic()
        for name, status in (await statuses(self.link, self.keys, timeout)).items():
            self.status[name] = status
            done = int(status.get("counts", {}).get("iterations", 0))
            seen = self.previous.setdefault(name, collections.deque())
            seen.append((now, done))
            while len(seen) > 2 and now - seen[1][0] >= RATE_WINDOW:
                seen.popleft()
            t0, d0 = seen[0]
            if now - t0 >= RATE_WINDOW / 2 and done >= d0:  # a restarted agent counts anew
                self.rates[name] = (done - d0) / (now - t0)
            elif done < d0:
                seen.clear()
                seen.append((now, done))

    def error(self, agent: int) -> tuple[int, float] | None:
        """``(j, |x_i(t_j) - x(t_j)| / |x(t_j)|)`` for the agent's latest estimate with known truth."""
        latest = self.estimates.get(agent)
        if latest is None:
            return None
        j, x_hat = latest
        x = self.truth.get(j * self.design.event_samples)
        if x is None:
            return None
        return j, float(np.linalg.norm(x_hat - x) / max(np.linalg.norm(x), 1e-300))

    def render(self, title: str) -> Table:
        d = self.design
        table = Table(
            title=title, title_justify="left", caption=self._caption(), caption_justify="left"
        )
        for col in (
            "agent",
            "state",
            "event",
            "rel. error",
            "iter/s",
            "late",
            "missing",
            "rejected",
        ):
            table.add_column(col, justify="right" if col not in ("agent", "state") else "left")
        for a in d.agents:
            name = f"agent/{a.id}"
            alive = self.alive.get(name)
            status = self.status.get(name, {}) if alive else {}
            known = alive is not None or self.settled
            state = Text("alive", "green") if alive else Text("dead" if known else "-", "red")
            err = self.error(a.id)
            if status.get("finished") or (err is not None and err[0] >= d.events):
                state = Text("done", "cyan")
            rejected = sum(status.get("rejected", {}).values()) if status else 0
            table.add_row(
                str(a.id),
                state,
                str(err[0]) if err else "-",
                f"{err[1]:.2e}" if err else "-",
                f"{self.rates.get(name, 0.0):.0f}" if alive else "-",
                str(status.get("late", "-")),
                str(status.get("missing", "-")),
                str(rejected) if status else "-",
            )
        return table

    def _state_of(self, name: str, up: bool) -> str:
        if not up:
            return "done" if self.ended else "DOWN"
        status = self.status.get(name, {})
        if status.get("degraded"):
            return f"DEGRADED ({status.get('unwritten', '?')} rows not written)"
        return "up"

    def _caption(self) -> str:
        others = ", ".join(
            f"{name} {self._state_of(name, up)}"
            for name, up in sorted(self.alive.items())
            if not name.startswith("agent")
        )
        topo = self.status.get("topology/0", {})
        version = topo.get("graph_version")
        lines = [
            f"t = {self.t:.3f} s of {self.design.duration:g} s | graph version {version} | {others}"
        ]
        lines += self.events[-4:]
        return "\n".join(lines)


async def refresh(monitor: Monitor, period: float, stop: asyncio.Event) -> None:
    while not stop.is_set():
        await monitor.poll()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), period)
