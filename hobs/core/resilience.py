"""Which agents a swarm can lose (the paper's concluding remarks, made a check).

After losing agents, the rest can still estimate the whole state if they are jointly
observable and their graph (the config's graphs without the lost agents, as the topology
controller would make them) stays strongly connected; their certified contraction says
how fast. ``hobs check`` reports this per agent (and per pair); the topology controller
uses it when an agent dies.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from hobs.core import linalg
from hobs.core.design import Design, format_direction
from hobs.core.graph import Without, describe_unreachable, is_strongly_connected

SCHEDULE_CHECK_LIMIT = 5_000
"""Most graph versions a loss is checked against."""


@dataclass(frozen=True)
class Loss:
    """What losing ``lost`` leaves: can the others still estimate x, and how fast."""

    lost: tuple[int, ...]
    jointly_observable: bool
    hidden: tuple[str, ...]
    """Directions of x no remaining agent sees."""
    strongly_connected: bool
    disconnection: str | None
    contraction: float | None
    certified_rate: float | None

    @property
    def survivable(self) -> bool:
        return self.jointly_observable and self.strongly_connected

    def reason(self) -> str:
        """Why the survivors cannot estimate x (empty when they can)."""
        parts = []
        if not self.jointly_observable:
            parts.append(
                "the others are not jointly observable: no agent sees " + "; ".join(self.hidden)
            )
        if not self.strongly_connected:
            parts.append(f"the others' graph is not strongly connected: {self.disconnection}")
        return "; and ".join(parts)


def without(design: Design, lost: set[int]) -> Design:
    """The design of the agents that remain, on the graphs that remain."""
    keep = tuple(a for a in design.agents if a.id not in lost)
    return design.replace(agents=keep, graph=Without(design.graph, lost))


def hidden_directions(design: Design, members: list[int]) -> list[str]:
    """Directions of x that none of ``members`` observes (formatted), if any."""
    if not members:
        return ["everything"]
    bases = [linalg.observable_basis(design.agents[i - 1].C, design.A) for i in members]
    hidden = linalg.null_basis(np.hstack(bases).T)
    return [format_direction(hidden[:, k]) for k in range(hidden.shape[1])]


def check_loss(design: Design, lost: set[int], certify: bool = True) -> Loss:
    """Whether the swarm survives losing the agents in ``lost``."""
    from hobs.core import theory

    survivors = [a.id for a in design.agents if a.id not in lost]
    hidden = hidden_directions(design, survivors)
    reduced = without(design, lost)
    disconnection = None
    g = reduced.graph
    last = g.version_at(design.duration)
    for version in range(0, min(last, SCHEDULE_CHECK_LIMIT) + 1):
        adj = g.graph(version)
        if not is_strongly_connected(adj):
            disconnection = f"from t = {g.start(version):g} s, " + describe_unreachable(
                adj, labels=survivors
            )
            break
    contraction = rate = None
    if certify and not hidden and disconnection is None and survivors:
        cert = theory.certify(reduced, theory.zeta(design.A))
        contraction, rate = cert.contraction, cert.rate
    return Loss(
        tuple(sorted(lost)),
        not hidden,
        tuple(hidden),
        disconnection is None,
        disconnection,
        contraction,
        rate,
    )


def disconnection_between(
    design: Design, lost: set[int], start: float, end: float
) -> tuple[float, str] | None:
    """When, within ``[start, end]``, the graph without ``lost`` is first not strongly
    connected, and who then cannot reach whom; None if it stays strongly connected.

    ``check_loss`` asks this of the whole run; a run that lost the agents only for a while
    needs it of that while (a changing graph can break without them later, or earlier)."""
    survivors = [a.id for a in design.agents if a.id not in lost]
    g = without(design, lost).graph
    for version in g.versions(start, end)[:SCHEDULE_CHECK_LIMIT]:
        adj = g.graph(version)
        if not is_strongly_connected(adj):
            return max(start, g.start(version)), describe_unreachable(adj, labels=survivors)
    return None


def check(design: Design, size: int = 1) -> list[Loss]:
    """Every loss of ``size`` agents (1: each agent, 2: each pair)."""
    ids = [a.id for a in design.agents]
    return [check_loss(design, set(c)) for c in itertools.combinations(ids, size)]


def critical(losses: list[Loss]) -> list[tuple[int, ...]]:
    return [loss.lost for loss in losses if not loss.survivable]


def rate_text(rate: float | None) -> str:
    return "-" if rate is None or not math.isfinite(rate) else f"{rate:.3g}"
