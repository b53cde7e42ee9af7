"""The topology controller's logic, without I/O: the graph over time and runtime changes.

The graph in force at ``t`` is the config's graph at ``t`` (fixed, schedule or random)
with every accepted change up to ``t`` applied, in the order of the times they take
effect. Changes are ``set`` (replace ``N_i``), ``remove`` (agent ``i`` leaves the graph: it
is in nobody's list and its own is just itself) and ``add`` (it comes back with its
config neighbours). A random config graph is drawn among the agents present, so it
stays strongly connected by construction.

Versions are published ahead of time, up to the *horizon* (the plant's clock plus
``lead``); a change must take effect after the horizon, and is refused, with the reason,
if some graph from then on would not be strongly connected among the present agents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hobs.core import graph as graphs
from hobs.core.design import Design
from hobs.protocol.control import Command
from hobs.protocol.messages import GraphUpdate, GraphVersion

CHECK_LIMIT = 20_000
"""Most future config versions a change is checked against."""


@dataclass(frozen=True)
class Change:
    at: float
    seq: int
    op: str
    agent: int
    neighbors: tuple[int, ...] | None = None

    def describe(self) -> str:
        if self.op == "set":
            return f"set N_{self.agent} = {list(self.neighbors)}"
        return f"{self.op} agent {self.agent}"


class Refused(Exception):
    """A change the controller will not make; the message says why."""


class Controller:
    def __init__(self, design: Design, lead: float | None = None) -> None:
        self.design = design
        self.m = design.m
        self.lead = 2 * design.T if lead is None else lead
        self.changes: list[Change] = []
        self.horizon = -math.inf
        self.versions: list[GraphVersion] = []
        self._last: tuple | None = None

    # -- the graph -----------------------------------------------------------------------
    def state(
        self, t: float, changes: list[Change] | None = None
    ) -> tuple[list[list[int]], list[int]]:
        """``(N_1..N_m, absent)`` in force at ``t``."""
        absent: set[int] = set()
        sets: dict[int, tuple[int, ...]] = {}
        for c in sorted(self.changes if changes is None else changes, key=lambda c: (c.at, c.seq)):
            if c.at > t:
                break
            if c.op == "remove":
                absent.add(c.agent)
                sets.pop(c.agent, None)
            elif c.op == "add":
                absent.discard(c.agent)
                sets.pop(c.agent, None)
            else:
                sets[c.agent] = c.neighbors
        base = graphs.neighbor_lists(self._base(t, absent))
        lists = []
        for i in range(1, self.m + 1):
            if i in absent:
                lists.append([i])
                continue
            chosen = sets.get(i, base[i - 1])
            lists.append(sorted({i, *(s for s in chosen if s not in absent)}))
        return lists, sorted(absent)

    def _base(self, t: float, absent: set[int]) -> np.ndarray:
        g = self.design.graph
        return g.among(g.version_at(t), absent)

    def change_points(
        self, t0: float, t1: float, changes: list[Change] | None = None
    ) -> list[float]:
        """Times in ``(t0, t1]`` where the graph may change (``[0, t1]`` when ``t0 < 0``)."""
        g = self.design.graph
        points = {c.at for c in (self.changes if changes is None else changes) if t0 < c.at <= t1}
        if t0 < 0:
            points.add(0.0)
        first = g.version_at(max(t0, 0.0))
        last = g.version_at(t1)
        for v in range(first, min(last, first + CHECK_LIMIT) + 1):
            start = g.start(v)
            if t0 < start <= t1:
                points.add(start)
        return sorted(points)

    def take_up(self, versions: list[GraphVersion], changes: list[Change], horizon: float) -> None:
        """Go on from a predecessor's history (``hobs.topology.journal``): the versions it
        published, the changes it accepted and its horizon."""
        self.versions = sorted(versions, key=lambda v: v.version)
        self.changes = sorted(changes, key=lambda c: c.seq)
        self.horizon = max(self.horizon, horizon)
        if self.versions:
            latest = max(self.versions, key=lambda v: (v.at, v.version))
            self._last = (latest.neighbors, list(latest.absent))

    # -- publishing ----------------------------------------------------------------------
    def advance(self, now: float) -> GraphUpdate | None:
        """The versions up to ``now + lead`` not yet published, and the new horizon."""
        horizon = min(now + self.lead, self.design.duration + self.lead)
        if horizon <= self.horizon:
            return None
        new = []
        for t in self.change_points(self.horizon, horizon):
            lists, absent = self.state(t)
            if self._last == (lists, absent):
                continue
            self._last = (lists, absent)
            reason = ", ".join(c.describe() for c in self.changes if c.at == t) or "config"
            version = GraphVersion(len(self.versions) + 1, t, lists, absent, reason)
            self.versions.append(version)
            new.append(version)
        self.horizon = horizon
        return GraphUpdate(new, horizon)

    def snapshot(self, since: float) -> GraphUpdate:
        """Every published version in force at or after ``since``, for a process that joins late."""
        keep = [
            v
            for k, v in enumerate(self.versions)
            if k + 1 == len(self.versions) or self.versions[k + 1].at > since
        ]
        return GraphUpdate(keep, self.horizon)

    # -- runtime changes -----------------------------------------------------------------
    def default_time(self) -> float:
        """The first iteration window that opens after the horizon."""
        d = self.design
        j = math.floor((self.horizon + d.tau) / d.T) + 1
        return j * d.T - d.tau

    def apply(self, cmd: Command) -> Change:
        """Accept ``cmd`` (returns the change) or raise ``Refused`` saying why."""
        d = self.design
        at = self.default_time() if cmd.at is None else cmd.at
        if at <= self.horizon:
            raise Refused(
                f"too late for t = {at:g} s: the graph is already fixed up to t = {self.horizon:.6g} s"
            )
        if at > d.duration:
            raise Refused(f"t = {at:g} s is after the end of the run ({d.duration:g} s)")
        _, absent = self.state(at)
        if cmd.op == "set":
            if cmd.agent in absent:
                raise Refused(
                    f"agent {cmd.agent} is not in the graph at t = {at:g} s (add it first)"
                )
            neighbors = tuple(sorted({cmd.agent, *(cmd.neighbors or [])}))
            gone = [s for s in neighbors if s in absent]
            if gone:
                raise Refused(
                    f"agent{'s' if len(gone) > 1 else ''} {', '.join(map(str, gone))} "
                    f"not in the graph at t = {at:g} s"
                )
            change = Change(at, len(self.changes), "set", cmd.agent, neighbors)
            if self._changes_nothing(change):
                raise Refused(
                    f"N_{cmd.agent} is {list(neighbors)} from t = {at:g} s already: "
                    "nothing to change"
                )
        elif cmd.op == "remove":
            if cmd.agent in absent:
                raise Refused(f"agent {cmd.agent} is already out of the graph at t = {at:g} s")
            if len(absent) + 1 >= self.m:
                raise Refused("that would leave no agent in the graph")
            change = Change(at, len(self.changes), "remove", cmd.agent)
        else:
            if cmd.agent not in absent:
                raise Refused(f"agent {cmd.agent} is already in the graph at t = {at:g} s")
            change = Change(at, len(self.changes), "add", cmd.agent)
        if not cmd.force:
            self.check([*self.changes, change], at)
        self.changes.append(change)
        return change

    def _changes_nothing(self, change: Change) -> bool:
        """Whether the graph with ``change`` is the graph without it, from its time to the
        end (a set to the list in force, which the base graph does not switch away from)."""
        with_it = [*self.changes, change]
        points = {change.at, *self.change_points(change.at, self.design.duration, with_it)}
        return all(self.state(t, with_it) == self.state(t) for t in sorted(points))

    def check(self, changes: list[Change], start: float) -> None:
        """Raise ``Refused`` if some graph from ``start`` on is not strongly connected."""
        for t in [start, *self.change_points(start, self.design.duration, changes)]:
            lists, absent = self.state(t, changes)
            present = [i for i in range(self.m) if i + 1 not in absent]
            adj = graphs.from_neighbor_lists(lists, self.m)[np.ix_(present, present)]
            if not graphs.is_strongly_connected(adj):
                gaps = graphs.describe_unreachable(
                    adj, limit=1, labels=[i + 1 for i in present], verb="would never reach"
                )
                raise Refused(
                    f"the graph from t = {t:g} s would not be strongly connected: {gaps} (--force to apply anyway)"
                )
