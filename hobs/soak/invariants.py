"""What every run of a soak must hold, each a check that reads the run (its directory, its
recording, its summary, what it left) and says which evidence broke it.

- ``ends``: the run ended on its own within ``runner.bound``, with exit status 0 when its
  schedule was survivable;
- ``clean``: no process, registry entry, namespace or temporary file of the run is left;
- ``accounted``: the recording opens and verifies; every step done is in ``faults``, every
  kill and restart in ``membership``, and so is every token the launcher saw come or go;
  no agent has an estimate at an event when it was recorded gone; no event of a live agent
  is missing unless a warning names it;
- ``honest``: no ``stalled``, ``not_started``, ``hung`` or ``recorder_behind`` on a
  survivable schedule; every event above ``promise`` (the undisturbed simulator's error)
  is within a fault's reach or after a warning that explains it;
- ``converges``: from ``recovery`` after the last fault was undone, every agent is below
  ``CONVERGED`` (a schedule drawn ``beyond`` what the config can lose must instead be said
  in a warning);
- ``reproducible`` (lockstep): two runs of the same scripted schedule give the same
  estimate, bit for bit, at every event.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hobs.core.design import Design
from hobs.errors import HobsError
from hobs.recorder.store import Recording
from hobs.report.runs import from_recording, load_run_design
from hobs.sim.simulator import simulate
from hobs.soak.runner import Outcome, recorded_as
from hobs.soak.schedule import CONVERGED, Schedule, recovery

NAMES = ("ends", "clean", "accounted", "honest", "converges", "reproducible")
NEVER = ("stalled", "not_started", "hung", "recorder_behind")
"""Warnings a survivable schedule must never bring."""
RUN_WIDE = ("recording_gap", "recorder_failed", "recording_short", "recorder_degraded")
"""Warnings that explain an estimate missing from the recording, whoever's it is."""
EXPLAINS = ("misses", "network_faults", "samples_missing", "member_lost", "nonfinite")
"""Warnings that explain an error above the promise from their time on."""
PROMISE_FACTOR = 10.0
"""An event is above the promise when some agent's relative error exceeds this many times
the undisturbed simulator's at the same event (and ``PROMISE_FLOOR``)."""
PROMISE_FLOOR = 1e-9
ESTIMATING = ("agent", "pause", "partition", "plant", "command", "cut", "network")
"""Episodes whose faults reach the estimates (a recorder, topology controller or router
killed does not)."""
FAULTED = ("kill", "restart", "stop", "cut", "rejoin")
"""Kinds of ``faults`` rows that take a member away: the launcher's own ``rejoin`` (a member
cut off, started again) too."""


@dataclass(frozen=True)
class Violation:
    invariant: str
    evidence: str


@dataclass
class Judge:
    """The run of ``outcome`` read once, for every check."""

    outcome: Outcome
    design: Design
    survivable: bool

    def __post_init__(self) -> None:
        with contextlib.suppress(HobsError, OSError, ValueError):
            self.design = load_run_design(self.outcome.run)  # as run: its duration
        self.summary = self.outcome.summary or {}
        self.warnings = list(self.summary.get("warnings") or [])
        self.recording: Recording | None = None
        self.opened = ""
        try:
            self.recording = Recording(self.outcome.run)
        except (HobsError, OSError) as exc:
            self.opened = str(exc)

        self.notes: list[str] = []
        """What could not be judged, and why."""
        self.done = self.outcome.as_done
        """The schedule as it was done (an operator's step lands when it lands): what the
        times of ``honest`` and ``converges`` are judged by."""

    @property
    def schedule(self) -> Schedule:
        return self.outcome.schedule

    def kinds(self) -> set[str]:
        return {w.get("kind") for w in self.warnings}


def ends(j: Judge) -> Violation | None:
    o = j.outcome
    if o.returncode is None:
        return Violation("ends", f"still running at its bound, {o.bound:.0f} s: killed")
    if j.survivable and o.returncode != 0:
        tail = o.stderr.strip().splitlines()[-1:] or ["(nothing on stderr)"]
        return Violation("ends", f"exit status {o.returncode} after {o.wall:.1f} s: {tail[0]}")
    return None


def clean(j: Judge) -> Violation | None:
    o = j.outcome
    left = [
        *(f"process {p}" for p in o.leftover_processes),
        *(f"registry {r}" for r in o.leftover_registry),
        *(f"namespace {n}" for n in o.leftover_namespaces),
        *(f"file $TMPDIR/{f}" for f in o.leftover_files),
    ]
    return Violation("clean", "; ".join(left[:5])) if left else None


def accounted(j: Judge) -> Violation | None:
    rec = j.recording
    if rec is None:
        return Violation("accounted", f"the recording does not open: {j.opened}")
    steps = j.schedule.steps
    gone_at = _membership(rec)
    for sent in j.outcome.sent:
        if sent.returncode == 0 or isinstance(sent.answer, dict):
            continue  # done, or refused with an answer
        step = steps[sent.index]
        why = sent.error or f"exit status {sent.returncode}"
        if sent.t is not None and sent.t >= j.schedule.duration - j.design.T:
            j.notes.append(f"the operator's {step.describe()} was not done: the run had ended")
            continue
        addressee = "topology/0" if step.action in ("set", "remove", "add") else None
        if addressee and not _alive_at(gone_at.get(addressee, []), sent.t):
            j.notes.append(f"the operator's {step.describe()} was not done: {addressee} was down")
            continue
        return Violation("accounted", f"the operator's {step.describe()}: {why}")
    sent = {s.index for s in j.outcome.sent}
    refused = {s.index for s in j.outcome.sent if s.returncode != 0}
    not_done = {k for k, s in enumerate(steps) if s.by != "script" and k not in sent}
    cut = min(
        (w.get("t") or 0.0 for w in j.warnings if w.get("kind") == "recording_short"),
        default=math.inf,
    )  # the recording stops there, and says so
    unable = {w.get("t") for w in j.warnings if w.get("kind") == "fault_not_done"}
    for k, step in enumerate(steps):
        if k in refused | not_done or step.at >= cut or _recorded_fault(rec, step):
            continue
        if step.by == "script" and step.at in unable:
            j.notes.append(f"{step.describe()} (t = {step.at:g}) was not done, and said so")
            continue
        return Violation("accounted", f"{step.describe()} (t = {step.at:g}) is not in faults")
    for k, step in enumerate(steps):
        role = step.target.split("/")[0]
        if k in refused | not_done or step.at >= cut:
            continue
        if step.action not in ("kill", "restart") or role == "router":
            continue
        changes = gone_at.get(step.target, [])
        if step.action == "kill" and not any(not up for _t, up in changes):
            return Violation("accounted", f"{step.describe()}: no departure in membership")
        if step.action == "restart" and sum(up for _t, up in changes) < 2:
            return Violation("accounted", f"{step.describe()}: no return in membership")
    missed = _unrecorded_change(j, rec, cut)
    if missed is not None:
        return Violation("accounted", missed)
    T = j.design.T
    said = {w.get("kind") for w in j.warnings} & set(RUN_WIDE)
    have = {(e, a) for e, a, _t, _x in rec.estimates}
    last = max((e for e, _a in have), default=0)
    for a in range(1, j.design.m + 1):
        # cut off, an agent goes on alone: what it estimated meanwhile may come once its
        # link is back, while the recording still has it gone
        gone = [g for g in _gone_spans(gone_at.get(f"agent/{a}", [])) if not _cut_off(rec, a, g)]
        away = _away_spans(j, a)
        for e in range(1, last + 1):
            t = e * T
            if (e, a) in have and any(lo + T < t < hi - T for lo, hi in gone):
                return Violation("accounted", f"agent {a} has an estimate at t = {t:g} s, gone")
            if (e, a) in have or said or _names(j.warnings, a):
                continue
            if not any(lo <= t <= hi for lo, hi in away):
                return Violation(
                    "accounted", f"agent {a}'s estimate at t = {t:g} s is missing, unsaid"
                )
    return None


def honest(j: Judge) -> Violation | None:
    if j.survivable and (bad := j.kinds() & set(NEVER)):
        return Violation("honest", f"warning {sorted(bad)[0]} on a survivable schedule")
    if j.recording is None:
        return None
    t, rel = _relative(j)
    promise = _promise(j.design, t)
    reach = _reaches(j)
    for k, tk in enumerate(t):
        worst = np.nanmax(rel[k]) if np.isfinite(rel[k]).any() else math.nan
        if not worst > max(PROMISE_FACTOR * promise[k], PROMISE_FLOOR):
            continue
        if any(lo <= tk <= hi for lo, hi in reach):
            continue
        return Violation(
            "honest",
            f"t = {tk:g} s: relative error {worst:.2g} against the promised {promise[k]:.2g}, "
            "with no fault or warning to explain it",
        )
    return None


def converges(j: Judge) -> Violation | None:
    if not j.survivable:
        if j.warnings:
            return None
        return Violation("converges", "a schedule beyond what the config can lose, unsaid")
    if j.recording is None:
        return None
    t, rel = _relative(j)
    since = j.done.undone + recovery(j.design)
    after = t >= since - 1e-9
    if not after.any():
        j.notes.append(
            f"converges not judged: the last fault was undone at t = {j.done.undone:g} s, "
            f"and the run ended before t = {since:.3g} s"
        )
        return None
    bad = after & ~np.all(rel < CONVERGED, axis=1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        return Violation(
            "converges",
            f"t = {t[k]:g} s (from {since:.3g} s every agent below {CONVERGED:g}): "
            f"relative errors {np.array2string(rel[k], precision=2)}",
        )
    return None


def reproducible(first: Outcome, second: Outcome) -> Violation | None:
    """Whether two lockstep runs of one scripted schedule recorded the same estimates."""
    try:
        a, b = Recording(first.run), Recording(second.run)
    except (HobsError, OSError) as exc:
        return Violation("reproducible", f"a recording does not open: {exc}")
    ea = {(e, g): x for e, g, _t, x in a.estimates}
    eb = {(e, g): x for e, g, _t, x in b.estimates}
    if ea.keys() != eb.keys():
        only = sorted(ea.keys() ^ eb.keys())[0]
        return Violation("reproducible", f"event {only[0]} of agent {only[1]} in one run only")
    for key in sorted(ea):
        if ea[key] != eb[key]:
            xa, xb = np.frombuffer(ea[key], "<f8"), np.frombuffer(eb[key], "<f8")
            return Violation(
                "reproducible",
                f"event {key[0]} of agent {key[1]}: estimates differ by "
                f"{np.max(np.abs(xa - xb)):.3g}",
            )
    return None


CHECKS: tuple[Callable[[Judge], Violation | None], ...] = (
    ends,
    clean,
    accounted,
    honest,
    converges,
)


def judge(outcome: Outcome, design: Design, survivable: bool) -> tuple[list[Violation], list[str]]:
    """Every check of one run but ``reproducible`` (which needs two): what broke, and what
    could not be judged."""
    j = Judge(outcome, design, survivable)
    return [v for check in CHECKS if (v := check(j)) is not None], j.notes


# -- reading the run -----------------------------------------------------------------------
def _recorded_fault(rec: Recording, step) -> bool:
    """Whether the recording's ``faults`` holds ``step``."""
    return any(recorded_as(step, kind, detail or "") for _w, _t, kind, detail in rec.faults)


def _cut_off(rec: Recording, agent: int, span: tuple[float, float]) -> bool:
    """Whether a ``cut`` of ``agent``'s host began by the end of ``span`` and was restored
    no sooner than its start (the departure is the cut's, not a death)."""
    label = f"agent/{agent}"
    rows = [(t, kind) for _w, t, kind, d in rec.faults if t is not None and label in (d or "")]
    restores = [t for t, kind in rows if kind == "restore"]
    for t0 in (t for t, kind in rows if kind == "cut"):
        t1 = min((t for t in restores if t >= t0), default=math.inf)
        if t0 <= span[1] and t1 >= span[0]:
            return True
    return False


SAME_CHANGE = 3.0
"""Wall seconds within which the launcher and the recorder see one token come or go."""


def _unrecorded_change(j: Judge, rec: Recording, cut: float) -> str | None:
    """The first token of the plant, an agent or the controller that the launcher saw come
    or go (the summary's ``membership_seen``) and the recording's ``membership`` lacks
    (None: none). Left out: the departures at the run's end, what comes after the recording
    stops (``cut``), and the spans in which a router or the recorder was down, frozen or
    starting again (the launcher and the recorder then see through different links, or the
    recorder not at all: one started again asks the launcher only for what came before its
    own start)."""
    seen = j.summary.get("membership_seen")
    if not isinstance(seen, list):
        return None  # the summary of a version that did not keep it
    T = j.design.T
    blind: list[tuple[float, float]] = []
    since: dict[str, float] = {}
    for step in j.done.steps:
        if step.target.startswith("router/") or step.target == "recorder/0":
            if step.action in ("kill", "stop"):
                since.setdefault(step.target, step.at)
            elif step.action in ("restart", "cont"):
                # a recorder started again does not hear what comes while it starts (soak
                # seed 45: a thawed agent's exit 0.4 s after the new recorder's start)
                blind.append((since.pop(step.target, step.at) - T, step.at + 3 * T))
    blind += [(t0 - T, math.inf) for t0 in since.values()]
    rows = [(w, f"{role}/{i}", bool(up)) for w, _t, role, i, up in rec.membership]
    for m in seen:
        name, up, t = f"{m['role']}/{m['ident']}", bool(m["alive"]), m["t"]
        if m["role"] not in ("plant", "agent", "topology") or t >= cut:
            continue
        if (not up and t >= j.design.duration - T) or any(lo <= t <= hi for lo, hi in blind):
            continue
        if not any(n == name and a == up and abs(w - m["wall"]) <= SAME_CHANGE for w, n, a in rows):
            went = "came" if up else "went"
            return f"{name} {went} at t = {t:g} s as the launcher saw it: not in membership"
    return None


def _membership(rec: Recording) -> dict[str, list[tuple[float | None, bool]]]:
    """Each member's recorded arrivals and departures, in order: (simulated time, alive)."""
    out: dict[str, list[tuple[float | None, bool]]] = {}
    for _wall, t, role, ident, alive in rec.membership:
        out.setdefault(f"{role}/{ident}", []).append((t, bool(alive)))
    return out


def _alive_at(changes, t: float | None) -> bool:
    """Whether the last change recorded at or before ``t`` was an arrival."""
    state = False
    for at, up in changes:
        if at is not None and t is not None and at > t:
            break
        state = up
    return state


def _gone_spans(changes) -> list[tuple[float, float]]:
    """The simulated spans between a recorded departure and the next arrival (or the end)."""
    spans, since = [], None
    for t, up in changes:
        if t is None:
            continue
        if not up and since is None:
            since = t
        elif up and since is not None:
            spans.append((since, t))
            since = None
    if since is not None:
        spans.append((since, math.inf))
    return spans


def _away_spans(j: Judge, agent: int) -> list[tuple[float, float]]:
    """The simulated spans in which ``agent`` may have no estimate: from a fault done to it
    (recorded in ``faults``) or its departure, one event before, to its next arrival and
    the time it then listens (``rejoin_listen``) and one event more; and those in which the
    graph had it absent."""
    design, rec = j.design, j.recording
    assert rec is not None
    listen = design.rejoin_listen[agent - 1] if design.rejoin_listen else 0.0
    label = f"agent/{agent}"
    arrivals = [t for t, up in _membership(rec).get(label, []) if up and t is not None]
    starts = [
        t
        for _w, t, kind, detail in rec.faults
        if t is not None and kind in FAULTED and label in (detail or "")
    ]
    starts += [t for t, up in _membership(rec).get(label, []) if not up and t is not None]
    spans = []
    for t0 in starts:
        back = [t for t in arrivals if t >= t0]
        spans.append((t0 - 2 * design.T, back[0] + listen + 2 * design.T if back else math.inf))
    for version, after in zip(rec.graph, [*rec.graph[1:], None], strict=False):
        if agent in (version.get("absent") or []):
            end = math.inf if after is None else after["at"] + listen + 2 * design.T
            spans.append((version["at"] - 2 * design.T, end))
    return spans


def _names(warnings: list[dict], agent: int) -> bool:
    return any(
        f"agent {agent}" in (w.get("message") or "") or f"agent/{agent}" in (w.get("message") or "")
        for w in warnings
    )


def _relative(j: Judge) -> tuple[np.ndarray, np.ndarray]:
    """Event times, and every agent's relative error at them (NaN: not recorded)."""
    assert j.recording is not None
    traj = from_recording(j.design, j.recording)
    err = np.linalg.norm(traj.event_xhat - traj.event_x[:, None, :], axis=2)
    return traj.event_t, err / np.linalg.norm(traj.event_x, axis=1)[:, None]


def _promise(design: Design, t: np.ndarray) -> np.ndarray:
    """The undisturbed simulator's largest relative error of any agent at each ``t``."""
    sim = simulate(design)
    rel = np.linalg.norm(sim.event_xhat - sim.event_x[:, None, :], axis=2)
    worst = np.max(rel / np.linalg.norm(sim.event_x, axis=1)[:, None], axis=1)
    at = dict(zip(np.round(sim.event_t / design.T).astype(int).tolist(), worst, strict=True))
    return np.array([at.get(round(tk / design.T), math.inf) for tk in t])


def _reaches(j: Judge) -> list[tuple[float, float]]:
    """The simulated spans a fault can explain an error in: each episode that reaches the
    estimates, from its start to its end and the design's ``recovery``; each fault the
    launcher did on its own (an agent cut off and started again); each warning that
    explains errors, from its time on."""
    rec = recovery(j.design)
    spans = [(e.start - j.design.T, e.end + rec) for e in j.done.episodes if e.kind in ESTIMATING]
    if j.schedule.network:
        spans.append((0.0, math.inf))
    for w in j.warnings:
        if w.get("kind") in EXPLAINS or w.get("kind") in RUN_WIDE:
            spans.append((w.get("t") or 0.0, math.inf))
    if j.recording is not None:
        for _wall, t, kind, detail in j.recording.faults:
            if (
                t is not None
                and kind in FAULTED
                and ("agent" in (detail or "") or "plant" in (detail or ""))
            ):
                spans.append((t - j.design.T, t + rec))
    return spans
