"""An agent's logic without I/O: samples, neighbours' z and graph versions in; z and estimates out.

``AgentNode`` wraps the core's ``AgentEstimator`` with what a process must decide: which
samples to observe (in order, once), when an iteration may run, whose ``z`` goes into the
average, and what to count. The process (``hobs.agent.process``) feeds it from Zenoh and
calls ``on_slot`` on its timer in realtime mode; tests feed it directly.

Modes:

- lockstep: iteration ``k`` of event ``j`` runs as soon as the window's snapshot
  ``w_i(t_j - tau)`` is taken, ``N_i(tau_k)`` is final (or the topology controller is gone),
  and ``z_s(k-1)`` is in from every neighbour in ``N_i(tau_k)`` that is alive.
- membership: an agent waits only for neighbours that are alive and take part in the
  current event. The agents the plant saw alive when it started take part from event 1;
  one that joins later (or comes back after dying) takes part from the event of the first
  ``z`` it sends, which is the ``z(0)`` of the first event it can join.
- realtime: iteration ``k`` belongs to the slot ``[tau_k, tau_{k+1})``. It runs once the slot
  has opened and everything is in, or at the slot's deadline with whatever has arrived: a
  neighbour whose ``z_s(k-1)`` is not in by then is left out of that average (the arc is
  absent for that iteration) and counted missing; if it comes later it is counted late.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from typing import Protocol

import numpy as np

from hobs.core.design import Design
from hobs.core.estimator import AgentEstimator, iteration_time, propagator
from hobs.protocol.messages import GraphUpdate, Z
from hobs.topology.timeline import Timeline

FUTURE_EVENTS = 3
"""z messages more than this many events ahead are rejected as implausible."""
REORDER_BLOCKS = 16
"""Lockstep: blocks of samples held back while an earlier one is still to come."""
BEFORE_START = 64
"""Iterations' worth of z kept before this agent joins (it does not yet know the event)."""


class Outputs(Protocol):
    def publish_z(self, j: int, k: int, t: float, z: np.ndarray) -> None: ...
    def publish_estimate(self, j: int, t: float, x: np.ndarray) -> None: ...
    def listen_to(self, agents: set[int]) -> None: ...


class AgentNode:
    """Agent ``agent``'s estimator and its rules of engagement."""

    def __init__(self, design: Design, agent: int, lockstep: bool, outputs: Outputs) -> None:
        self.design = design
        self.id = agent
        self.lockstep = lockstep
        self.out = outputs
        self.est = AgentEstimator(design.agents[agent - 1], design.expA_tau, design.expA_rest)
        self.timeline = Timeline(design.m)
        self.alive: set[int] = set()
        """Other agents currently alive (liveliness)."""
        self.first_event: dict[int, int] = {}
        """Neighbours' first event: an agent is waited for only from there on."""
        self.joined_at: int | None = None
        """The sample this agent joined at, when it joined a running swarm."""
        self.joined_event = 1
        """Its first event."""
        self.speaks_from = 1
        """The first event whose z this agent sends: a joiner may listen first
        (``rejoin_listen``), so that its fresh error stays out of its neighbours' averages."""
        self.topology_alive = True
        self.next_sample = 0
        self.snapshots: dict[int, np.ndarray] = {}
        self.event = 1
        self.done = 0
        """Iterations of ``event`` completed (0: only ``z(0)`` is known)."""
        self.started = False
        self.finished = False
        self.inbox: dict[tuple[int, int], dict[int, np.ndarray]] = defaultdict(dict)
        self.pending: dict[int, np.ndarray] = {}
        """Lockstep: blocks of samples that came before the ones ahead of them."""
        self.used: dict[tuple[int, int], list[int]] = {}
        """Whose ``z`` each past iteration of this event and the last averaged."""
        self.counts: Counter[str] = Counter()
        self.missing_from: Counter[int] = Counter()
        """Realtime: the ``z`` iterations went without (``counts["missing"]``), by neighbour."""
        self.listening: set[int] = set()
        self.neighbors_used: list[int] = []
        self._neighbor_lists: dict[tuple[int, int], list[int]] = {}
        """``N_i(tau_k)`` by ``(event, k)``, as ``_neighbors`` found it; emptied whenever the
        graph, or whether it may still change, does."""
        self.opened = (0, 0)
        """Realtime: the latest ``(event, iteration)`` whose slot has opened."""
        self.separated: set[int] = set()
        """Agents an injected partition puts out of reach."""
        self.resume_from: tuple[int, int] | None = None
        """After ``afresh``: the sample its local observer is at and the event its estimate
        is of; ``join`` goes on from there."""
        self.roll_call = False
        """Lockstep, after joining: iterations wait until the process has asked every
        neighbour for the ``z(0)`` it sent before this agent was there (``roll_call_done``):
        a neighbour is waited for from its first ``z`` this agent has, so without the roll
        call whom the first iterations wait for would depend on timing."""

    def afresh(self) -> AgentNode:
        """A node that has not started, for an agent the swarm counted dead (it was frozen
        past the lease): it joins the running swarm again like a restarted agent. In
        realtime it goes on from its own estimate and local observer, predicted over what
        it missed (it knows more than an agent that starts from its initial estimate, and
        sends its z at once). In lockstep it starts from its initial estimate: its own
        state after the freeze depends on how much of what was in flight it took before it
        noticed, and lockstep runs must be reproducible. It keeps what is still true: the
        graph, who is alive, whom it listens to, its counts."""
        node = AgentNode(self.design, self.id, self.lockstep, self.out)
        if not self.lockstep:
            node.est = self.est
            node.resume_from = (self.next_sample, self.event - 1)
        node.timeline = self.timeline
        node.alive = set(self.alive)
        node.topology_alive = self.topology_alive
        node.listening = set(self.listening)
        node.separated = set(self.separated)
        node.counts = Counter(self.counts)
        node.counts["rejoins"] += 1
        node.missing_from = Counter(self.missing_from)
        return node

    # -- inputs --------------------------------------------------------------------------
    def start(self, members: list[int] | None = None) -> None:
        """The plant is streaming from sample 0 with ``members`` alive: send ``z_i(0)``
        (``None``, when the first sample came before the first clock: any agent may take
        part, and who is alive is left to liveliness)."""
        if not self.started:
            self.started = True
            for s in members if members is not None else range(1, self.design.m + 1):
                self.first_event.setdefault(s, 1)
                if s != self.id and members is not None:
                    self.alive.add(s)  # the plant saw it alive; its token may reach us later
            self._keep_plausible()
            self._send_initial()
            self._progress()

    def join(self, k: int) -> None:
        """Join a running swarm at sample ``k`` with the initial estimates: the first event
        whose window opens after sample ``k`` is this agent's first. Not one that opens at
        ``k``: its ``w_i(t_j - tau)`` would be ``w_i(0)``, no sample seen, and in lockstep
        the others have already done it (they are at rest at ``k`` only once every event
        whose window opens by ``k`` is done), so a restarted agent would redo it alone."""
        if self.started:
            return
        d = self.design
        self.started = True
        self.joined_at = k
        self.next_sample = k
        self.event = max(1, (k + d.window_samples) // d.event_samples + 1)
        self.joined_event = self.event
        self.done = 0
        if self.resume_from is None:
            listen = d.rejoin_listen[self.id - 1] if d.rejoin_listen else 0.0
            self.speaks_from = self.event + math.ceil(listen / d.T - 1e-9)
            self.est.join(propagator(d.A, self.tau_k(1) - k * d.h))
        else:
            sample, event = self.resume_from
            self.speaks_from = self.event
            self.est.resume(propagator(d.A, self.tau_k(1) - event * d.T), max(0, k - sample))
        self.counts["joined_at_sample"] = k
        self._keep_plausible()
        if self.event > d.events:
            self.finished = True
            return
        self.roll_call = self.lockstep
        self._send_initial()
        self._progress()

    def _keep_plausible(self) -> None:
        """On starting: forget what was kept before of events that are not plausible now."""
        for s, first in self.first_event.items():
            self.first_event[s] = min(first, self.event + FUTURE_EVENTS)
        for key in list(self.inbox):
            if not self.event <= key[0] <= self.event + FUTURE_EVENTS:
                del self.inbox[key]

    def on_samples(self, k0: int, y: np.ndarray) -> None:
        """Samples ``k0 .. k0 + len(y) - 1``: observed once each, in order.

        In lockstep a block that comes before the ones ahead of it (a copy of it overtook
        them) waits for them, up to ``REORDER_BLOCKS`` blocks; in realtime, and past that, the
        gap is predicted over and counted missing (so it is when ``skip_gap`` is called: the
        process does when the node has waited for a while)."""
        if self.lockstep and k0 > self.next_sample:
            self.pending.setdefault(k0, y)
            if len(self.pending) <= REORDER_BLOCKS:
                return
            k0 = min(self.pending)
            y = self.pending.pop(k0)
        self._take_samples(k0, y)
        self._take_pending()

    def skip_gap(self) -> None:
        """Lockstep: stop waiting for samples that did not come; predict over them."""
        if self.pending:
            k0 = min(self.pending)
            self._take_samples(k0, self.pending.pop(k0))
            self._take_pending()

    def _take_pending(self) -> None:
        while self.pending and min(self.pending) <= self.next_sample:
            k = min(self.pending)
            self._take_samples(k, self.pending.pop(k))

    def _take_samples(self, k0: int, y: np.ndarray) -> None:
        end = k0 + y.shape[0]
        if end <= self.next_sample:
            self.counts["samples_stale"] += y.shape[0]
            self.counts["blocks_stale"] += 1
            return
        if k0 > self.next_sample:
            self.counts["samples_missing"] += k0 - self.next_sample
            self._predict_until(k0)
        rows = y[self.next_sample - k0 :]
        last = self.design.events * self.design.event_samples
        for row in rows:
            self._snapshot_if_window()
            if self.next_sample >= last:
                break
            self.est.observe(row)
            self.next_sample += 1
        self._snapshot_if_window()
        self.counts["samples"] += rows.shape[0]
        self._progress()

    def on_z(self, msg: Z) -> None:
        """A neighbour's ``z_s(k)`` of event ``j`` (already validated against its key)."""
        key = (msg.j, msg.k)
        if self.started and msg.j > self.event + FUTURE_EVENTS:
            self.counts["rejected_future"] += 1
            return
        if msg.agent not in self.first_event and msg.agent in self.alive:
            # a newcomer takes part from here; so, to an agent about to join, does a running
            # one. Registered even from a late z: a neighbour that is not waited for would
            # never catch up.
            self.first_event[msg.agent] = msg.j
        if key < (self.event, self.done):
            if self.joined_at is not None and msg.j < self.joined_event:
                self.counts["z_before_join"] += 1  # the neighbours' event before ours: expected
            elif msg.agent in self.used.get(key, ()):
                self.counts["rejected_duplicate"] += 1
            else:
                self.counts["late" if msg.j == self.event else "rejected_stale"] += 1
            return
        box = self.inbox[key]
        if msg.agent in box:
            self.counts["rejected_duplicate"] += 1
            return
        box[msg.agent] = msg.z
        if not self.started and len(self.inbox) > BEFORE_START:
            del self.inbox[min(self.inbox)]
        self.counts["z_received"] += 1
        self._progress()

    def on_graph(self, update: GraphUpdate) -> bool:
        """Merge a graph update; False if it told nothing new (a replay)."""
        horizon = self.timeline.horizon
        if not self.timeline.update(update) and self.timeline.horizon == horizon:
            return False
        self._neighbor_lists.clear()
        self._update_listening()
        self._progress()
        return True

    def on_alive(self, agent: int, alive: bool) -> None:
        if agent == self.id:
            return
        if alive:
            self.alive.add(agent)
            if agent not in self.first_event:  # its z may have come before its token
                held = [j for (j, _), box in self.inbox.items() if agent in box]
                if held and min(held) >= self.event:
                    self.first_event[agent] = min(held)
        else:
            self.alive.discard(agent)
            self.first_event.pop(agent, None)  # if it comes back, it joins anew
        self._progress()

    def _awaited(self, s: int) -> bool:
        """Whether a neighbour's ``z`` is expected in the current event."""
        return s == self.id or (
            s in self.alive
            and s not in self.separated
            and self.first_event.get(s, 1 << 30) <= self.event
        )

    def partition(self, groups: list[list[int]] | None) -> None:
        """An injected network partition (None: healed): agents in other groups are not
        heard, so their arcs are absent; in lockstep they are not waited for."""
        if groups is None:
            self.separated = set()
        else:
            mine = next((set(g) for g in groups if self.id in g), {self.id})
            self.separated = set(range(1, self.design.m + 1)) - mine
        self._progress()

    def on_topology_alive(self, alive: bool) -> None:
        self.topology_alive = alive
        self._neighbor_lists.clear()
        self._progress()

    def on_slot(self, j: int, k: int, deadline: bool = False) -> None:
        """Realtime: the slot of iteration ``k`` of event ``j`` opened, or reached its deadline.

        At the deadline every iteration up to ``(j, k)`` that has not run runs now with what
        has arrived (and missing samples before a window are predicted, counted missing).
        """
        self.opened = max(self.opened, (j, k))
        if deadline:
            while not self.finished and (self.event, self.done + 1) <= (j, k):
                if self.done == 0 and self.event not in self.snapshots:
                    window = self.window_sample
                    self.counts["samples_missing"] += max(0, window - self.next_sample)
                    self._predict_until(window)
                    self._snapshot_if_window()
                self._iterate(self._available(self.done + 1))
        self._progress()

    # -- the estimator -------------------------------------------------------------------
    @property
    def window_sample(self) -> int:
        return self.event * self.design.event_samples - self.design.window_samples

    def tau_k(self, k: int) -> float:
        d = self.design
        return iteration_time(self.event, k, d.T, d.tau, d.q)

    def _snapshot_if_window(self) -> None:
        d = self.design
        k = self.next_sample
        if (k + d.window_samples) % d.event_samples == 0:
            j = (k + d.window_samples) // d.event_samples
            if j >= self.event and j <= d.events and j not in self.snapshots:
                self.snapshots[j] = self.est.w.copy()

    def _predict_until(self, k: int) -> None:
        while self.next_sample < k:
            self._snapshot_if_window()
            self.est.predict_sample()
            self.next_sample += 1

    def _send_initial(self) -> None:
        z0 = self.est.initial_z()
        self.inbox[(self.event, 0)][self.id] = z0
        if self.event >= self.speaks_from:
            self.out.publish_z(self.event, 0, self.tau_k(1), z0)

    def _neighbors(self, k: int) -> list[int] | None:
        """``N_i(tau_k)``, or None while it may still change (lockstep only)."""
        key = (self.event, k)
        known = self._neighbor_lists.get(key)
        if known is not None:
            return known
        t = self.tau_k(k)
        if self.lockstep and self.topology_alive and not self.timeline.final(t):
            return None
        lists = self.timeline.neighbors(self.id, t)
        self._neighbor_lists[key] = known = [self.id] if lists is None else lists
        return known

    def _available(self, k: int) -> list[int]:
        """Realtime: the neighbours of iteration ``k`` whose ``z(k-1)`` is in."""
        neighbors = self._neighbors(k) or [self.id]
        box = self.inbox.get((self.event, k - 1), {})
        have = [s for s in neighbors if s in box and s not in self.separated]
        expected = [s for s in neighbors if s != self.id and self._awaited(s)]
        self.counts["z_awaited"] += len(expected)
        for s in expected:
            if s not in box:
                self.counts["missing"] += 1
                self.missing_from[s] += 1
        return have

    def _ready(self, k: int) -> list[int] | None:
        """Lockstep: the senders iteration ``k`` averages over, once they are all in."""
        if k == 1 and self.event not in self.snapshots:
            return None
        neighbors = self._neighbors(k)
        if neighbors is None:
            return None
        box = self.inbox.get((self.event, k - 1), {})
        missing = [s for s in neighbors if s not in box]
        if missing and any(self._awaited(s) for s in missing):
            return None
        if missing or self.separated:
            return [s for s in neighbors if s in box and s not in self.separated]
        return neighbors

    def expect(self, agent: int, event: int) -> None:
        """A joiner said it sends its z from ``event`` on: wait for it from there (an
        iteration that waited for it, taking its predecessor's z for its first, goes on)."""
        if event >= self.event:
            self.first_event[agent] = event
            self._progress()

    def nudge(self) -> bool:
        """Run what can run now; whether anything did (then whatever made it possible did
        not say so: a missed wake-up, which the process counts and logs)."""
        before = (self.event, self.done)
        self._progress()
        return (self.event, self.done) != before

    def roll_call_done(self) -> None:
        self.roll_call = False
        self._progress()

    def _progress(self) -> None:
        if not self.started or self.roll_call:
            return
        while not self.finished:
            if not self.lockstep and (self.event, self.done + 1) > self.opened:
                return
            senders = self._ready(self.done + 1)
            if senders is None:
                return
            self._iterate(senders)

    def quiescent_at(self) -> int | None:
        """Lockstep: the next sample, once this agent can do nothing more without it: the
        next event's window has not opened yet, and the ``z(0)`` of every neighbour it will
        wait for is in. None while it still has work, or waits for a ``z`` or the graph.
        The launcher carries out a scripted fault only when every agent is quiescent at the
        fault's sample, so that the fault finds the same state in every run."""
        if not self.started or self.finished:
            return self.next_sample
        if self.pending or self.done != 0 or self.event in self.snapshots:
            return None
        neighbors = self._neighbors(1)
        if neighbors is None:
            return None
        box = self.inbox.get((self.event, 0), {})
        if any(s not in box and s != self.id and self._awaited(s) for s in neighbors):
            return None
        return self.next_sample

    def waiting_for(self) -> list[int]:
        """Lockstep: the neighbours whose ``z`` the next iteration still lacks."""
        if self.finished or (self.done == 0 and self.event not in self.snapshots):
            return []
        neighbors = self._neighbors(self.done + 1) or []
        box = self.inbox.get((self.event, self.done), {})
        return [s for s in neighbors if s not in box and s != self.id and self._awaited(s)]

    def _iterate(self, senders: list[int]) -> None:
        d = self.design
        j, k = self.event, self.done + 1
        if k == 1:
            self.est.start_window(self.snapshots.pop(j))
        box = self.inbox.pop((j, k - 1))
        senders = sorted(senders) if self.id in senders else sorted([*senders, self.id])
        self.neighbors_used = senders
        z = self.est.iterate(np.array([box[s] for s in senders]))
        self.used[(j, k - 1)] = senders
        self.done = k
        self.counts["iterations"] += 1
        if k < d.q:
            self.inbox[(j, k)][self.id] = z
            if j >= self.speaks_from:
                self.out.publish_z(j, k, self.tau_k(k + 1), z)
            return
        x = self.est.close_window()
        self.counts["events"] += 1
        self.finished = j >= d.events
        self.out.publish_estimate(j, j * d.T, x)
        if self.finished:
            return
        self.event, self.done = j + 1, 0
        self.used = {key: s for key, s in self.used.items() if key[0] == j}
        self._neighbor_lists.clear()
        self.timeline.forget_before(self.tau_k(1) - d.T)
        self._send_initial()
        self._update_listening()

    def _update_listening(self) -> None:
        d = self.design
        versions = self.timeline.between(self.tau_k(1), self.timeline.horizon + d.T)
        wanted = {s for v in versions for s in v.neighbors[self.id - 1] if s != self.id}
        if wanted - self.listening:
            self.listening |= wanted
            self.out.listen_to(set(self.listening))
