"""A run as users see it: its summary and its figures, whether simulated or recorded.

``run_summary`` is the one builder behind ``hobs simulate --json`` and ``hobs report --json``;
``from_recording`` turns a recording (a swarm's, or one ``hobs simulate --out`` wrote) into
the simulator's ``Trajectory``, the estimates between events rebuilt exactly as
``x_i(t) = e^{A (t - t_j)} x_i(t_j)``.

A run's ``summary.json`` holds facts only the launcher had (the faults it injected, wall
times, the recorder's last status, its own warnings); ``refreshed_summary`` rebuilds the
rest from the recording and keeps those.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from hobs.core import theory
from hobs.core.design import Design
from hobs.core.theory import Constants
from hobs.files import write_atomic
from hobs.recorder.store import Recording
from hobs.report.summary import build_summary, jsonable, warning
from hobs.report.warnings import (
    FROM_RECORDING,
    agent_misses,
    from_recorder_status,
    missed_samples,
    misses_warning,
    read_processes,
    run_warnings,
)
from hobs.sim.simulator import Trajectory


def run_summary(
    design: Design, c: Constants, traj: Trajectory, source: str, **extra: Any
) -> dict[str, Any]:
    """The summary of a trajectory (simulated or recorded), with the design's context and,
    after ``extra["warnings"]``, what in the design keeps it from converging (``c.cautions``)."""
    given = list(extra.pop("warnings", None) or [])
    extra["warnings"] = given + [warning(kind, None, text) for kind, text in c.cautions]
    return build_summary(
        traj.event_t,
        traj.event_x,
        traj.event_xhat,
        [a.id for a in design.agents],
        c.lambda_,
        name=design.name,
        source=source,
        duration=float(traj.t[-1]) if traj.t.size else 0.0,
        n=design.n,
        m=design.m,
        q=design.q,
        T=design.T,
        tau=design.tau,
        h=design.h,
        q_bound=c.q_bound,
        certified_rate=c.certified_rate,
        observer_rate=c.observer_rate,
        **extra,
    )


def bounds(
    design: Design, c: Constants, t: np.ndarray, until: float | None = None
) -> list[tuple[str, np.ndarray]]:
    """The curves panel (c) overlays: Theorem 1's envelope and the certified bound.

    Both assume no disturbance and no noise; with either, only the envelope is drawn, marked so.
    The certified bound decays at the smaller of the certified rate and the local observers'
    rate (what ``hobs design`` prints as the certified decay), and its label says both. It
    holds for the config's agents and graphs only: with ``until`` (the first fault or graph
    change) it is drawn up to then.
    """
    out = []
    disturbed = design.disturbance.active or design.noise is not None
    envelope = theory.theorem_envelope(design, c, t)
    if envelope is not None:
        label = f"Theorem 1 envelope, $\\lambda$ = {c.lambda_:.3g}/s"
        if not c.q_satisfied:
            bound = (
                f"$10^{{{c.q_bound_log10:.1f}}}$" if c.q_bound_log10 is not None else c.q_bound_text
            )
            label += f"\n(q = {c.q} < {bound}: no guarantee)"
        out.append((label + ("\n(undisturbed)" if disturbed else ""), envelope))
    certified = None if disturbed else theory.certified_bound(design, c, t)
    if certified is not None and c.certified_rate is not None:
        rate = min(c.certified_rate, c.observer_rate)
        label = (
            f"certified bound, rate {rate:.3g}/s,\nthe min of the certified {c.certified_rate:.3g}/s\n"
            f"and the local observers' {c.observer_rate:.3g}/s"
        )
        if until is not None:
            certified = np.where(t <= until, certified, np.nan)
            label += "\n(up to the first fault: it holds\nfor the config's agents and graphs)"
        out.append((label, certified))
    return out


def figures(
    design: Design,
    c: Constants,
    traj: Trajectory,
    summary: dict[str, Any],
    out: Path,
    agent: int = 1,
    component: int = 3,
    marks: list[tuple[float, str]] | None = None,
) -> list[Path]:
    from hobs.report import plots  # matplotlib is slow to import

    per_agent = summary["per_agent_error"]
    changed = [when for when, mark in marks or [] if changes_estimates(mark)]
    return [
        plots.paper_figure(
            traj.t,
            traj.x,
            traj.xhat,
            traj.event_t,
            np.array(per_agent[str(agent)], dtype=float),
            bounds(design, c, traj.t, until=min(changed, default=None)),
            out / "figure.png",
            design.name,
            agent=agent,
            component=component,
            marks=marks,
        ),
        plots.agents_figure(traj.event_t, per_agent, out / "agents.png", design.name, marks=marks),
    ]


def changes_estimates(mark: str) -> bool:
    """Whether a mark (``marks_of``) changes the agents or their graph, which the certified
    bound assumes fixed; a fault of the plant, the recorder or the topology controller does not."""
    return not any(role in mark for role in ("plant/", "recorder/", "topology/"))


def from_recording(design: Design, rec: Recording) -> Trajectory:
    """The recording as a ``Trajectory``; agents missing at an event are NaN there."""
    from scipy.linalg import expm

    m, n, T = design.m, design.n, design.T
    E = design.event_samples
    t, x, k = rec.truth_t, rec.truth_x.reshape(-1, n), rec.truth_k
    by_event: dict[int, np.ndarray] = {}
    for j, agent, _, blob in rec.estimates:
        by_event.setdefault(j, np.full((m, n), np.nan))[agent - 1] = np.frombuffer(blob, "<f8")
    truth_at = dict(zip(k.tolist(), range(len(k)), strict=True))
    events = [j for j in sorted(by_event) if j * E in truth_at]
    event_t = np.array([j * T for j in events], dtype=float)
    event_x = np.array([x[truth_at[j * E]] for j in events]).reshape(-1, n)
    event_xhat = np.array([by_event[j] for j in events]).reshape(-1, m, n)
    # the estimates at the recorded instants, propagated from the last event
    xhat = np.full((len(t), m, n), np.nan)
    start = np.stack([a.xhat0 for a in design.agents])
    cache: dict[int, np.ndarray] = {}
    for r, kk in enumerate(k):
        j = int(kk // E)
        base = start if j == 0 else by_event.get(j)
        if base is None:
            continue
        offset = int(kk - j * E)
        M = cache.get(offset)
        if M is None:
            M = cache[offset] = expm(design.A * offset * design.h)
        xhat[r] = base @ M.T
    return Trajectory(
        t, x, xhat, np.zeros((len(t), 0)), np.zeros(0, dtype=int), event_t, event_x, event_xhat
    )


def source_of(rec: Recording) -> str:
    """``"simulator"`` for a recording ``hobs simulate --out`` wrote, else ``"swarm"``."""
    return "simulator" if rec.meta.get("mode") == "simulator" else "swarm"


def load_run_design(run: Path) -> Design:
    """The design a run used: the launcher's design file, else the config it recorded with
    the duration the recording says it ran for (``--duration`` is not in the config: without
    it, a 5 s run read as the config's 30 s lost every member at 5 s). Raises
    ``HobsError`` when neither says how long the run was."""
    from hobs import config as config_module
    from hobs.core.design import build
    from hobs.deploy import designs
    from hobs.errors import HobsError

    if (run / designs.DESIGN).exists():
        return designs.read(run)
    recorded = Recording(run).meta.get("duration")
    try:
        duration = float(recorded) if recorded is not None else None
    except ValueError:
        duration = None
    if duration is None:
        raise HobsError(
            f"{run / designs.DESIGN}: missing, and the recording does not say how long the run "
            f"was: its design cannot be rebuilt from {designs.CONFIG} alone"
        )
    return build(config_module.load(run / designs.CONFIG, run={"duration": duration}))


def marks_of(rec: Recording, design: Design) -> list[tuple[float, str]]:
    """Faults, graph changes and membership changes, for vertical lines in the figures.

    A process leaving after its work is done (an agent after its last event, the others
    after the plant's last sample) is not a fault and is not marked.
    """
    marks = [(t, f"{kind}: {detail}") for _, t, kind, detail in rec.faults if t is not None]
    injected = [(wall, detail) for wall, _, _, detail in rec.faults]
    finished = {agent for j, agent, _, _ in rec.estimates if j == design.events}
    end = design.events * design.T
    seen: dict[str, int] = {}
    for wall, t, role, ident, alive in rec.membership:
        name = f"{role}/{ident}"
        done = (role == "agent" and ident in finished) or (
            role != "agent" and t is not None and t >= end - design.T  # its clock may lag
        )
        explained = any(  # a fault did it: its own mark says so
            name in detail and 0 <= wall - when < EXPLAINED_WITHIN for when, detail in injected
        )
        if (
            name in seen
            and seen[name] != alive
            and t is not None
            and not (done and not alive)
            and not explained
        ):
            marks.append((t, f"{name} {'back' if alive else 'lost'}"))
        seen[name] = alive
    return sorted(marks)


EXPLAINED_WITHIN = 3.0
"""Wall seconds after a fault within which its member's membership change is its effect."""


def report_run(
    run: Path,
    design: Design | None = None,
    constants: Constants | None = None,
    plot: bool = False,
    extra: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], list[Path]]:
    """The summary of a recorded run (and its figures with ``plot``).

    The launcher passes what only it knows in ``extra``, kept in the summary as given:
    ``extra["recorder"]``, the recorder's last status, whose write errors become a warning,
    and ``extra["warnings"]``, its own, which come first in ``warnings``; the rest of
    ``warnings`` comes from the recording and ``RUN/processes.json``."""
    rec = Recording(run)
    design = design or load_run_design(run)
    constants = constants or theory.analyze(design)
    traj = from_recording(design, rec)
    marks = marks_of(rec, design)
    extra = dict(extra or {})
    found = run_warnings(design, rec, read_processes(run), extra.get("recorder"))
    misses = agent_misses(run, design) if source_of(rec) == "swarm" else {}
    if rec.meta.get("mode") == "lockstep":  # in realtime the deadline rule predicts over late ones
        found += missed_samples(run)
    elif rec.meta.get("mode") == "realtime":
        found += misses_warning(misses)
    if any(m is not None for m in misses.values()):  # no agent left a status: say nothing
        extra["misses"] = {
            str(i): None if m is None else dataclasses.asdict(m) for i, m in misses.items()
        }
    launcher = [w for w in extra.pop("warnings", None) or [] if jsonable(w) not in found]
    summary = run_summary(
        design,
        constants,
        traj,
        source=source_of(rec),
        mode=rec.meta.get("mode"),
        swarm=rec.meta.get("swarm"),
        recorded=rec.counts(),
        marks=[{"t": t, "what": w} for t, w in marks],
        warnings=launcher + found,
        **extra,
    )
    written = []
    if plot and traj.t.size:
        written = figures(design, constants, traj, summary, run, marks=marks)
    return summary, written


def read_summary(run: Path) -> dict[str, Any]:
    """``RUN/summary.json`` as written, or ``{}`` if there is none or it is not JSON."""
    try:
        data = json.loads((run / "summary.json").read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def launcher_facts(old: dict[str, Any]) -> dict[str, Any]:
    """The ``extra`` that rebuilds ``old`` with the launcher's facts: its recorder status and
    the warnings neither the recording nor that status settle (those they do are found
    again)."""
    extra: dict[str, Any] = {}
    if isinstance(old.get("recorder"), dict):
        extra["recorder"] = old["recorder"]
    kept = [
        w
        for w in old.get("warnings") or []
        if isinstance(w, dict)
        and w.get("kind") not in FROM_RECORDING
        and not from_recorder_status(w)
    ]
    if kept:
        extra["warnings"] = kept
    return extra


def refreshed_summary(
    run: Path, plot: bool = False, old: dict[str, Any] | None = None
) -> tuple[dict[str, Any], list[Path]]:
    """``report_run`` on top of the old ``summary.json``: every field it recomputes replaced,
    every other one (``faults_injected``, ``wall``, ...) kept, the launcher's warnings first."""
    old = read_summary(run) if old is None else old
    summary, written = report_run(run, plot=plot, extra=launcher_facts(old))
    return {**old, **summary}, written


def write_summary(run: Path, summary: dict[str, Any]) -> Path:
    """Write ``RUN/summary.json`` atomically: a reader sees the old file or the new one."""
    path = run / "summary.json"
    text = json.dumps(jsonable(summary), indent=1, allow_nan=False) + "\n"
    write_atomic(path, text)
    return path
