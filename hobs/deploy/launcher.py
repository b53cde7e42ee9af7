"""The launcher of ``hobs swarm up``: ``run(port, swarm)`` from the first member started to
the last one stopped, under one ``asyncio.TaskGroup``.

On its ``port`` (``launcher/0``) the launcher answers ``control/launcher``
(``LauncherRequest`` -> ``LauncherReply``: kill, restart, stop or cont a member; a request
the port turned away, stale or malformed, is answered ``ok=False`` with why, and counted in
its status's ``rejected``) and ``status/launcher/0`` (``LauncherStatus``); it follows the
plant's ``Clock`` (the ``FaultClock`` scripted faults wait on) and every member's liveliness
token. It starts the members, waits until each one's token is seen, runs the scripted
faults and, if asked, keeps a ``Monitor`` (the live view's data) fresh, until the run is
over, fails or is interrupted; then it stops every member and writes ``RUN/processes.json``.
What happened comes back as an ``Outcome``; the command line prints it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hobs.deploy.faults import Fault
from hobs.deploy.member import final_status_file
from hobs.deploy.monitor import Monitor, refresh
from hobs.deploy.swarm import Member, Swarm, wait_event
from hobs.node.port import Port, Request
from hobs.node.runtime import EXIT_CANNOT_WRITE, read_final_status, reserve_path
from hobs.protocol.codec import Rejected
from hobs.protocol.control import (
    LauncherReply,
    LauncherRequest,
    LauncherStatus,
    MembershipSeen,
    RecorderStatus,
)
from hobs.protocol.messages import Clock

log = logging.getLogger("hobs")

READY_TIMEOUT = 30.0
"""Seconds every member has to show its liveliness token after it was started."""
VIEW_PERIOD = 0.25
"""Seconds between two refreshes of the live view's statuses."""
RECORDER_QUERY = 0.5
"""Seconds the launcher waits for the recorder's last status at the end of the run."""

CANCEL_AGAIN = 0.1
"""Seconds after which a task that is still running is cancelled again (see ``cancel``)."""

EXIT_INCOMPLETE = EXIT_CANNOT_WRITE
"""The launcher's exit status when the recording is incomplete (the recorder could not
write rows: ``recorder_failed``), whether that cut the run short or not, unless it was
interrupted: 74, as the recorder's own (``EX_IOERR``)."""

EXIT_CODES = {
    "interrupted": 130,
    "startup_failed": 1,
    "cannot_write": EXIT_INCOMPLETE,
    "stalled": 1,
    "not_started": 1,
    "run_dir_gone": 1,
}
"""The launcher's exit status by why the run ended (0 otherwise; see ``EXIT_INCOMPLETE``)."""


@dataclass(frozen=True)
class Outcome:
    """How a run went, for the summary and the exit status."""

    code: int
    """0, 1 (it did not come up or start, or stalled), 74 (the recording is incomplete:
    ``EXIT_INCOMPLETE``), 130 (interrupted)."""
    ended: str | None
    """Why it ended before its end: None (it did not), ``interrupted``, ``startup_failed``,
    ``cannot_write``, ``stalled``, ``not_started``, ``run_dir_gone`` or ``deadline``."""
    startup_s: float | None
    """Wall seconds until every member was up (None: it never was)."""
    run_wall_s: float | None
    """Wall seconds from then until the run was over."""
    recorder: RecorderStatus | None
    """The recorder's account: the status it left as it exited (``closed``), else the last
    it gave while running (None: neither)."""
    warnings: list[dict[str, Any]] = field(default_factory=list)
    faults_done: list[str] = field(default_factory=list)
    membership_seen: list[MembershipSeen] = field(default_factory=list)
    """Every token that came or went, as the launcher saw it (the summary keeps it)."""
    missing: list[str] = field(default_factory=list)
    """Members never seen, when the swarm did not come up."""
    error: str | None = None
    """The one line to print as an error (what the recorder could not write, and why)."""

    @property
    def wall(self) -> dict[str, float]:
        """The timing as the summary keeps it (``wall``)."""
        out = {}
        if self.startup_s is not None:
            out["startup_s"] = self.startup_s
        if self.run_wall_s is not None:
            out["run_wall_s"] = self.run_wall_s
        return out


async def run(
    port: Port,
    swarm: Swarm,
    *,
    interrupted: asyncio.Event | None = None,
    monitor: Monitor | None = None,
    on_up: Callable[[float], None] | None = None,
    ready_timeout: float = READY_TIMEOUT,
) -> Outcome:
    """Launch ``swarm`` and supervise it until the run is over or ``interrupted`` is set;
    ``on_up(seconds)`` once every member is up; ``monitor``, when given, is attached and
    kept fresh for a live view (``monitor.settled`` once every member is up). Every member
    is stopped on the way out, whatever happens."""
    interrupted = interrupted if interrupted is not None else asyncio.Event()
    serve(port, swarm)
    if monitor is not None:
        monitor.attach()
    port.ready()
    started = time.monotonic()
    up_at: float | None = None
    ended: str | None = None
    recorder: RecorderStatus | None = None
    try:
        try:
            async with asyncio.TaskGroup() as tg:
                helpers = [tg.create_task(_relay(interrupted, swarm))]
                try:
                    await swarm.start()
                    came_up = await _come_up(swarm, interrupted, ready_timeout)
                    if came_up is None:
                        ended = "interrupted"
                    elif not came_up:
                        ended = "startup_failed"
                    else:
                        up_at = time.monotonic()
                        swarm.phase = "running"
                        if monitor is not None:
                            monitor.settled = True
                            helpers.append(tg.create_task(refresh(monitor, VIEW_PERIOD)))
                        if on_up is not None:
                            on_up(up_at - started)
                        swarm.warn_network_faults()
                        swarm.warn_insecure()
                        helpers.append(tg.create_task(swarm.run_faults(swarm.plan.scripted)))
                        ended = await swarm.wait_finished(interrupted)
                finally:
                    await cancel(helpers)
        except BaseExceptionGroup as group:
            raise group.exceptions[0] from None
        over_at = time.monotonic()
        if ended == "interrupted" and up_at is not None:
            swarm.warn(
                "interrupted",
                f"the run was interrupted at t = {swarm.clock.t:.6g} s (Ctrl-C, SIGTERM, "
                "SIGHUP or hobs swarm down): stopped",
                swarm.clock.t,
            )
        if ended is None and up_at is not None and not await swarm.recorder_caught_up():
            swarm.warn(
                "recorder_behind",
                "the recorder had not recorded the end of the run when it was stopped",
                swarm.clock.t,
            )
        if up_at is not None:
            found = await port.status_of("recorder/0", RECORDER_QUERY)
            recorder = found if isinstance(found, RecorderStatus) else None
    finally:
        await swarm.stop()
        try:
            if not swarm.plan.gone():
                swarm.plan.write_manifest()
        except OSError as exc:
            out = swarm.plan.out / "processes.json"
            swarm.warn("not_written", f"could not write {out}: {exc.strerror}")
    recorder = final_recorder_status(swarm.plan.out, swarm.members["recorder/0"], recorder)
    error = recording_incomplete(swarm, recorder, cut_short=ended == "cannot_write")
    code = EXIT_CODES.get(ended or "", 0)
    if error is not None and ended != "interrupted":
        code = EXIT_INCOMPLETE
    return Outcome(
        code=code,
        ended=ended,
        startup_s=None if up_at is None else up_at - started,
        run_wall_s=None if up_at is None else over_at - up_at,
        recorder=recorder,
        warnings=list(swarm.warnings),
        faults_done=list(swarm.faults_done),
        membership_seen=list(swarm.membership_seen),
        missing=sorted(set(swarm.members) - swarm.seen) if ended == "startup_failed" else [],
        error=error,
    )


def serve(port: Port, swarm: Swarm) -> None:
    """The launcher's queryables, its clock and its view of the members' tokens."""
    keys = port.keys
    port.subscribe(keys.clock, Clock, lambda c: swarm.clock.on_clock(c.t, c.wall0, c.k))
    port.watch(swarm.on_member)
    port.queryable(keys.launcher, lambda request: on_request(swarm, request), LauncherRequest)
    port.queryable(keys.fault, swarm.on_fault_query)
    port.serve_status(
        lambda common: LauncherStatus(
            **{**common, "mode": swarm.mode},
            t=swarm.clock.t,
            members=swarm.member_states(),
            faults_done=list(swarm.faults_done),
            released=list(swarm.released),
            phase=swarm.phase,
        )
    )


def on_request(swarm: Swarm, request: Request) -> Coroutine[Any, Any, None] | None:
    """``control/launcher``: carry out a ``LauncherRequest`` and say what was done; a
    request the port turned away (already counted under its reason) gets why."""
    key = swarm.keys.launcher
    if request.error is not None:
        request.reply(key, LauncherReply(False, f"bad request: {request.error}"))
        return None
    msg = request.message
    if not isinstance(msg, LauncherRequest):
        request.reply(key, LauncherReply(False, "bad request: no request"))
        return None

    async def carry_out() -> None:
        acted = await swarm.act(Fault(swarm.sim_time, msg.op, msg.who))
        request.reply(key, LauncherReply(acted.ok, acted.detail))

    return carry_out()


async def cancel(tasks: list[asyncio.Task]) -> None:
    """Cancel ``tasks`` until each is done: in Python 3.11 ``asyncio.wait_for`` (in the
    port's queries) loses a cancellation that comes as its awaitable finishes, and a task
    that lost it would keep the task group open."""
    while pending := [t for t in tasks if not t.done()]:
        for task in pending:
            task.cancel()
        await asyncio.wait(pending, timeout=CANCEL_AGAIN)


async def _relay(interrupted: asyncio.Event, swarm: Swarm) -> None:
    """An interrupt is a change every waiter of the swarm wakes up for."""
    await interrupted.wait()
    swarm.changes.notify()
    swarm.clock.poke()


async def _come_up(swarm: Swarm, interrupted: asyncio.Event, timeout: float) -> bool | None:
    """Until every member's token is seen: True; False if one failed first or ``timeout``
    passed; None if interrupted. A run over before every token was seen is up."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        change = swarm.changes.next()
        if interrupted.is_set():
            return None
        if swarm.failed_early():
            return False
        if swarm.is_up() or not swarm.running():
            return True
        left = deadline - loop.time()
        if left <= 0:
            return False
        await wait_event(change, left)


def final_recorder_status(
    out: Path, recorder: Member, live: RecorderStatus | None
) -> RecorderStatus | None:
    """The recorder's account of the run once it is gone: the status its last process left
    as it exited (``RUN/logs/recorder-0.status.json``, written even on a full disk: see
    ``hobs.node.runtime.reserve``), else ``live``, the last it gave while running. A file
    of an earlier process of it (restarted, its last one killed before it could leave one)
    is not its account. The space a killed one had set aside is given back."""
    path = final_status_file(out, "recorder", 0)
    with contextlib.suppress(OSError):
        reserve_path(path).unlink()
    try:
        found = read_final_status(path)
    except (OSError, ValueError, KeyError, TypeError, Rejected):
        return live
    if not isinstance(found, RecorderStatus):
        return live
    if recorder.remote is None and recorder.pid is not None and found.pid != recorder.pid:
        return live
    return found


def recording_incomplete(
    swarm: Swarm, status: RecorderStatus | None, cut_short: bool
) -> str | None:
    """The error line when the recorder could not write everything (None: it wrote
    everything it was given, as far as anything says), from its typed account: the rows it
    did not write and why. A recorder that ``cut_short`` the run (it gave up) is also the
    launcher's ``recorder_failed`` warning, with when the run was stopped; otherwise the
    recorder's account in the summary says it (``recorder_warnings``). One that exited
    with ``EXIT_CANNOT_WRITE`` without an account is a warning that the count is unknown."""
    member = swarm.members["recorder/0"]
    out = swarm.plan.out / "recording.db"
    t = swarm.clock.t
    stopped = f"; the run was stopped at t = {t:.6g} s"
    if status is not None and status.closed:
        missing = status.unwritten + status.lost
        if not missing and not cut_short:
            return None
        reason = status.last_write_error or "it gave up"
        why = f"cannot write {status.path}: {reason}; {missing} rows not written"
        if not cut_short:
            return why
    elif cut_short or member.exit_code == EXIT_CANNOT_WRITE:
        why = (
            f"cannot write {out}: the recorder exited with status {member.exit_code} and left "
            f"no account of what it wrote (see {member.log}): how many rows are missing is not "
            "known"
        )
    else:
        return None
    swarm.warn(
        "recorder_failed",
        f"the recorder stopped: {why}" + (stopped if cut_short else ""),
        t if cut_short else None,
    )
    return why + (stopped if cut_short else "")
