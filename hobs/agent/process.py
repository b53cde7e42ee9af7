"""``hobs agent CONFIG --id I``: one agent as ``run(port, design, settings)``.

The shell around ``AgentNode``: it subscribes to ``y_i``, to the z of its current and
coming neighbours, to the graph and the plant's clock, watches who is alive, and turns
every message (checked by the port) into a call on the node. In realtime mode it also
keeps the slot timer: iteration ``k`` of event ``j`` may run from ``tau_k`` on, as soon as
its inputs are in, and runs at the latest ``DEADLINE`` of the way through its slot with
what has arrived.

It also notices when it did not run for a while (``on_resumed``): if the others counted it
dead meanwhile, it was cut off, and it joins again (``rejoin``): through its launcher, as a
new process, or within this one when it was started by hand.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import io
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hobs.agent.node import FUTURE_EVENTS, AgentNode
from hobs.core.design import Design
from hobs.core.estimator import iteration_time
from hobs.files import write_atomic
from hobs.node.port import Port, Request, cpu_seconds, memory_kb
from hobs.node.runtime import EXIT_REJOIN, HEARTBEAT
from hobs.node.session import LEASE_MS
from hobs.protocol.codec import Rejected
from hobs.protocol.control import AgentStatus, ClockSeen, Joined, LastZ, Partition, PlantStatus
from hobs.protocol.messages import Clock, Estimate, GraphUpdate, Samples, Z

log = logging.getLogger("hobs")

DEADLINE = 0.9
"""Realtime: an iteration waits for its inputs at most this fraction of its slot."""
FETCH_AFTER = 0.2
"""Lockstep: how long the node may wait on a neighbour's z before asking its queryable."""
HISTORY_EVENTS = 4
"""Events of this agent's own z kept for neighbours that ask for one they missed: more
than the plant lets the swarm run ahead of its slowest agent (``LOOKAHEAD``), so that a
neighbour that is not waited for (one that only listens after joining) can catch up."""
ESTIMATE_HISTORY = 16
"""Events of this agent's own estimate kept for the recorder, which asks for one it missed
(an estimate sent before this agent's session had heard of the recorder's subscription)
when the next one comes."""
AHEAD_SAMPLES_S = 1.0
"""Samples further ahead of the plant's clock than this (simulated seconds) are rejected."""
FIND_STREAM = 10.0
"""Seconds a rejoining agent asks the plant at most where its stream is."""
GRAPH_RETRY = 0.5
"""Seconds between two graph queries while the topology controller has not answered (it
may not be reachable yet: a link through routers comes up after the agent starts)."""
GRAPH_AFTER_PLANT = 2.0
"""Seconds it goes on asking the topology controller for the graph once the plant answered
(a controller that does not answer is gone: the agent then keeps the graph it had)."""
SURELY_CUT_OFF = 0.9
"""A pause of this fraction of the lease or more is a cut-off without further evidence."""
LINGER = 10.0
"""Seconds a done agent stays at most for neighbours that are not done yet."""
CUT_OFF_WITHIN = 3.0
"""Wall seconds around a pause of this process within which losing other members' tokens
means the swarm cut this agent off (it was frozen past the lease): it then rejoins."""


def resume_file(agent: int) -> str:
    """The file in the run directory where agent ``agent``, cut off in realtime, leaves its
    estimate and local observer for the process the launcher starts in its place."""
    return f"resume-agent-{agent}.npz"


@dataclass(frozen=True)
class AgentSettings:
    """How agent ``agent`` runs: realtime ``speed``; ``supervised``: started by a launcher,
    which starts it again when it exits with ``EXIT_REJOIN``; ``run_dir``: the launcher's
    run directory (where a cut-off agent leaves its state); ``resume``: the state a cut-off
    predecessor left (``resume_file``)."""

    agent: int
    speed: float = 1.0
    supervised: bool = False
    run_dir: Path | None = None
    resume: Path | None = None


class AgentShell:
    """The port in, the port out, and the clock, around one ``AgentNode``."""

    def __init__(self, port: Port, design: Design, settings: AgentSettings) -> None:
        self.port = port
        self.design = design
        self.settings = settings
        self.id = settings.agent
        self.keys = port.keys
        self.lockstep = port.mode == "lockstep"
        self.node = AgentNode(design, self.id, self.lockstep, self)
        self.history: collections.OrderedDict[tuple[int, int], bytes] = collections.OrderedDict()
        self.estimates: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        """The last ``ESTIMATE_HISTORY`` estimates sent, as sent."""
        self.graph_ready = asyncio.Event()
        self.finished = asyncio.Event()
        self.clock: Clock | None = None
        self.clock_dropped = False
        """Realtime, once started: no more clocks are listened to."""
        self.slot_timer: asyncio.TimerHandle | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.iteration_times: collections.deque[float] = collections.deque(maxlen=1000)
        self.slot_lateness: collections.deque[float] = collections.deque(maxlen=1000)
        self._last_iteration = 0.0
        self.cpu_first: tuple[float, int] | None = None
        self.cpu_last: tuple[float, int] | None = None
        """Process CPU and iterations done at the first iteration that sent a z, and at the
        latest estimate (measured once an event: the clock costs a system call)."""
        self.alive_members: dict[str, bool] = {}
        self.last_z: tuple[int, int, np.ndarray] | None = None
        self.done_agents: set[int] = set()
        """Agents seen done (their estimate of the last event)."""
        self.all_done = asyncio.Event()
        self.silent = False
        """Cut off and leaving: nothing more is sent."""
        self.paused_at: float | None = None
        self.lost_at: float | None = None
        self.plant_went = False
        """The plant's token went before its stream was over, while this agent ran (killed,
        frozen, or cut off from it)."""
        self.awaiting_plant = False
        """After a rejoin, until the plant said where its stream is: samples wait."""
        self.rejoin_at = 0
        """After a rejoin: the first sample it may join at (what comes before was sent
        before this agent was cut off, and is still on its way)."""
        if settings.resume is not None and not self.lockstep:
            self._take_state(settings.resume)

    # -- Outputs of the node -------------------------------------------------------------
    def publish_z(self, j: int, k: int, t: float, z: np.ndarray) -> None:
        if self.silent or self._thawed():
            return
        if not math.isfinite(z @ z) and not np.isfinite(z).all():  # the dot: cheap, may overflow
            self.port.fail(f"agent {self.id}: z of event {j}, iteration {k} is not finite")
            return
        payload = self.port.wire.z(self.id, j, k, t, z)
        self.port.publish_payload(
            self.keys.z(self.id, j, k), payload, block=self.lockstep, express=True
        )
        self.history[(j, k)] = payload
        self.last_z = (j, k, z.copy())
        while len(self.history) > HISTORY_EVENTS * self.design.q:
            self.history.popitem(last=False)
        now = time.perf_counter()
        if k > 0 and self._last_iteration:
            self.iteration_times.append(now - self._last_iteration)
            if self.cpu_first is None:
                self.cpu_first = (cpu_seconds(), self.node.counts["iterations"])
        self._last_iteration = now

    def publish_estimate(self, j: int, t: float, x: np.ndarray) -> None:
        if self.silent or self._thawed():
            return
        if not np.isfinite(x).all():
            self.port.fail(f"agent {self.id}: its estimate of event {j} is not finite")
            return
        payload = self.port.publish(self.keys.estimate(self.id), Estimate(self.id, j, t, x))
        self.estimates[j] = payload
        while len(self.estimates) > ESTIMATE_HISTORY:
            self.estimates.popitem(last=False)
        if self.cpu_first is not None:
            self.cpu_last = (cpu_seconds(), self.node.counts["iterations"])
        if self.node.finished:
            self.port.on_loop(self.finished.set)  # an asyncio.Event is the loop's only

    def listen_to(self, agents: set[int]) -> None:
        """Neighbours' z are handled inline, on the transport's thread, in both modes: a z
        that completes an iteration runs it and sends the next z without waking the loop
        (in realtime the slot timer is then moved on the loop, once per iteration)."""
        for s in agents:
            self.port.subscribe(self.keys.z_of(s), Z, self.on_z, inline=True, sender=s)

    # -- messages ------------------------------------------------------------------------
    def on_y(self, msg: Samples) -> None:
        if self.awaiting_plant or (msg.k0 < self.rejoin_at and not self.node.started):
            self.node.counts["samples_before_rejoin"] += msg.y.shape[0]
            return
        if not self.lockstep and not self.node.started and not self.port.ready_event.is_set():
            # realtime, started into a running swarm: not a member before its token is out
            # (it waits for the graph), so it neither joins nor estimates yet (soak seed 15:
            # estimates of events 14-17 from an agent the others saw come back at 17.5 s)
            self.node.counts["samples_before_ready"] += msg.y.shape[0]
            return
        if self.node.started and msg.k0 > self._plausible_sample():
            if self.lockstep and self.plant_went and self.alive_members.get("plant/0"):
                # the lockstep plant runs ahead of no agent it counts alive: gone from here
                # before its end and back, it dropped this one (its link cut past the
                # lease), which cannot catch up (else the block is forged or corrupt: an
                # open swarm's rogue replays such blocks; rejected)
                log.warning(
                    "the plant is at sample %d, this agent at %d: the others went on without it",
                    msg.k0,
                    self.node.next_sample,
                )
                self.rejoin()
                return
            self.port.reject(self.keys.y(self.id), Rejected("future", f"samples from {msg.k0}"))
            return
        if not self.node.started and self.node.next_sample == 0:
            if msg.k0 > 0 and self.lockstep and self.clock is None:
                pass  # the stream's start with its first block overtaken, or a join: the
                # first clock says which; the block waits with the node's reordered ones
            elif msg.k0 > 0:
                self._join(msg.k0)  # our first sample is not the stream's first: join it
            elif self.clock is not None or not self.lockstep:
                # the stream's first sample, before (or without) its first clock
                self.node.start(self.clock.members if self.clock is not None else None)
            # lockstep without a clock yet: observe, and start once a clock says who takes
            # part (else whom the first events wait for would depend on timing)
        self.node.on_samples(msg.k0, msg.y)

    def _plausible_sample(self) -> int:
        """The furthest sample the plant can have sent by now: in lockstep a few events past
        ours (the plant never runs further ahead), in realtime the clock's sample now."""
        d, node = self.design, self.node
        if self.lockstep or self.clock is None:
            return node.next_sample + FUTURE_EVENTS * d.event_samples
        now = (time.time() - self.clock.wall0) * self.clock.speed
        return max(node.next_sample, int((now + AHEAD_SAMPLES_S) / d.h))

    def rejected(self) -> dict[str, int]:
        """Messages turned away, by reason: malformed on the wire (the codec's reasons), or
        implausible to the estimator (``future``, ``stale``, ``duplicate``)."""
        out = collections.Counter(self.port.rejected)
        c = self.node.counts
        for reason in ("future", "stale", "duplicate"):
            out[reason] += c[f"rejected_{reason}"]
        out["stale"] += c["blocks_stale"]
        return {reason: n for reason, n in sorted(out.items()) if n}

    def on_z(self, msg: Z) -> None:
        if msg.agent == self.id:
            return
        before = (self.node.event, self.node.done)
        self.node.on_z(msg)
        if not self.lockstep and (self.node.event, self.node.done) != before:
            self.port.on_loop(self._reschedule)

    def _reschedule(self) -> None:
        with self.port.lock:
            self._schedule_slot()

    def on_joined(self, msg: Joined) -> None:
        """A joiner said from which event it sends its z: wait for it from there."""
        if msg.agent != self.id:
            self.node.expect(msg.agent, msg.sends_from)

    def on_graph(self, update: GraphUpdate) -> None:
        if not self.node.on_graph(update):
            self.node.counts["graph_repeated"] += 1  # as the answer to our query, or a replay
        if len(self.node.timeline):
            self.graph_ready.set()

    def on_clock(self, clock: Clock) -> None:
        first = self.clock is None
        if not first and clock.k < self.clock.k:
            self.port.reject(self.keys.clock, Rejected("stale", f"clock at sample {clock.k}"))
            return
        self.clock = clock
        node = self.node
        early = self.lockstep and node.next_sample > 0 and node.joined_at is None
        if first and not node.started and (clock.k == 0 or early):
            node.start(clock.members)
        elif first and self.lockstep and not node.started and node.pending and clock.k > 0:
            k0 = min(node.pending)  # blocks came before any clock: the swarm was running
            self._join(k0)
            node.on_samples(k0, node.pending.pop(k0))
        if first and not self.lockstep and self.node.started:
            self._schedule_slot()
        if not self.lockstep and self.node.started and not self.clock_dropped:
            # in realtime all an agent takes from the clock is its start and speed: the
            # other 20 a second (to every member) would only wake it
            self.clock_dropped = True
            self.loop.call_soon(self.port.unsubscribe, self.keys.clock)

    def _join(self, k: int) -> None:
        self.node.join(k)
        log.info(
            "joined the running swarm at sample %d (t = %.6g s): first event %d%s",
            k,
            k * self.design.h,
            self.node.event,
            f"; listens until event {self.node.speaks_from} before it sends"
            if self.node.speaks_from > self.node.event
            else "",
        )
        if self.node.finished:
            log.info("the run's last window opened before this agent could join: nothing to do")
            self.port.on_loop(self.finished.set)
            return
        if not self.lockstep and self.clock is not None:
            self._schedule_slot()
        if self.node.roll_call:
            self.port.publish(self.keys.joined(self.id), Joined(self.id, self.node.speaks_from))
            self.port.spawn(self._roll_call(self.node.event))

    async def _roll_call(self, j: int) -> None:
        """Lockstep, on joining: the ``z(0)`` of event ``j`` every neighbour sent before this
        agent was there (so that it waits for each of them from this event on). Just before,
        ``Joined`` on its own key told them from which event it sends its own z, so that every
        neighbour waits for it from that event on, whenever its first z arrives (one that
        only listens first would otherwise be waited for from wherever each neighbour
        happened to be); and each agent's status says from which event it sends, so that
        this one waits for a neighbour that joined before it and still listens."""
        replies = await self.port.query(f"{self.keys.prefix}/agent/*/z/{j}/0", Z, timeout=0.5)
        statuses = await self.port.statuses(self.keys.all_status, timeout=0.5)
        with self.port.lock:
            for msg in replies:
                self.on_z(msg)
            for status in statuses.values():
                # a neighbour still listening after its own restart said when it speaks in a
                # Joined sent before this agent was there: wait for it from there too
                if isinstance(status, AgentStatus) and status.id != self.id:
                    self.node.expect(status.id, status.sends_from_event)
            self.node.roll_call_done()

    def on_member(self, role: str, ident: int, alive: bool) -> None:
        name = f"{role}/{ident}"
        d, node = self.design, self.node
        ending = node.finished or (node.event >= d.events and node.done >= d.q - 1)
        if role == "plant":
            ending = ending or self.stream_over()
        if self.node.started and self.alive_members.get(name) != alive and role != "cli":
            log.info(
                "%s %s (event %d, iteration %d)",
                name,
                "is alive" if alive else "is done" if ending else "left",
                node.event,
                node.done,
            )
        self.alive_members[name] = alive
        self.all_done.set()  # a lingering agent looks again
        if not alive and role == "plant" and self.node.started and not ending:
            self.plant_went = True
        if not alive and role in ("agent", "plant", "topology", "recorder"):
            self.lost_at = time.monotonic()
            self._rejoin_if_cut_off()
        if role == "agent":
            self.node.on_alive(ident, alive)
        elif role == "topology":
            self.node.on_topology_alive(alive)
            if alive and not self.graph_ready.is_set():
                self.port.spawn(self._query_graph())

    def stream_over(self) -> bool:
        """Whether the plant has streamed the run to its end: this agent has every sample, the
        plant's last clock said so (lockstep), or the run's end by the wall clock has passed
        (realtime). The plant leaving then is done, whatever iteration a slow agent is at."""
        d, clock = self.design, self.clock
        if self.node.next_sample >= d.events * d.event_samples:
            return True
        if clock is None:
            return False
        if self.lockstep:
            return clock.end
        return time.time() >= clock.wall0 + d.duration / clock.speed

    # -- cut off and back ---------------------------------------------------------------
    def _thawed(self) -> bool:
        """Supervised: whether this process is only now running again after a pause long
        enough for the others to have dropped it, before its heartbeat has said so (a
        neighbour's z can arrive, and an iteration run, on Zenoh's thread first): then it
        is cut off at once, and what it was about to send is not sent."""
        beat = self.port.last_beat
        if not self.settings.supervised or beat is None:
            return False
        paused = time.monotonic() - beat - HEARTBEAT
        if paused < SURELY_CUT_OFF * LEASE_MS / 1000:
            return False
        self.on_resumed(paused)
        return self.silent

    def on_resumed(self, paused: float) -> None:
        """The process did not run for ``paused`` seconds (see ``runtime.heartbeat``): past
        most of the lease the others have counted it dead; a shorter pause is a cut-off only
        if it also sees the others' tokens go."""
        with self.port.lock:
            self.paused_at = time.monotonic()
            if paused >= SURELY_CUT_OFF * LEASE_MS / 1000:
                self.lost_at = self.paused_at
            self._rejoin_if_cut_off()

    def _rejoin_if_cut_off(self) -> None:
        """A pause and the loss of other members' tokens together mean that the others
        counted this agent dead (their lease on it expired) and dropped it; it cannot
        receive what was sent meanwhile, so it joins again as a newcomer."""
        if self.paused_at is None or self.lost_at is None or self.node.finished:
            return
        if abs(self.lost_at - self.paused_at) > CUT_OFF_WITHIN:
            return
        self.paused_at = None
        self.rejoin()

    async def _find_stream(self) -> None:
        """Ask the topology controller for the graph this agent missed, and the plant
        which sample it is at (they answer once this agent's links are back): the rejoin is
        at a block from there on."""
        deadline = time.monotonic() + FIND_STREAM
        graph, at = False, None
        while time.monotonic() < deadline:
            graph = graph or bool(await self._query_graph())
            plant = await self.port.status_of("plant/0", timeout=0.5)
            if isinstance(plant, PlantStatus):
                at = plant.sample
                deadline = min(deadline, time.monotonic() + GRAPH_AFTER_PLANT)
            if at is not None and graph:
                break
            await asyncio.sleep(0.2)  # a member that is not back yet answers no query
        with self.port.lock:
            self.rejoin_at = at or 0
            self.awaiting_plant = False
            self.port.ready()
        if not graph:
            log.warning("no answer from the topology controller: joining with the graph it had")
        log.info("the plant is at sample %s: joining there", at)

    def rejoin(self) -> None:
        if self.silent:
            return  # already leaving
        old = self.node
        where = f"event {old.event}, iteration {old.done}"
        if self.settings.supervised:
            # Zenoh does not always restore every link of a peer its neighbours dropped; a
            # new process connects to every member, as a restarted agent does. Meanwhile
            # this one sends nothing: what it would compute now is of a past it missed.
            self.silent = True
            if not self.lockstep and self.settings.run_dir is not None:
                self._leave_state(old)
            self.port.stop(
                EXIT_REJOIN,
                f"cut off from the swarm at {where} (the others counted this agent dead): "
                "exiting, for the launcher to start it again",
            )
            return
        if self.slot_timer is not None:
            self.slot_timer.cancel()
            self.slot_timer = None
        self.node = old.afresh()
        self.history.clear()
        self.last_z = None
        # what the plant sent before we were cut off may still be on its way: join at a
        # block from the sample the plant says it is at
        self.awaiting_plant = True
        self.port.spawn(self._find_stream())
        # the others see this agent leave, and come back once it knows where the stream is:
        # they wait for it from its new first z
        self.port.withdraw()
        log.warning(
            "cut off from the swarm at %s (the others counted this agent dead): rejoining as a "
            "newcomer",
            where,
        )

    def _leave_state(self, node: AgentNode) -> None:
        """Realtime: the estimate and local observer for the next process (it goes on from
        them, predicted over the gap, instead of from the initial estimate)."""
        buffer = io.BytesIO()
        np.savez(
            buffer,
            estimate=node.est.estimate,
            w=node.est.w,
            resume_from=np.array([node.next_sample, node.event - 1]),
        )
        try:
            write_atomic(self.settings.run_dir / resume_file(self.id), buffer.getvalue())
        except OSError as exc:
            log.warning("could not leave the state for the next process: %s", exc)

    def _take_state(self, path: Path) -> None:
        """The state a cut-off predecessor left (validated: a bad file is ignored)."""
        a = self.design.agents[self.id - 1]
        if not path.exists():  # a plain restart over ssh: the launcher cannot look there
            log.info("no state left by a predecessor in %s: starting afresh", path)
            return
        try:
            with np.load(path) as f:  # plain arrays only: numpy refuses objects by default
                estimate, w, at = f["estimate"], f["w"], f["resume_from"]
            if (
                estimate.shape != (self.design.n,)
                or w.shape != a.w0.shape
                or at.shape != (2,)
                or not (np.isfinite(estimate).all() and np.isfinite(w).all())
            ):
                raise ValueError("shapes or values are not this agent's")
        except (OSError, ValueError, KeyError) as exc:
            log.warning("%s: not a state to resume from (%s): starting afresh", path, exc)
            return
        finally:
            with contextlib.suppress(OSError):
                path.unlink()
        self.node.est.estimate = estimate.astype(float)
        self.node.est.w = w.astype(float)
        self.node.resume_from = (int(at[0]), int(at[1]))
        log.info("goes on from the state its predecessor left at sample %d", int(at[0]))

    def on_network(self, msg: Partition) -> None:
        """The launcher starts or heals a partition."""
        groups = msg.groups
        if self.port.faults is not None:
            self.port.faults.partition(groups)
        self.node.partition(groups)
        log.warning("network partition %s", groups if groups is not None else "healed")

    def on_z_query(self, request: Request) -> None:
        chunks = self.keys.parse(request.key) or ()
        for (j, k), payload in self.history.items():
            if len(chunks) == 5 and chunks[3] in ("*", str(j)) and chunks[4] in ("*", str(k)):
                request.reply_payload(self.keys.z(self.id, j, k), payload)

    def on_estimate_query(self, request: Request) -> None:
        """The recorder missed one of this agent's estimates: the recent ones, again."""
        with self.port.lock:
            sent = list(self.estimates.values())
        for payload in sent:
            request.reply_payload(self.keys.estimate(self.id), payload)

    # -- timers --------------------------------------------------------------------------
    def _schedule_slot(self) -> None:
        """Realtime: arm the timer of the node's next iteration: its slot's opening, or deadline."""
        node, d, clock = self.node, self.design, self.clock
        if self.slot_timer is not None:
            self.slot_timer.cancel()
            self.slot_timer = None
        if node.finished or clock is None:
            return
        j, k = node.event, node.done + 1
        slot = d.tau / d.q
        start = clock.wall0 + iteration_time(j, k, d.T, d.tau, d.q) / clock.speed
        deadline = start + DEADLINE * slot / clock.speed
        opened = node.opened >= (j, k)
        when = deadline if opened else start
        loop = asyncio.get_running_loop()
        self.slot_timer = loop.call_at(
            loop.time() + (when - time.time()), self._on_slot, j, k, opened, when
        )

    def _on_slot(self, j: int, k: int, deadline: bool, wall: float) -> None:
        with self.port.lock:
            self._slot(j, k, deadline, wall)

    def _slot(self, j: int, k: int, deadline: bool, wall: float) -> None:
        self.slot_timer = None
        self.slot_lateness.append(time.time() - wall)
        if time.time() - wall > 0.01:
            log.warning(
                "slot (%d, %d) %s fired %.1f ms late",
                j,
                k,
                "deadline" if deadline else "open",
                (time.time() - wall) * 1e3,
            )
        if (self.node.event, self.node.done + 1) == (j, k):
            self.node.on_slot(j, k, deadline)
        self._schedule_slot()

    def _watch(self, seen: tuple[int, int, int, tuple[int, ...]]) -> None:
        """Lockstep: every ``FETCH_AFTER`` s, ask the neighbours for a ``z`` the node has
        waited on since the last look, and stop waiting for samples that did not come (a
        lost message must not stall the swarm). A gap is skipped only once it has been
        there at two looks: one that a block overtook a moment ago is still on its way,
        even when the node had been waiting for the plant since the last look. A node
        that could go on though nothing told it so (a missed wake-up) is run, counted and
        logged."""
        with self.port.lock:
            node = self.node
            state = (node.event, node.done, node.next_sample, tuple(sorted(node.pending)))
            if node.finished:
                return
            if state == seen and node.nudge():  # it could go on, but nothing had said so
                node.counts["woken_by_watch"] += 1
                if node.counts["woken_by_watch"] == 1:
                    log.warning(
                        "event %d could go on, but nothing had said so: a missed wake-up "
                        "(further ones are counted in woken_by_watch)",
                        node.event,
                    )
                state = (node.event, node.done, node.next_sample, tuple(sorted(node.pending)))
            elif state == seen:
                for s in node.waiting_for():
                    node.counts["fetched"] += 1
                    self.port.spawn(self._fetch_one(s, node.event, node.done))
                if node.started or node.next_sample > 0:  # else the first clock says where
                    node.skip_gap()  # the samples start (a block may have overtaken the first)
        self.loop.call_later(FETCH_AFTER, self._watch, state)

    async def _fetch_one(self, s: int, j: int, k: int) -> None:
        for msg in await self.port.query(self.keys.z(s, j, k), Z, timeout=0.5):
            with self.port.lock:
                self.on_z(msg)

    # -- status --------------------------------------------------------------------------
    def status(self, common: dict) -> AgentStatus:
        node, faults = self.node, self.port.faults
        version = node.timeline.at(node.tau_k(min(node.done + 1, self.design.q)))
        clock, last_z = self.clock, self.last_z
        return AgentStatus(
            **{**common, "rejected": self.rejected()},
            event=node.event,
            iteration=node.done,
            started_run=node.started,
            finished=node.finished,
            quiescent_at=node.quiescent_at() if self.lockstep else None,
            awaiting_plant=self.awaiting_plant,
            partition=faults.groups_list() if faults is not None else None,
            sample=node.next_sample,
            neighbors=list(node.neighbors_used),
            graph_version=None if version is None else version.version,
            graph_latest=node.timeline.latest.version if len(node.timeline) else None,
            horizon=node.timeline.horizon if np.isfinite(node.timeline.horizon) else None,
            counts=dict(node.counts),
            late=node.counts["late"],
            missing=node.counts["missing"],
            iteration_period_s=percentiles(self.iteration_times),
            slot_lateness_s=percentiles(self.slot_lateness),
            alive=dict(self.alive_members),
            listening=sorted(node.listening),
            network_faults=dict(faults.counts) if faults is not None else {},
            first_event={str(s): j for s, j in node.first_event.items()},
            sends_from_event=node.speaks_from,
            clock=None if clock is None else ClockSeen(clock.wall0, clock.speed),
            estimate=node.est.estimate.tolist(),
            last_z=None if last_z is None else LastZ(last_z[0], last_z[1], last_z[2].tolist()),
            cpu_per_iteration_s=self.cpu_per_iteration(),
            missing_from={str(s): n for s, n in sorted(node.missing_from.items())},
        )

    def cpu_per_iteration(self) -> float | None:
        """Process CPU (all threads) per iteration between the first iteration and the latest
        (start-up excluded; whatever else the process did meanwhile included)."""
        first, last = self.cpu_first, self.cpu_last
        if first is None or last is None or last[1] <= first[1]:
            return None
        return (last[0] - first[0]) / (last[1] - first[1])

    def on_estimate(self, est: Estimate) -> None:
        if est.j >= self.design.events:
            self.done_agents.add(est.agent)
            self.all_done.set()

    async def _linger(self) -> None:
        """Done, but a neighbour that lags (one that only listens, or joined late) may still
        ask for this agent's last z: stay until every live agent is done (at most
        ``LINGER`` s). The others' estimates are listened to only from here on (during the
        run they are m - 1 messages an event that every agent would wake up for), and the
        agents that finished before are asked."""
        deadline = time.monotonic() + LINGER
        self.port.subscribe(self.keys.estimates, Estimate, self.on_estimate)
        if not self._others_done():
            for status in (await self.port.statuses(timeout=0.5)).values():
                if isinstance(status, AgentStatus) and status.finished:
                    self.done_agents.add(status.id)
        while time.monotonic() < deadline:
            if self._others_done():
                return
            self.all_done.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.all_done.wait(), deadline - time.monotonic())

    def _others_done(self) -> bool:
        alive = {
            int(name.split("/")[1])
            for name, up in self.alive_members.items()
            if up and name.startswith("agent/")
        }
        return alive <= self.done_agents | {self.id}

    async def _query_graph(self) -> int:
        """Ask the topology controller for the graph; returns how many answered."""
        replies = await self.port.query(self.keys.graph, GraphUpdate, timeout=1.0)
        for update in replies:
            with self.port.lock:
                self.on_graph(update)
        return len(replies)

    async def run(self) -> None:
        self.loop = asyncio.get_running_loop()
        port, keys = self.port, self.keys
        port.watch(self.on_member)
        port.on_pause(self.on_resumed)
        port.subscribe(keys.network, Partition, self.on_network)
        port.subscribe(keys.y(self.id), Samples, self.on_y, sender=0)
        port.subscribe(keys.graph, GraphUpdate, self.on_graph)
        port.subscribe(keys.clock, Clock, self.on_clock)
        port.queryable(keys.z_of(self.id), self.on_z_query)
        port.subscribe(keys.joins, Joined, self.on_joined)
        port.queryable(keys.estimate(self.id), self.on_estimate_query)
        port.serve_status(self.status)
        while not self.graph_ready.is_set():  # until the controller is reachable and answers
            await self._query_graph()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(GRAPH_RETRY):
                    await self.graph_ready.wait()
        port.ready()
        if self.lockstep:
            self._watch((0, 0, 0, ()))
        log.info(
            "agent %d ready (graph version %s, horizon %.3g s)",
            self.id,
            self.node.timeline.latest.version,
            self.node.timeline.horizon,
        )
        await self.finished.wait()
        await self._linger()
        c = self.node.counts
        period = percentiles(self.iteration_times)
        lateness = percentiles(self.slot_lateness)
        log.info(
            "agent %d finished %d events: %d iterations, %d late and %d missing z, %d samples "
            "missing, rejected %s; iteration period p50 %.0f us p99 %.0f us; slot lateness p99 %.2f ms; "
            "peak rss %d kB; cpu %.3f s (%.0f us an iteration)",
            self.id,
            c["events"],
            c["iterations"],
            c["late"],
            c["missing"],
            c["samples_missing"],
            self.rejected() or "none",
            period.get("p50", 0) * 1e6,
            period.get("p99", 0) * 1e6,
            lateness.get("p99", 0) * 1e3,
            memory_kb()["peak_rss_kb"],
            cpu_seconds(),
            (self.cpu_per_iteration() or 0.0) * 1e6,
        )


def percentiles(values: collections.deque[float]) -> dict[str, float]:
    """Median, 90th and 99th percentiles and maximum (nearest rank; cheap on every call)."""
    if not values:
        return {}
    ordered = sorted(values)
    pick = lambda p: ordered[min(len(ordered) - 1, int(p / 100 * len(ordered)))]  # noqa: E731
    return {"p50": pick(50), "p90": pick(90), "p99": pick(99), "max": ordered[-1]}


async def run(port: Port, design: Design, settings: AgentSettings) -> None:
    """Agent ``settings.agent`` until it has published its last estimate (and lingered for
    neighbours that still need its z)."""
    await AgentShell(port, design, settings).run()
