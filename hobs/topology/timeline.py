"""The graph versions a process knows, and up to when they are final.

The topology controller publishes versions in the order they take effect, each with the
*horizon*: no version taking effect at or before it is still to come. A process may
therefore use ``N(t)`` for any ``t <= horizon``; beyond it the graph could still change.
"""

from __future__ import annotations

import bisect

import numpy as np

from hobs.core.graph import from_neighbor_lists
from hobs.protocol.messages import GraphUpdate, GraphVersion


class Timeline:
    """Graph versions by the time they take effect."""

    def __init__(self, m: int) -> None:
        self.m = m
        self._starts: list[float] = []
        self._versions: list[GraphVersion] = []
        self._ids: set[int] = set()
        self.horizon = -np.inf

    def update(self, update: GraphUpdate) -> list[GraphVersion]:
        """Merge an update; returns the versions that were new."""
        new = []
        for v in update.versions:
            if v.version in self._ids:
                continue
            k = bisect.bisect_right(self._starts, v.at)
            self._starts.insert(k, v.at)
            self._versions.insert(k, v)
            self._ids.add(v.version)
            new.append(v)
        self.horizon = max(self.horizon, update.horizon)
        return new

    def final(self, t: float) -> bool:
        """Whether ``N(t)`` can no longer change."""
        return t <= self.horizon

    def at(self, t: float) -> GraphVersion | None:
        """The version in force at ``t`` (None before the first)."""
        k = bisect.bisect_right(self._starts, t) - 1
        return self._versions[k] if k >= 0 else None

    def neighbors(self, agent: int, t: float) -> list[int] | None:
        v = self.at(t)
        return None if v is None else v.neighbors[agent - 1]

    def adjacency(self, t: float) -> np.ndarray | None:
        v = self.at(t)
        return None if v is None else from_neighbor_lists(v.neighbors, self.m)

    def between(self, t0: float, t1: float) -> list[GraphVersion]:
        """Versions in force at some time of ``[t0, t1]``."""
        lo = max(bisect.bisect_right(self._starts, t0) - 1, 0)
        hi = bisect.bisect_right(self._starts, t1)
        return self._versions[lo:hi]

    def forget_before(self, t: float) -> None:
        """Drop versions superseded before ``t`` (keeps memory bounded on long runs)."""
        k = bisect.bisect_right(self._starts, t) - 1
        if k > 0:
            for v in self._versions[:k]:
                self._ids.discard(v.version)
            del self._starts[:k], self._versions[:k]

    @property
    def latest(self) -> GraphVersion | None:
        return self._versions[-1] if self._versions else None

    def __len__(self) -> int:
        return len(self._versions)
