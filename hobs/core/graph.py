"""Neighbour graphs N(t): adjacency, flocking matrices, strong connectivity and schedules.

An adjacency here is a boolean ``(m, m)`` array ``adj`` with ``adj[i, j]`` true when
agent ``j + 1`` is a neighbour of agent ``i + 1`` (the paper's arc from ``j`` to ``i``:
information flows from ``j`` to ``i``). Every agent is its own neighbour, so the
diagonal is always true ("self-arced").

A schedule maps a time to a *version*: a piece of the piecewise-constant graph.
Version ``v`` takes effect at ``start(v)``; the graph at time ``t`` is that of the last
version with ``start(v) <= t``. The simulator, the agents and the topology controller
all look graphs up through these classes, so they agree even at switching instants.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

Adjacency = np.ndarray


def from_neighbor_lists(neighbors: Sequence[Sequence[int]], m: int) -> Adjacency:
    """The adjacency of the lists ``N_1 .. N_m`` (labels from 1), each agent added to its own."""
    adj = np.eye(m, dtype=bool)
    for i, labels in enumerate(neighbors):
        for j in labels:
            adj[i, j - 1] = True
    return adj


def neighbor_lists(adj: Adjacency) -> list[list[int]]:
    """``N_1 .. N_m`` as sorted label lists (from 1), each including the agent itself."""
    return [[int(j) + 1 for j in np.flatnonzero(row)] for row in adj]


def flocking_matrix(adj: Adjacency) -> np.ndarray:
    """The paper's ``F = D^-1 A'``: row ``i`` averages over ``N_i`` with weights ``1/m_i``."""
    a = adj.astype(float)
    return a / a.sum(axis=1, keepdims=True)


def is_strongly_connected(adj: Adjacency) -> bool:
    """Whether information from every agent reaches every other agent."""
    from scipy.sparse.csgraph import connected_components

    count, _ = connected_components(adj.T.astype(np.int8), directed=True, connection="strong")
    return count == 1


def unreachable(adj: Adjacency, labels: Sequence[int] | None = None) -> dict[int, list[int]]:
    """For each source, the agents its information never reaches (by ``labels``, default 1..m)."""
    from scipy.sparse.csgraph import breadth_first_order

    m = adj.shape[0]
    labels = list(range(1, m + 1)) if labels is None else list(labels)
    flow = adj.T.astype(np.int8)
    result: dict[int, list[int]] = {}
    for j in range(m):
        reached = set(breadth_first_order(flow, j, directed=True, return_predecessors=False))
        missing = [labels[i] for i in range(m) if i not in reached]
        if missing:
            result[labels[j]] = missing
    return result


def describe_unreachable(
    adj: Adjacency, limit: int = 3, labels: Sequence[int] | None = None, verb: str = "never reaches"
) -> str:
    """One phrase naming which agents cannot reach which, for error messages."""
    gaps = unreachable(adj, labels)
    parts = []
    for source, targets in list(gaps.items())[:limit]:
        noun = "agent" if len(targets) == 1 else "agents"
        parts.append(
            f"information from agent {source} {verb} {noun} " + ", ".join(str(t) for t in targets)
        )
    more = len(gaps) - limit
    text = "; ".join(parts)
    return text + (f" (and from {more} other agent{'s' if more > 1 else ''})" if more > 0 else "")


def random_strongly_connected(
    m: int, arc_probability: float, rng: np.random.Generator
) -> Adjacency:
    """A random spanning cycle plus independent random arcs: strongly connected by construction."""
    adj = rng.random((m, m)) < arc_probability
    order = rng.permutation(m)
    adj[order[(np.arange(m) + 1) % m], order] = True
    np.fill_diagonal(adj, True)
    return adj


class GraphSchedule:
    """A piecewise-constant neighbour graph N(t). Subclasses define versions."""

    m: int

    def version_at(self, t: float) -> int:
        raise NotImplementedError

    def start(self, version: int) -> float:
        raise NotImplementedError

    def graph(self, version: int) -> Adjacency:
        raise NotImplementedError

    def at(self, t: float) -> Adjacency:
        """N(t)."""
        return self.graph(self.version_at(t))

    def versions(self, t0: float, t1: float) -> range:
        """Every version in force at some time of ``[t0, t1]``."""
        return range(self.version_at(t0), self.version_at(t1) + 1)

    @property
    def is_fixed(self) -> bool:
        return False

    @property
    def settles_at(self) -> float | None:
        """The time from which the graph no longer changes (None: it never settles)."""
        return None

    def among(self, version: int, absent: set[int]) -> Adjacency:
        """Version ``version`` with the ``absent`` agents (labels) taken out: they neither
        hear nor are heard (each stays its own neighbour)."""
        adj = self.graph(version)
        if not absent:
            return adj
        adj = adj.copy()
        out = [a - 1 for a in absent]
        adj[out, :] = False
        adj[:, out] = False
        np.fill_diagonal(adj, True)
        return adj


class FixedGraph(GraphSchedule):
    """One graph for all time (``graph.neighbors``)."""

    def __init__(self, adj: Adjacency) -> None:
        self.m = adj.shape[0]
        self._adj = adj.copy()
        self._adj.setflags(write=False)

    def version_at(self, t: float) -> int:
        return 0

    def start(self, version: int) -> float:
        return 0.0

    def graph(self, version: int) -> Adjacency:
        return self._adj

    @property
    def is_fixed(self) -> bool:
        return True

    @property
    def settles_at(self) -> float | None:
        return 0.0


class PiecewiseGraph(GraphSchedule):
    """``graph.schedule``: graph ``k`` from ``starts[k]`` on; ``starts[0]`` is 0."""

    def __init__(self, starts: Sequence[float], graphs: Sequence[Adjacency]) -> None:
        self.m = graphs[0].shape[0]
        self._starts = [float(s) for s in starts]
        self._graphs = [g.copy() for g in graphs]
        for g in self._graphs:
            g.setflags(write=False)

    def version_at(self, t: float) -> int:
        return max(bisect.bisect_right(self._starts, t) - 1, 0)

    def start(self, version: int) -> float:
        return self._starts[version]

    def graph(self, version: int) -> Adjacency:
        return self._graphs[min(version, len(self._graphs) - 1)]

    @property
    def last_version(self) -> int:
        return len(self._starts) - 1

    @property
    def settles_at(self) -> float | None:
        return self._starts[-1]


class RandomGraph(GraphSchedule):
    """``graph.random``: a fresh random strongly connected graph every ``switch_every`` seconds.

    Version ``g`` starts at ``g * switch_every`` and is drawn from a generator seeded
    with ``(seed, g)``, so any process can rebuild any version without the others.
    """

    def __init__(self, m: int, seed: int, switch_every: float, arc_probability: float) -> None:
        self.m = m
        self.seed = seed
        self.switch_every = float(switch_every)
        self.arc_probability = float(arc_probability)
        self._cached = lru_cache(maxsize=256)(self._draw)

    def version_at(self, t: float) -> int:
        g = max(math.floor(t / self.switch_every), 0)
        while g > 0 and self.start(g) > t:
            g -= 1
        while self.start(g + 1) <= t:
            g += 1
        return g

    def start(self, version: int) -> float:
        return version * self.switch_every

    def graph(self, version: int) -> Adjacency:
        return self._cached(version)

    def _draw(self, version: int) -> Adjacency:
        rng = np.random.default_rng([self.seed, version])
        adj = random_strongly_connected(self.m, self.arc_probability, rng)
        adj.setflags(write=False)
        return adj

    def among(self, version: int, absent: set[int]) -> Adjacency:
        """Drawn among the present agents only, so it stays strongly connected."""
        if not absent:
            return self.graph(version)
        present = [i for i in range(self.m) if i + 1 not in absent]
        rng = np.random.default_rng([self.seed, version, *sorted(absent)])
        adj = np.eye(self.m, dtype=bool)
        adj[np.ix_(present, present)] = random_strongly_connected(
            len(present), self.arc_probability, rng
        )
        return adj


class Without(GraphSchedule):
    """A schedule with some agents gone, on the remaining ones (relabelled in order)."""

    def __init__(self, base: GraphSchedule, absent: set[int]) -> None:
        self.base = base
        self.absent = set(absent)
        self.present = [i for i in range(base.m) if i + 1 not in self.absent]
        self.m = len(self.present)

    def version_at(self, t: float) -> int:
        return self.base.version_at(t)

    def start(self, version: int) -> float:
        return self.base.start(version)

    def graph(self, version: int) -> Adjacency:
        return self.base.among(version, self.absent)[np.ix_(self.present, self.present)]

    @property
    def is_fixed(self) -> bool:
        return self.base.is_fixed

    @property
    def settles_at(self) -> float | None:
        return self.base.settles_at
