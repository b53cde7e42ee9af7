"""What a recorded run's numbers do not say: the ``warnings`` of its summary.

A summary of a run that lost agents for good, whose survivors could no longer estimate the
state, whose recording stops early or whose recorder failed to write, prints numbers that
look like any other run's. ``run_warnings`` finds those conditions in the recording (its
``membership``, ``truth`` and ``estimates``), in the launcher's ``processes.json`` and in
the recorder's last status, each as one warning saying when and what it means.
"""

from __future__ import annotations

import json
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hobs.core.design import Design
from hobs.core.plant import record_stride
from hobs.core.resilience import check_loss, disconnection_between
from hobs.recorder.store import COLUMNS, Recording
from hobs.report.summary import warning

FROM_RECORDING = frozenset(
    {
        "member_lost",
        "not_observable",
        "not_strongly_connected",
        "recording_short",
        "recording_gap",
        "nonfinite",
        "samples_missing",
        "misses",
        "slow_observers",
        "large_gain",
        "unverified",
        "graph_conflict",
    }
)
"""Kinds the recording (with ``processes.json``) settles whenever a summary is rebuilt; a
warning of another kind (the launcher's: a stalled run, a recorder that stopped) is a fact
only its author had."""

FROM_STATUS = ("the recorder could not write everything", "writes to the recording failed")
"""How the warnings ``recorder_warnings`` makes of the recorder's status begin: a summary
rebuilt from that status makes them anew (and drops those an older hobs made of it)."""


def from_recorder_status(w: dict[str, Any]) -> bool:
    """Whether the warning ``w`` is one ``recorder_warnings`` made (not the launcher's own
    ``recorder_failed``, a recorder that stopped the run)."""
    message = w.get("message")
    return (
        w.get("kind") in ("recorder_failed", "recorder_degraded")
        and isinstance(message, str)
        and message.startswith(FROM_STATUS)
    )


ORDER = {"member_lost": 0, "not_observable": 1, "not_strongly_connected": 2}
"""At the same time, a loss comes before what it does to the survivors."""

NOUNS = {"plant": "the plant", "topology": "the topology controller", "recorder": "the recorder"}
CONSEQUENCES = {
    "agent": "the errors after that are the other agents' only",
    "plant": "the agents had no measurements after that",
    "topology": "the graph did not change after that, and agents that left stayed in it",
    "recorder": "nothing after that is recorded",
}


def read_processes(run: Path) -> dict[str, dict[str, Any]] | None:
    """The launcher's ``RUN/processes.json`` (``{name: {pid, endpoint, exit, starts, log}}``),
    or None when there is none or it cannot be read."""
    try:
        data = json.loads((run / "processes.json").read_text())
    except (OSError, ValueError):
        return None
    return (
        {k: v for k, v in data.items() if isinstance(v, dict)} if isinstance(data, dict) else None
    )


def missed_samples(run: Path) -> list[dict[str, Any]]:
    """Lockstep: a warning if agents predicted over samples that never reached them (their
    last statuses, ``RUN/logs/agent-*.status.json``, count them): lost on the way, as under
    injected network faults, their local observers ran without those measurements. (In
    realtime a sample late for its window is predicted over by design, and counted.)"""
    missed: dict[int, int] = {}
    for path in sorted((run / "logs").glob("agent-*.status*.json")):  # earlier processes too
        try:
            status = json.loads(path.read_text())
            n, ident = status["counts"].get("samples_missing", 0), int(status["id"])
        except (OSError, ValueError, TypeError, KeyError, AttributeError):
            continue
        if isinstance(n, int) and n > 0:
            missed[ident] = missed.get(ident, 0) + n
    if not missed:
        return []
    each = ", ".join(f"agent {i}: {n}" for i, n in sorted(missed.items()))
    return [
        warning(
            "samples_missing",
            None,
            f"measurements that never arrived were predicted over ({each} samples): those "
            "local observers ran without them, so the numbers are not the simulator's",
        )
    ]


MISSES_FRACTION = 0.01
"""A realtime agent whose iterations went without more than this fraction of the ``z`` they
awaited, or that predicted over more than this fraction of its samples, is named in a
``misses`` warning. A realtime run that misses nothing equals the simulator (to 3e-16 for
``paper.toml``), so every miss moves the numbers; under 1% is a stall here and there (a
30 ms stall, the longest this machine's benchmark runs saw, costs three 11 ms slots: 0.3%
of the ``z`` an agent of a 30 s run awaits), while a machine that cannot keep up, a
neighbour frozen until the lease drops it, or injected drops miss 5 to 50% (README,
*the run summary*)."""


@dataclass(frozen=True)
class Misses:
    """What one agent missed, over every process of it that left a final status."""

    z_awaited: int | None
    """Neighbours' ``z`` its realtime iterations waited for (0 in lockstep, whose iterations
    wait for every one; None: a status of a version that did not count them)."""
    z_missing: int
    """Of those, the ones an iteration went without (the arc left out)."""
    z_late: int
    """``z`` that came after their iteration had run (most were counted missing first)."""
    samples: int
    """Samples its local observer went through: observed, and predicted over."""
    samples_predicted: int
    """Samples predicted over: late for their window (realtime), or lost."""
    processes: int
    """Its processes that left a final status (a process killed with SIGKILL leaves none)."""

    def beyond(self, fraction: float = MISSES_FRACTION) -> bool:
        """Whether it missed more than ``fraction`` of its ``z`` or of its samples."""
        z = self.z_missing > fraction * (self.z_awaited or 0)
        return z or self.samples_predicted > fraction * self.samples

    def text(self) -> str:
        """``277 of 540 z missing (51%, 241 late), 1394 of 12000 samples predicted over
        (12%)``."""
        z = f"{self.z_missing} z missing"
        if self.z_awaited is not None:
            z = f"{self.z_missing} of {self.z_awaited} z missing ({share(self.z_missing, self.z_awaited)}, "
        else:
            z += " ("
        samples = f"{self.samples_predicted} of {self.samples} samples predicted over"
        return f"{z}{self.z_late} late), {samples} ({share(self.samples_predicted, self.samples)})"


def share(part: int, whole: int) -> str:
    """``part`` of ``whole`` as a percentage, to two significant digits."""
    return f"{100 * part / whole:.2g}%" if whole else "0%"


def agent_misses(run: Path, design: Design) -> dict[int, Misses | None]:
    """Every agent's misses, from the final statuses its processes left in ``RUN/logs``
    (None: it left none)."""
    from hobs.files import versions

    out: dict[int, Misses | None] = {}
    for a in design.agents:
        found: list[dict[str, Any]] = []
        for path in versions(run / "logs" / f"agent-{a.id}.status.json"):
            try:
                status = json.loads(path.read_text())
                counts = status["counts"]
                numbers = {  # a status without missing_from is of a version that did not
                    "z_awaited": counts.get("z_awaited", 0) if "missing_from" in status else None,
                    "z_missing": status["missing"],
                    "z_late": status["late"],
                    "samples": counts.get("samples", 0) + counts.get("samples_missing", 0),
                    "samples_predicted": counts.get("samples_missing", 0),
                }
                ident = int(status["id"])
            except (OSError, ValueError, TypeError, KeyError, AttributeError):
                continue
            if ident == a.id and all(
                n is None or (isinstance(n, int) and not isinstance(n, bool))
                for n in numbers.values()
            ):
                found.append(numbers)
        if not found:
            out[a.id] = None
            continue
        awaited = [f["z_awaited"] for f in found]
        out[a.id] = Misses(
            None if None in awaited else sum(awaited),
            *(sum(f[k] for f in found) for k in ("z_missing", "z_late", "samples")),
            sum(f["samples_predicted"] for f in found),
            len(found),
        )
    return out


def misses_warning(misses: dict[int, Misses | None]) -> list[dict[str, Any]]:
    """Realtime: a ``misses`` warning naming each agent beyond ``MISSES_FRACTION``."""
    beyond = {i: m for i, m in misses.items() if m is not None and m.beyond()}
    if not beyond:
        return []
    each = "; ".join(f"agent {i}: {m.text()}" for i, m in sorted(beyond.items()))
    return [
        warning(
            "misses",
            None,
            f"{'agents' if len(beyond) > 1 else 'agent'} {and_list(sorted(beyond))} went "
            f"without more than {MISSES_FRACTION:.0%} of the neighbours' z or the samples "
            f"they awaited ({each}): the machine did not keep up, a neighbour was frozen or "
            "cut off until the lease dropped it, or messages were dropped; the numbers are "
            "not the simulator's (lockstep, or a lower --speed, gives those)",
        )
    ]


def run_warnings(
    design: Design,
    rec: Recording,
    processes: dict[str, dict[str, Any]] | None = None,
    recorder: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Every warning the recording, the launcher's manifest and the recorder's last status
    give, by simulated time (those without a time last)."""
    facts = Facts.of(design, rec, processes or {})
    found = lost_members(facts) + absences(facts) + recording_warnings(facts)
    found += recorder_warnings(recorder) + unverified(rec)
    return sorted(
        found,
        key=lambda w: (w["t"] is None, w["t"] or 0.0, ORDER.get(w["kind"], len(ORDER))),
    )


@dataclass
class Facts:
    """What the recording and the launcher's manifest say about who was there when."""

    design: Design
    rec: Recording
    processes: dict[str, dict[str, Any]]
    finished: set[int]
    """Agents with an estimate of the run's last event: done, whenever they left after."""
    truth_complete: bool
    departures: dict[tuple[str, int], float]
    """Members whose last membership change is leaving, their work not done, and when."""
    unseen: dict[tuple[str, int], float | None]
    """Members the launcher saw die that the recording did not see leave, and when they
    were last heard of (an agent's last estimate, the last truth row; None: unknown)."""
    changes: list[tuple[float, int, bool]]
    """Agents leaving (True) and coming back (False): ``(t, agent, gone)``; an agent that
    comes back is back once it has listened (``rejoin_listen``) and sends again."""

    @classmethod
    def of(cls, design: Design, rec: Recording, processes: dict[str, dict[str, Any]]) -> Facts:
        last: dict[int, float] = {}
        for j, agent, _, _ in rec.estimates:
            last[agent] = max(last.get(agent, 0.0), j * design.T)
        finished = {agent for j, agent, _, _ in rec.estimates if j >= design.events}
        complete = bool(rec.truth_k.size) and int(rec.truth_k[-1]) >= round(
            design.duration / design.h
        )
        facts = cls(design, rec, processes, finished, complete, {}, {}, [])
        state: dict[tuple[str, int], int] = {}
        t_last = 0.0
        for _, t, role, ident, alive in rec.membership:
            t = t_last = float(t) if t is not None else t_last
            who = (str(role), int(ident))
            if state.get(who) == alive:
                continue
            returns = alive and state.get(who) == 0
            state[who] = alive
            facts.departures.pop(who, None)
            if not alive:
                facts.departures[who] = t
            if role == "agent":
                if returns and design.rejoin_listen:  # it listens before it sends again
                    t = min(t + design.rejoin_listen[int(ident) - 1], design.duration)
                facts.changes.append((t, int(ident), not alive))
        for who, t in list(facts.departures.items()):
            if facts.done(*who, t):
                del facts.departures[who]
                if who[0] == "agent":  # its last change is this departure
                    last_change = max(i for i, c in enumerate(facts.changes) if c[1] == who[1])
                    del facts.changes[last_change]
        for who in filter(None, map(member_of, processes)):
            role, ident = who
            if state.get(who) == 0 or facts.died(role, ident) is None:  # seen leaving; no failure
                continue
            if (role == "agent" and ident in finished) or (role == "plant" and complete):
                continue
            t = last.get(ident, 0.0) if role == "agent" else None
            if role in ("plant", "recorder") and rec.truth_t.size:
                t = float(rec.truth_t[-1])
            facts.unseen[who] = t
            if role == "agent":
                facts.changes.append((t, ident, True))
        return facts

    def done(self, role: str, ident: int, t: float) -> bool:
        """Whether a member leaving at ``t`` had done its work: an agent with the last event
        estimated, the plant once the truth is complete; the others at the end (the
        recorder's clock can lag the plant's by up to an event)."""
        if role == "agent":
            return ident in self.finished
        if role == "plant" and self.truth_complete:
            return True
        return t >= (self.design.events - 1) * self.design.T

    def died(self, role: str, ident: int) -> int | None:
        """The exit status the launcher saw, if the member's last run ended with a failure."""
        entry = self.processes.get(f"{role}/{ident}")
        code = entry.get("exit") if entry else None
        return code if isinstance(code, int) and code != 0 else None


def lost_members(facts: Facts) -> list[dict[str, Any]]:
    """One warning per member that left (or died) and did not come back, its work not done."""
    out = []
    lost = {**facts.departures, **facts.unseen}
    for (role, ident), t in sorted(lost.items(), key=lambda w: (w[0][0] != "agent", w[0])):
        recorded = (role, ident) in facts.departures
        code = facts.died(role, ident)
        noun = NOUNS.get(role, f"agent {ident}" if role == "agent" else f"{role}/{ident}")
        when = "" if t is None else f" {'at' if recorded else 'after'} t = {t:.6g} s"
        how = "" if code is None else f" ({exit_text(code)})"
        if facts.processes.get(f"{role}/{ident}", {}).get("stopped_at_end"):
            how = " (stopped by a fault, and still stopped when the run ended)"
        out.append(
            warning(
                "member_lost",
                t,
                f"{noun} was lost{when}{how} and did not come back: "
                + CONSEQUENCES.get(role, "it took no part after that"),
            )
        )
    return out


def absences(facts: Facts) -> list[dict[str, Any]]:
    """For each set of agents that was gone together for a while (an event period, or to the
    end): whether the others could still estimate the state, as ``hobs check`` would say."""
    design = facts.design
    end = design.duration
    segments: list[tuple[frozenset[int], float, float | None]] = []
    absent: frozenset[int] = frozenset()
    since = 0.0
    for t, agent, gone in sorted(facts.changes, key=lambda c: c[0]):
        now = absent | {agent} if gone else absent - {agent}
        if now != absent:
            if absent:
                segments.append((absent, since, t))
            absent, since = now, t
    if absent:
        segments.append((absent, since, None))
    out = []
    losses: dict[frozenset[int], Any] = {}
    everyone = {a.id for a in design.agents}
    for agents, start, stop in segments:
        if (stop is not None and stop - start < design.T) or start >= end:
            continue
        span = f"from t = {start:.6g} s" + ("" if stop is None else f" to t = {stop:.6g} s")
        after = f"after t = {start:.6g} s" if stop is None else "in that time"
        if agents >= everyone:
            out.append(
                warning(
                    "not_observable",
                    start,
                    f"{span} every agent was gone{' and did not come back' if stop is None else ''}"
                    f": there are no estimates {after}",
                )
            )
            continue
        if agents not in losses:
            losses[agents] = check_loss(design, set(agents), certify=False)
        loss = losses[agents]
        plural = len(agents) > 1
        who = f"{'agents' if plural else 'agent'} {and_list(sorted(agents))}"
        gone = f"{span} {who} {'were' if plural else 'was'} gone" + (
            " and did not come back" if stop is None else " (or back and still listening)"
        )
        tail = f"the error {after} need not converge to 0"
        if stop is not None:
            tail = "the error need not converge to 0 in that time"
        if not loss.jointly_observable:
            out.append(
                warning(
                    "not_observable",
                    start,
                    f"{gone}: the others are not jointly observable (no agent sees "
                    f"{'; '.join(loss.hidden)}); {tail}",
                )
            )
        if not loss.strongly_connected:
            found = disconnection_between(design, set(agents), start, end if stop is None else stop)
            if found is not None:
                t, why = found
                later = f" from t = {t:.6g} s" if t > start else ""
                out.append(
                    warning(
                        "not_strongly_connected",
                        start,
                        f"{gone}: the others' graph is not strongly connected{later} ({why}); "
                        f"{tail}",
                    )
                )
    return out


def recording_warnings(facts: Facts) -> list[dict[str, Any]]:
    """A recording that stops before the run did, has no estimates, or has events missing."""
    design, rec = facts.design, facts.rec
    if not rec.estimates or not rec.truth_k.size:
        what = "estimates" if not rec.estimates else "true state"
        return [
            warning(
                "recording_short",
                None,
                f"the recording has no {what}: there are no errors to summarize",
            )
        ]
    out = []
    T, E = design.T, design.event_samples
    last_event = max(j for j, _, _, _ in rec.estimates)
    of = f"of {design.duration:.6g} s: events after that are not in this summary"
    if not facts.truth_complete:
        t = min(float(rec.truth_t[-1]), last_event * T)
        out.append(warning("recording_short", t, f"the recording stops at t = {t:.6g} s {of}"))
    elif last_event < design.events:
        t = last_event * T
        out.append(
            warning(
                "recording_short", t, f"the recording has no estimates after t = {t:.6g} s {of}"
            )
        )
    truth = set(rec.truth_k.tolist())
    estimated = {j for j, _, _, _ in rec.estimates}
    present = {j for j in estimated if j * E in truth}
    missing = [j for j in range(1, last_event + 1) if j not in present and j * E <= rec.truth_k[-1]]
    for which, why in (
        ([j for j in missing if j not in estimated], "no estimates"),
        ([j for j in missing if j in estimated], "no true state at the event times"),
    ):
        if which:
            count = len(which)
            out.append(
                warning(
                    "recording_gap",
                    which[0] * T,
                    f"the recording has {why} for {ranges(which, T)} ({count} "
                    f"event{'s' if count > 1 else ''}): "
                    f"{'those events are' if count > 1 else 'that event is'} not in this summary",
                )
            )
    out += agent_holes(facts, sorted(present))
    out += truth_holes(facts)
    out += [
        warning(
            "graph_conflict",
            t,
            f"{detail}: the graph the agents used from then on may not be the recorded one",
        )
        for _, t, kind, detail in rec.faults
        if kind == "graph_conflict"
    ]
    return out


def unverified(rec: Recording) -> list[dict[str, Any]]:
    """A recording without checksums (an older hobs wrote it) is read as it is, and says so:
    a changed row would not be noticed."""
    if not rec.unverified:
        return []
    which = (
        "none of its tables has"
        if len(rec.unverified) == len(COLUMNS)
        else f"{and_list(rec.unverified)} {'have' if len(rec.unverified) > 1 else 'has'}"
    )
    return [
        warning(
            "unverified",
            None,
            f"the recording cannot be verified: {which} checksums (an older hobs wrote it), so "
            "a row changed after it was written, by a flipped bit or an edit, is read as it is",
        )
    ]


def truth_holes(facts: Facts) -> list[dict[str, Any]]:
    """Instants the plant records the true state at (``record_stride``, and every event)
    that the recording lacks though it goes on after them: a recorder restarting, or a
    plant that was down. The errors at events present are unaffected; what is drawn or
    exported of ``x(t)`` has a hole there."""
    design, rec = facts.design, facts.rec
    total = round(design.duration / design.h)
    stride, E = record_stride(design, total), design.event_samples
    have = rec.truth_k
    last = int(have[-1])
    expected = np.union1d(np.arange(0, last + 1, stride), np.arange(E, last + 1, E))
    missing = np.setdiff1d(expected, have)
    if not missing.size:
        return []
    breaks = np.flatnonzero(np.diff(missing) > stride) + 1
    spans = [(int(r[0]), int(r[-1])) for r in np.split(missing, breaks)]
    h = design.h
    said = ", ".join(
        f"t = {a * h:.6g} s" + (f" to {b * h:.6g} s" if b > a else "") for a, b in spans
    )
    return [
        warning(
            "recording_gap",
            spans[0][0] * h,
            f"the recording has no true state at {said} ({missing.size} of its instants): "
            "x(t) drawn or exported has a hole there",
        )
    ]


def agent_holes(facts: Facts, present: list[int]) -> list[dict[str, Any]]:
    """Events that others' estimates are recorded for and an agent's are not, though the
    agent never left: lost on the way to the recorder (which asks for what it notices
    missing) or not written; its errors there are not in the summary."""
    design, rec = facts.design, facts.rec
    left = {agent for _, agent, gone in facts.changes if gone}
    recorded: dict[int, set[int]] = {}
    for j, agent, _, _ in rec.estimates:
        recorded.setdefault(agent, set()).add(j)
    out = []
    for agent, events in sorted(recorded.items()):
        holes = [j for j in present if j not in events]
        if agent in left or not holes:
            continue
        count = len(holes)
        out.append(
            warning(
                "recording_gap",
                holes[0] * design.T,
                f"the recording has no estimate of agent {agent} for {ranges(holes, design.T)}"
                f" ({count} event{'s' if count > 1 else ''}), though it did not leave: its "
                f"errors there are not in this summary",
            )
        )
    return out


def recorder_warnings(status: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The recorder's own account (its last status, as the launcher passes it on): rows it
    did not write are ``recorder_failed``, with the count; writes that failed for a while
    before the disk took every row again are ``recorder_degraded``, with the seconds. Only
    a final status (``closed``: the one a recorder leaves as it exits) says for certain
    that nothing was lost."""
    status = status if isinstance(status, dict) else {}

    def count(key: str) -> int:
        value = status.get(key)
        return value if isinstance(value, int) and not isinstance(value, bool) else 0

    errors, unwritten, lost = count("write_errors"), count("unwritten"), count("lost")
    closed = status.get("closed") is True
    last = status.get("last_write_error")
    failed = (
        f"{errors} write{'s' if errors > 1 else ''} failed"
        + (f" (the last: {last})" if isinstance(last, str) and last else "")
        if errors
        else ""
    )
    if unwritten or lost:
        parts = [failed] if failed else []
        if unwritten:
            parts.append(
                f"{unwritten} rows were not written"
                + ("" if closed else " when it last answered (it left no final account)")
            )
        if lost:
            parts.append(f"{lost} rows were lost")
        return [
            warning(
                "recorder_failed",
                None,
                f"the recorder could not write everything: {', '.join(parts)}; the recording "
                + ("is incomplete" if closed or lost else "may be incomplete"),
            )
        ]
    if not errors:
        return []
    seconds = status.get("degraded_s")
    spell = (
        f" for {seconds:.3g} s"
        if isinstance(seconds, int | float) and not isinstance(seconds, bool) and seconds > 0
        else ""
    )
    after = (
        "wrote every one of them once the disk took them again: nothing was lost"
        if closed
        else "wrote those it held once the disk took them again"
    )
    attempts = f"{errors} failed attempt{'s' if errors > 1 else ''}" + (
        f", the last: {last}" if isinstance(last, str) and last else ""
    )
    return [
        warning(
            "recorder_degraded",
            None,
            f"writes to the recording failed{spell} ({attempts}): the recorder held the rows "
            f"in memory and {after}",
        )
    ]


def member_of(name: str) -> tuple[str, int] | None:
    role, _, ident = name.partition("/")
    return (role, int(ident)) if (ident.isascii() and ident.isdigit()) else None


def exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def and_list(items: list[Any]) -> str:
    words = [str(i) for i in items]
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def ranges(events: list[int], T: float) -> str:
    """``t = 7 s to 9 s, t = 14 s`` for events 7, 8, 9 and 14 (with ``T = 1``)."""
    runs: list[list[int]] = []
    for j in events:
        if runs and j == runs[-1][-1] + 1:
            runs[-1].append(j)
        else:
            runs.append([j])
    return ", ".join(
        f"t = {r[0] * T:.6g} s" + (f" to {r[-1] * T:.6g} s" if len(r) > 1 else "") for r in runs
    )
