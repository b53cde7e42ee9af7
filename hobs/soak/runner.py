"""One seed's run: its config written, ``hobs swarm up`` started on it as a user would, the
operator's steps sent as ``hobs`` commands when the run's own clock (the recorded truth)
reaches them, and what is left afterwards looked for. Everything is a real process; the
runner only watches and types.

Each seed runs in a directory of its own (``DIR/seed-<S>/``): the run directory
(``run/``), the config it ran (``config.toml``), a runtime directory for the swarm's
registry (``HOBS_RUNTIME_DIR``) and a ``TMPDIR``, so that what a run leaves behind is its
own and can be told apart (``clean``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hobs.core.design import Design
from hobs.deploy.swarm import END_GRACE, RESTART_UP, STALL, START_TIMEOUT, STOP_GRACE
from hobs.recorder.store import Recording
from hobs.soak import script
from hobs.soak.schedule import LEASE, Schedule, Step, with_times

POLL = 0.05
"""Seconds between two looks at the run's recorded time while operator steps are due."""
COMMAND_TIMEOUT = 60.0
"""Seconds an operator's command may take before the runner gives up on it."""
STALE = 0.5
"""Seconds the recorded time may stand still before the runner asks the plant instead."""
STUCK = 1.5
"""Lockstep: wall seconds the run's time may stand still before the operator's step that
brings the plant (or a hub's router) back is sent, whenever it was due."""
LEFT_GRACE = 3.0
"""Seconds after the launcher's exit within which its members must be gone."""


@dataclass(frozen=True)
class Setup:
    """What every seed of one soak shares."""

    config: Path
    base: dict[str, Any]
    """The config as TOML data."""
    design: Design
    mode: str
    speed: float
    out: Path
    deploy: Path | None = None
    links: str | None = None


@dataclass(frozen=True)
class Sent:
    """An operator's step as it was sent: when (wall, and the run's recorded time), how the
    command ended, and its answer."""

    index: int
    """Its place in ``Schedule.steps``."""
    wall: float
    t: float | None
    returncode: int
    answer: dict[str, Any] | None
    error: str


@dataclass
class Outcome:
    """What one run of a schedule did and left: the evidence the invariants judge."""

    schedule: Schedule
    home: Path
    run: Path
    config: Path
    returncode: int | None
    """None: it did not end on its own within ``bound`` and was killed."""
    wall: float
    bound: float
    sent: list[Sent] = field(default_factory=list)
    leftover_processes: list[str] = field(default_factory=list)
    leftover_registry: list[str] = field(default_factory=list)
    leftover_namespaces: list[str] = field(default_factory=list)
    leftover_files: list[str] = field(default_factory=list)
    stderr: str = ""

    @property
    def as_done(self) -> Schedule:
        """The schedule as it was done: every step a script at the time it took effect."""
        return with_times(self.schedule, done_times(self))

    @property
    def summary(self) -> dict[str, Any] | None:
        """The run's ``summary.json`` (None: not written)."""
        try:
            return json.loads((self.run / "summary.json").read_text())
        except (OSError, ValueError):
            return None


def bound(design: Design, schedule: Schedule, mode: str, speed: float) -> float:
    """Wall seconds within which a run of ``schedule`` ends on its own, from the
    launcher's own limits: the start-up (``START_TIMEOUT``), the run (realtime: its
    duration over the speed; lockstep: every event may take up to ``STALL`` before the
    launcher calls the run stalled), a restart's coming up (``RESTART_UP``) for every
    step, and the ending (a lease for the last departures, ``END_GRACE`` for the recorder
    to catch up, ``STOP_GRACE`` twice for members to stop)."""
    if mode == "realtime":
        running = schedule.duration / speed
    else:
        running = math.floor(schedule.duration / design.T + 1e-9) * STALL
    ending = LEASE + END_GRACE + 2 * STOP_GRACE
    return START_TIMEOUT + running + len(schedule.steps) * RESTART_UP + ending


def run(
    setup: Setup,
    schedule: Schedule,
    name: str,
    *,
    everything: bool = False,
    on_progress: Callable[[float], None] | None = None,
) -> Outcome:
    """Run ``schedule`` once in ``setup.out/name``: its scripted steps in the config (with
    ``everything``, all of them: a reproduction), the operator's sent as commands."""
    home = setup.out / name
    runtime, tmp, rundir = home / "runtime", home / "tmp", home / "run"
    for d in (runtime, tmp):
        d.mkdir(parents=True, exist_ok=True)
    config = home / "config.toml"
    data = script.config_data(setup.base, schedule, everything=everything)
    config.write_text(script.toml_text(data, header=f"hobs soak: {name} of {setup.config}"))
    swarm = f"soak-{schedule.seed}-{os.getpid()}"
    env = dict(os.environ, HOBS_RUNTIME_DIR=str(runtime), TMPDIR=str(tmp))
    argv = [sys.executable, "-m", "hobs", "swarm", "up", str(config), "--out", str(rundir)]
    argv += ["--force", "--mode", setup.mode, "--swarm", swarm, "--json", "--no-figures"]
    if setup.mode == "realtime":
        argv += ["--speed", f"{setup.speed:g}"]
    if setup.deploy is not None:
        argv += ["--deploy", str(setup.deploy)]
    if setup.links is not None:
        argv += ["--links", setup.links]
    namespaces = _namespaces() if setup.deploy is not None else None
    limit = bound(setup.design, schedule, setup.mode, setup.speed)
    started = time.monotonic()
    due = [] if everything else [(k, s) for k, s in enumerate(schedule.steps) if s.by != "script"]
    sent: list[Sent] = []
    with open(home / "swarm.stdout", "wb") as out, open(home / "swarm.stderr", "wb") as err:
        process = subprocess.Popen(
            argv, stdout=out, stderr=err, env=env, cwd=home, start_new_session=True
        )
        speed = setup.speed if setup.mode == "realtime" else None
        clock = RunClock(rundir, swarm, env, home, speed)
        try:
            while process.poll() is None and time.monotonic() - started < limit:
                now = clock.now() if due else recorded_time(rundir)
                if on_progress is not None and now is not None:
                    on_progress(now)
                if due and now is not None and now >= due[0][1].at:
                    index, step = due.pop(0)
                    sent.append(_send(index, step, swarm, env, home, now))
                    continue
                if due and setup.mode == "lockstep" and now is not None and clock.still() > STUCK:
                    # time stands still while the plant (or a hub's router) is down: as the
                    # launcher does with a script, the step that brings it back is due now,
                    # if the operator took it down (before the stream starts time stands
                    # still too)
                    down = _taken_down(schedule, sent)
                    back = next(
                        (d for d in due if _brings_back(d[1]) and d[1].target in down), None
                    )
                    if back is not None:
                        due.remove(back)
                        sent.append(_send(*back, swarm, env, home, now))
                        continue
                time.sleep(POLL)
        finally:
            returncode = process.poll()
            if returncode is None:
                _end(process)
    wall = time.monotonic() - started
    (home / "operator.json").write_text(
        json.dumps([dataclasses.asdict(x) | {"step": schedule.steps[x.index].describe()}
                    for x in sent], indent=1) + "\n"
    )  # fmt: skip
    outcome = Outcome(schedule, home, rundir, config, returncode, wall, limit, sent)
    outcome.stderr = (home / "swarm.stderr").read_text(errors="replace")
    _look_for_leftovers(outcome, runtime, tmp, namespaces)
    return outcome


class RunClock:
    """The run's simulated time, as an operator can know it: the recording's latest truth,
    and while that stands still for ``STALE`` seconds (the recorder is down, or the
    plant): in realtime, where time is the wall clock's, the last one and the wall time
    since times the speed; in lockstep, the plant's own status (``hobs get plant``)."""

    def __init__(
        self, rundir: Path, swarm: str, env: dict, home: Path, speed: float | None
    ) -> None:
        self.rundir, self.swarm, self.env, self.home = rundir, swarm, env, home
        self.speed = speed
        """None: lockstep."""
        self.last: float | None = None
        self.since = time.monotonic()

    def now(self) -> float | None:
        t = recorded_time(self.rundir)
        if t is not None and t != self.last:
            self.last, self.since = t, time.monotonic()
            return t
        if time.monotonic() - self.since < STALE or self.last is None:
            return self.last
        if self.speed is not None:
            return self.last + (time.monotonic() - self.since) * self.speed
        asked = self._plant_time()
        if asked is not None and (self.last is None or asked > self.last):
            self.last, self.since = asked, time.monotonic()
        return self.last

    def still(self) -> float:
        """Wall seconds since the run's time last moved."""
        return time.monotonic() - self.since

    def _plant_time(self) -> float | None:
        argv = [sys.executable, "-m", "hobs", "get", "plant", "--json", "--swarm", self.swarm]
        try:
            done = subprocess.run(
                argv, capture_output=True, text=True, env=self.env, cwd=self.home, timeout=30
            )
            return float(json.loads(done.stdout)["t"]) if done.returncode == 0 else None
        except (subprocess.TimeoutExpired, ValueError, KeyError, TypeError):
            return None


def _taken_down(schedule: Schedule, sent: list[Sent]) -> set[str]:
    """The members the operator's steps sent so far leave killed or stopped."""
    last: dict[str, str] = {}
    for x in sent:
        step = schedule.steps[x.index]
        last[step.target] = step.action
    return {target for target, action in last.items() if action in ("kill", "stop")}


def _brings_back(step: Step) -> bool:
    return step.target in ("plant/0", "router/0") and step.action in ("restart", "cont")


def recorded_time(rundir: Path) -> float | None:
    """The latest simulated time the run's recording holds (None: nothing yet)."""
    db = rundir / "recording.db"
    if not db.exists():
        return None
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
            (t,) = conn.execute("SELECT max(t) FROM truth").fetchone()
    except sqlite3.Error:
        return None
    return None if t is None else float(t)


def _send(index: int, step: Step, swarm: str, env: dict, home: Path, now: float) -> Sent:
    wall = time.time()
    argv = [sys.executable, "-m", "hobs", *script.operator_argv(step, swarm)]
    try:
        done = subprocess.run(
            argv, capture_output=True, text=True, env=env, cwd=home, timeout=COMMAND_TIMEOUT
        )
    except subprocess.TimeoutExpired:
        return Sent(index, wall, now, -1, None, f"no answer within {COMMAND_TIMEOUT:g} s")
    answer = None
    with contextlib.suppress(ValueError):
        answer = json.loads(done.stdout)
    error = done.stderr.strip().splitlines()[-1] if done.stderr.strip() else ""
    return Sent(index, wall, now, done.returncode, answer, error)


def _end(process: subprocess.Popen) -> None:
    """A run past its bound: Ctrl-C first (its own ending), then SIGKILL to its group."""
    with contextlib.suppress(ProcessLookupError):
        process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=END_GRACE + 2 * STOP_GRACE)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=10)


def _look_for_leftovers(
    outcome: Outcome, runtime: Path, tmp: Path, namespaces: set[str] | None
) -> None:
    """What the run left: processes that still carry its runtime directory (every member
    inherits it), registry entries, namespaces that were not there before (``namespaces``:
    those there were; None for a swarm on this machine alone, which makes none, while
    other work on the machine may), files in its ``TMPDIR``. Processes are looked for for ``LEFT_GRACE``, then ended (they are the
    run's own), so that the next run starts clean."""
    deadline = time.monotonic() + LEFT_GRACE
    while (left := _processes_of(runtime)) and time.monotonic() < deadline:
        time.sleep(0.1)
    outcome.leftover_processes = [f"pid {pid}: {cmd}" for pid, cmd in left]
    for pid, _ in left:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    outcome.leftover_registry = sorted(
        p.name for p in runtime.rglob("*") if p.is_file() and not p.name.endswith(".lock")
    )
    if namespaces is not None:
        outcome.leftover_namespaces = sorted(
            n for n in _namespaces() - namespaces if not OTHER_LAB.match(n)
        )
    outcome.leftover_files = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*"))


def _processes_of(runtime: Path) -> list[tuple[int, str]]:
    """Processes whose environment holds ``HOBS_RUNTIME_DIR=runtime`` (pid, command)."""
    mark = f"HOBS_RUNTIME_DIR={runtime}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if mark not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        found.append((int(entry.name), cmd.strip()))
    return found


OTHER_LAB = re.compile(r"^hb[0-9a-f]{4}-")
"""The namespaces of a ``netns.Lab`` made by other work on the machine meanwhile (a test's:
its names carry a random tag), which a run's leftovers are not."""


def _namespaces() -> set[str]:
    """The network namespaces there are (``ip netns list``; none without ``ip``)."""
    try:
        listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    except OSError:
        return set()
    return {line.split()[0] for line in listed.stdout.splitlines() if line.strip()}


EFFECTIVE = re.compile(r"\bfrom t = ([-+0-9.eE]+) s\b")
"""Where a topology command's accepted answer says from when it holds."""


def done_times(outcome: Outcome) -> dict[int, tuple[float, float | None] | None]:
    """When each operator's step was done: a kill, restart, stop or cont at the simulated
    time of its row in the recording's ``faults`` (the row whose detail is the launcher's
    answer, which names the pid); a topology command at the time it was sent, taking
    effect when the controller's answer says. The time it was sent where neither says;
    None for a command that failed or was never sent (it was not done)."""
    try:
        faults = Recording(outcome.run).faults
    except Exception:  # the recording's own trouble is ``accounted``'s to say
        faults = []
    steps = outcome.schedule.steps
    sent_at = {x.index for x in outcome.sent}
    done: dict[int, tuple[float, float | None] | None] = {
        k: None for k, s in enumerate(steps) if s.by != "script" and k not in sent_at
    }  # an operator's step never sent (the run ended first) was not done
    for sent in outcome.sent:
        step = steps[sent.index]
        if sent.returncode != 0 and not isinstance(sent.answer, dict):
            done[sent.index] = None  # it failed: not done
            continue
        at = sent.t if sent.t is not None else step.at
        message = str((sent.answer or {}).get("message", ""))
        if step.action in ("set", "remove", "add"):
            found = EFFECTIVE.search(message) if (sent.answer or {}).get("ok") else None
            done[sent.index] = (at, float(found.group(1)) if found else None)
            continue
        rows = [t for _w, t, _k, detail in faults if message and detail == message]
        done[sent.index] = (rows[0] if rows and rows[0] is not None else at, None)
    return done


def recorded_as(step: Step, kind: str, detail: str) -> bool:
    """Whether a row of the recording's ``faults`` (``kind``, ``detail``) is ``step`` done:
    a kill, restart, stop or cont of its target; a partition or its healing; a topology
    command the launcher sent (``topology``, accepted or refused), or the graph change a
    command made (``graph``, whose reason names the change)."""
    if step.action in ("set", "remove", "add"):
        agent = step.target.split("/")[1]
        if kind == "topology":
            return detail.startswith(f"topology {step.action} {agent}")
        change = rf"\bN_{agent} = " if step.action == "set" else rf"\b{step.action} agent {agent}\b"
        return kind == "graph" and re.search(change, detail) is not None
    if step.action in ("partition", "heal"):
        return kind == step.action
    return kind == step.action and re.search(rf"\b{re.escape(step.target)}\b", detail) is not None
