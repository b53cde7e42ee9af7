"""Fault schedules drawn from a seed: what ``hobs soak`` does to one run, and when.

A schedule is a few *episodes* (an agent killed and started again, a pause, a partition
healed, the plant, recorder, topology controller or a router killed and restarted, a
topology command and the one that undoes it, a deployment's host cut off and its link
restored) in a window of simulated time, plus, at
times, injected network faults on some links. Each act of an episode is done one of two
ways, drawn too: as a scripted ``[[faults]]`` entry of the run's config (``by = "script"``)
or as an operator's command sent while the run goes on (``by = "operator"``: ``hobs swarm
kill|restart|pause|resume``, ``hobs topology ...``), when the run's simulated time reaches
the act's ``at``.

Drawing never takes away more than the config can lose at once (``hobs check``: the agents
away at any moment, dead, paused past the lease, listening after a restart or out of the
graph, must leave the others jointly observable and strongly connected), unless asked
(``beyond``). A schedule is the same on every machine: it is drawn with Python's
``random.Random(seed).random()`` only, whose sequence Python keeps from version to version.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from hobs.core import graph as graphs
from hobs.core.design import Design
from hobs.core.resilience import check_loss
from hobs.node.session import LEASE_MS

KINDS = (
    "agent",
    "pause",
    "partition",
    "plant",
    "recorder",
    "topology",
    "router",
    "command",
    "cut",
    "network",
)
"""What ``--faults`` may name. ``router`` needs a swarm laid out as a hub (or deployed),
``cut`` a realtime run of a deployment with agents on namespace hosts."""
LEASE = LEASE_MS / 1000
OPERATOR_LATE = 40.0
"""Simulated seconds a lockstep run is made longer for each operator's step: a command
lands when it lands, and one after the other: the operator sends a step when the
recording (which lags a lockstep run) reaches its time, and the next once it is done.
Measured on resilient4: each landed 15-22 s of the run's time after the recording said
its time had come, so that the last of two landed 50 s after it was due."""
OPERATOR_LATE_WALL = 2.0
"""Wall seconds a realtime run is made longer for each operator's step (times the speed):
a command takes a second or two to land (measured: the last fault undone up to 1.5 s of
the run's time after it was due at speed 2)."""
CONVERGED = 1e-6
"""The relative error every agent must be below once the schedule is over (``converges``)."""


class Dice:
    """Draws from ``random.Random(seed).random()`` alone (see the module docstring)."""

    def __init__(self, seed: int) -> None:
        self._random = random.Random(seed)

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self._random.random()

    def below(self, n: int) -> int:
        return min(int(self._random.random() * n), n - 1)

    def choice(self, items: Sequence):
        return items[self.below(len(items))]

    def chance(self, p: float) -> bool:
        return self._random.random() < p

    def subset(self, items: Sequence, k: int) -> list:
        """``k`` of ``items``, in their order."""
        pool = list(items)
        chosen = [pool.pop(self.below(len(pool))) for _ in range(min(k, len(pool)))]
        return sorted(chosen, key=list(items).index)


@dataclass(frozen=True)
class Step:
    """One act on the run: ``action`` on ``target`` at simulated time ``at``.

    ``action``: ``kill``, ``restart``, ``stop``, ``cont``, ``partition`` (``groups``),
    ``heal``, ``cut``, ``restore`` (a host's link), or a topology command ``set``
    (``neighbors``), ``remove``, ``add`` (taking effect at ``effective``, None: the
    controller's default); ``target``: ``agent/<i>``, ``plant/0``, ``topology/0``,
    ``recorder/0``, ``router/<n>``, ``host/<name>``, ``network`` or ``graph``."""

    at: float
    action: str
    target: str
    by: str
    """``script`` (a ``[[faults]]`` entry) or ``operator`` (a command while it runs)."""
    groups: tuple[tuple[int, ...], ...] | None = None
    neighbors: tuple[int, ...] | None = None
    effective: float | None = None

    def describe(self) -> str:
        if self.action == "partition":
            assert self.groups is not None
            return "partition " + " | ".join(",".join(map(str, g)) for g in self.groups)
        if self.action == "heal":
            return "heal the partition"
        if self.action in ("cut", "restore"):
            return f"{self.action} the link of {self.target}"
        if self.action in ("set", "remove", "add"):
            agent = self.target.split("/")[1]
            what = f"topology {self.action} {agent}"
            if self.neighbors is not None:
                what += f" --neighbors {','.join(map(str, self.neighbors))}"
            return what + (f" --at {self.effective:g}" if self.effective is not None else "")
        return f"{self.action} {self.target}"


@dataclass(frozen=True)
class Episode:
    """A fault and what undoes it: its steps, and the agents it takes away meanwhile."""

    kind: str
    steps: tuple[Step, ...]
    start: float
    end: float
    """When the last step undoes it (simulated seconds)."""
    away: frozenset[int] = frozenset()
    away_until: float = 0.0
    """The agents it takes away, from ``start`` to ``away_until``."""


@dataclass(frozen=True)
class Schedule:
    """A seed's schedule for one run."""

    seed: int
    mode: str
    duration: float
    """The run's length: the window, then time to converge (``recovery``)."""
    episodes: tuple[Episode, ...]
    network: dict[str, object] = field(default_factory=dict)
    """Injected network faults (``[network]``), empty for none."""
    beyond: bool = False
    """Drawn without regard to what the config can lose at once: the run must say so."""

    @property
    def steps(self) -> list[Step]:
        return sorted((s for e in self.episodes for s in e.steps), key=lambda s: s.at)

    @property
    def undone(self) -> float:
        """When the last fault is undone (0: none)."""
        return max((e.end for e in self.episodes), default=0.0)


def recovery(design: Design) -> float:
    """Simulated seconds from the last fault undone until every agent is below
    ``CONVERGED``: an agent started again listens for ``rejoin_listen`` before it sends
    (its local observer converging meanwhile), the slowest local observer then needs
    ``ln(1 / CONVERGED) / rate`` to shrink an error of the state's size, and two event
    periods let the last events carry it to every estimate."""
    listen = max(design.rejoin_listen, default=0.0)
    slowest = min(a.rate for a in design.agents)
    return listen + math.log(1 / CONVERGED) / slowest + 2 * design.T


def draw(
    design: Design,
    seed: int,
    mode: str,
    kinds: Sequence[str] = KINDS,
    *,
    routers: int = 0,
    hosts: Sequence[tuple[str, tuple[int, ...]]] = (),
    beyond: bool = False,
    speed: float = 1.0,
    by: str = "both",
    window: float = 12.0,
    episodes: tuple[int, int] = (2, 5),
) -> Schedule:
    """The schedule of ``seed`` for ``design`` in ``mode`` (realtime at ``speed``): between
    ``episodes[0]`` and ``episodes[1]`` episodes of the ``kinds`` named (``router`` only
    with ``routers``, ``cut`` only with ``hosts``: the namespace hosts that may be cut off,
    each with the agents on it), starting in ``[2 T, 2 T + window]`` simulated seconds, and
    a run long enough to converge after the last (``recovery``)."""
    dice = Dice(seed)
    start = 2 * design.T
    usable = [
        k for k in kinds if k != "network" and (k != "router" or routers) and (k != "cut" or hosts)
    ]
    drawn: list[Episode] = []
    count = episodes[0] + dice.below(episodes[1] - episodes[0] + 1)
    for _ in range(count * 4):  # redraw what the config cannot lose, a bounded number of times
        if len(drawn) >= count or not usable:
            break
        kind = dice.choice(usable)
        at = round(dice.uniform(start, start + window), 2)
        episode = _episode(dice, design, kind, at, mode, routers, speed, by, hosts)
        if episode is None:
            continue
        if not beyond and not _survivable(design, [*drawn, episode]):
            continue
        if any(_clash(episode, e) for e in drawn):
            continue
        drawn.append(episode)
    network: dict[str, object] = {}
    if "network" in kinds and dice.chance(0.5):
        network = _network(dice, design, mode)
    end = max((e.end for e in drawn), default=start)
    late = sum(s.by == "operator" for e in drawn for s in e.steps)
    late *= OPERATOR_LATE if mode == "lockstep" else OPERATOR_LATE_WALL * speed
    duration = math.ceil((end + late + recovery(design)) / design.T) * design.T
    return Schedule(
        seed, mode, duration, tuple(sorted(drawn, key=lambda e: e.start)), network, beyond
    )


def _by(dice: Dice, by: str) -> str:
    """``script`` or ``operator``, drawn; ``by`` other than ``both`` forces it (the draw is
    made all the same, so that a seed's faults are the same whoever does them)."""
    drawn = "operator" if dice.chance(0.5) else "script"
    return drawn if by == "both" else by


def _episode(
    dice: Dice,
    design: Design,
    kind: str,
    at: float,
    mode: str,
    routers: int,
    speed: float,
    by: str,
    hosts: Sequence[tuple[str, tuple[int, ...]]] = (),
) -> Episode | None:
    m = design.m
    agent = 1 + dice.below(m)
    name = f"agent/{agent}"
    who = _by(dice, by)  # one way for every step of an episode: a lockstep run is fast, and
    # an operator's kill that lands after its scripted restart would leave the member dead
    listen = design.rejoin_listen[agent - 1] if design.rejoin_listen else 0.0
    if kind == "agent":
        back = round(at + dice.uniform(0.5, 4.0), 2)
        if dice.chance(0.3):  # a restart alone: kill and start again at once
            steps = (Step(at, "restart", name, who),)
            back = at
        else:
            steps = (
                Step(at, "kill", name, who),
                Step(back, "restart", name, who),
            )
        return Episode(kind, steps, at, back, frozenset({agent}), back + listen + 2 * design.T)
    if kind == "pause":
        # a pause is of wall seconds, shorter or longer than the lease: in realtime a short
        # one is waited out, a long one is a death and a return; in lockstep the run stops
        # for either until the lease counts it dead, and the thaw comes at a simulated time
        long = mode == "lockstep" or dice.chance(0.5)
        seconds = dice.uniform(1.5, 4.0) * LEASE if long else dice.uniform(0.1, 0.5) * LEASE
        back = round(at + seconds * (speed if mode == "realtime" else 1.0), 2)
        steps = (Step(at, "stop", name, who), Step(back, "cont", name, who))
        away = frozenset({agent}) if long else frozenset()
        return Episode(kind, steps, at, back, away, back + listen + 2 * design.T if long else at)
    if kind == "partition":
        if m < 2:
            return None
        members = list(range(1, m + 1))
        first = dice.subset(members, 1 + dice.below(m - 1))
        groups = (tuple(first), tuple(a for a in members if a not in first))
        heal = round(at + dice.uniform(1.0, 4.0), 2)
        steps = (
            Step(at, "partition", "network", "script", groups=groups),
            Step(heal, "heal", "network", "script"),
        )
        return Episode(kind, steps, at, heal)
    if kind in ("plant", "recorder", "topology", "router"):
        target = f"router/{dice.below(routers)}" if kind == "router" else f"{kind}/0"
        if kind in ("recorder", "topology") and dice.chance(0.4):
            return Episode(kind, (Step(at, "restart", target, who),), at, at)
        back = round(at + dice.uniform(0.5, 3.0), 2)
        steps = (Step(at, "kill", target, who), Step(back, "restart", target, who))
        return Episode(kind, steps, at, back)
    if kind == "command":
        # sent when the run reaches ``at``, taking effect at the controller's next window;
        # the undo is sent once the change has had time to act
        undo = round(at + dice.uniform(2.0, 5.0) * design.T, 2)
        by = who
        if dice.chance(0.5):
            steps = (Step(at, "remove", name, by), Step(undo, "add", name, by))
            return Episode(kind, steps, at, undo, frozenset({agent}), undo + 4 * design.T)
        # a set: the agent hears a random part of the others (refused if that breaks
        # strong connectivity: the soak sends refused commands too), then its config's list
        others = [a for a in range(1, m + 1) if a != agent]
        heard = tuple(sorted({agent, *dice.subset(others, dice.below(len(others) + 1))}))
        base = tuple(graphs.neighbor_lists(design.graph.at(undo))[agent - 1])
        steps = (
            Step(at, "set", name, by, neighbors=heard),
            Step(undo, "set", name, by, neighbors=base),
        )
        return Episode(kind, steps, at, undo + 4 * design.T)
    if kind == "cut":
        # a pulled cable, from the launcher's side: scripted only (no hobs command pulls
        # one); its agents are away until their link is back and they have listened
        host, agents = hosts[dice.below(len(hosts))]
        back = round(at + dice.uniform(1.0, 4.0), 2)
        target = f"host/{host}"
        steps = (Step(at, "cut", target, "script"), Step(back, "restore", target, "script"))
        listen = (
            max((design.rejoin_listen[a - 1] for a in agents), default=0.0)
            if (design.rejoin_listen)
            else 0.0
        )
        return Episode(kind, steps, at, back, frozenset(agents), back + listen + 2 * design.T)
    raise ValueError(f"unknown fault kind {kind!r}")


def _network(dice: Dice, design: Design, mode: str) -> dict[str, object]:
    """Faults on one or two links, each of one kind: drop, delay, duplicate or reorder. In
    lockstep a dropped ``z`` is fetched after 0.4 s (its iteration waits for it), so drops
    there are of 1 to 5%: 27% made a 110 s run take six minutes."""
    links = []
    for _ in range(1 + dice.below(2)):
        sender = dice.below(design.m + 1)  # 0 is the plant
        receiver = 1 + dice.below(design.m)
        if sender == receiver:
            continue
        what = dice.choice(("drop", "delay", "duplicate", "reorder"))
        if what == "delay":
            value = round(dice.uniform(0.001, 0.01), 4)
        elif what == "drop" and mode == "lockstep":
            value = round(dice.uniform(0.01, 0.05), 3)
        else:
            value = round(dice.uniform(0.05, 0.3), 3)
        links.append({"from": sender, "to": receiver, what: value})
    return {"seed": dice.below(1_000_000), "links": links} if links else {}


def _survivable(design: Design, episodes: list[Episode]) -> bool:
    """Whether at every moment the agents away leave a swarm that can estimate x."""
    moments = sorted({e.start for e in episodes if e.away})
    for t in moments:
        away = set().union(*(e.away for e in episodes if e.away and e.start <= t <= e.away_until))
        if len(away) >= design.m or not check_loss(design, away, certify=False).survivable:
            return False
    return True


def _clash(a: Episode, b: Episode) -> bool:
    """Two episodes on the same member, or two partitions, overlapping in time: the second
    would act on what the first left (a restart of a member the first has killed)."""
    targets = {s.target for s in a.steps} & {s.target for s in b.steps}
    return bool(targets) and a.start <= b.end + 1.0 and b.start <= a.end + 1.0


def with_times(schedule: Schedule, done: dict[int, tuple[float, float | None] | None]) -> Schedule:
    """``schedule`` with every step a script, the ones in ``done`` (the index of a step in
    ``schedule.steps`` -> when it was done, and when it took effect for a topology
    command; None: it was not done, and is left out) at those times, each episode moved
    with its steps: the schedule as it happened, for a reproduction and for judging when
    it was over."""
    index = {id(s): k for k, s in enumerate(schedule.steps)}
    episodes = []
    for e in schedule.episodes:
        steps = []
        for s in e.steps:
            when = done.get(index[id(s)], (s.at, s.effective))
            if when is not None:
                steps.append(replace(s, by="script", at=round(when[0], 3), effective=when[1]))
        if not steps:
            continue
        last = max(s.at for s in e.steps)
        now_first, now_last = min(s.at for s in steps), max(s.at for s in steps)
        episodes.append(
            replace(
                e,
                steps=tuple(steps),
                start=now_first,
                end=max(e.end + now_last - last, now_last),
                away_until=e.away_until + now_last - last if e.away else e.away_until,
            )
        )
    return replace(schedule, episodes=tuple(sorted(episodes, key=lambda e: e.start)))
