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
from hobs.deploy.monitor import Monitor, refresh
from hobs.deploy.swarm import Swarm, wait_event
from hobs.node.port import Port, Request
from hobs.protocol.control import LauncherReply, LauncherRequest, LauncherStatus, RecorderStatus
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

EXIT_CODES = {
    "interrupted": 130,
    "startup_failed": 1,
    "cannot_write": 1,
    "stalled": 1,
    "not_started": 1,
}
"""The launcher's exit status by why the run ended (0 otherwise)."""


@dataclass(frozen=True)
class Outcome:
    """How a run went, for the summary and the exit status."""

    code: int
    """0, 1 (it did not come up or start, stalled, or the recorder could not write), 130
    (interrupted)."""
    ended: str | None
    """Why it ended before its end: None (it did not), ``interrupted``, ``startup_failed``,
    ``cannot_write``, ``stalled``, ``not_started`` or ``deadline``."""
    startup_s: float | None
    """Wall seconds until every member was up (None: it never was)."""
    run_wall_s: float | None
    """Wall seconds from then until the run was over."""
    recorder: RecorderStatus | None
    """The recorder's last status (None: it did not answer)."""
    warnings: list[dict[str, Any]] = field(default_factory=list)
    faults_done: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    """Members never seen, when the swarm did not come up."""
    error: str | None = None
    """The one line to print as an error (the recorder's reason it could not write)."""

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
            swarm.plan.write_manifest()
        except OSError as exc:
            out = swarm.plan.out / "processes.json"
            swarm.warn("not_written", f"could not write {out}: {exc.strerror}")
    error = _cannot_write(swarm) if ended == "cannot_write" else None
    return Outcome(
        code=EXIT_CODES.get(ended or "", 0),
        ended=ended,
        startup_s=None if up_at is None else up_at - started,
        run_wall_s=None if up_at is None else over_at - up_at,
        recorder=recorder,
        warnings=list(swarm.warnings),
        faults_done=list(swarm.faults_done),
        missing=sorted(set(swarm.members) - swarm.seen) if ended == "startup_failed" else [],
        error=error,
    )


def serve(port: Port, swarm: Swarm) -> None:
    """The launcher's queryables, its clock and its view of the members' tokens."""
    keys = port.keys
    port.subscribe(keys.clock, Clock, lambda c: swarm.clock.on_clock(c.t, c.wall0, c.k))
    port.watch(swarm.on_member)
    port.queryable(keys.launcher, lambda request: on_request(swarm, request), LauncherRequest)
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


def _cannot_write(swarm: Swarm) -> str:
    """The recorder's reason (its log's last word on it) as a warning and an error line."""
    recorder = swarm.members["recorder/0"]
    why = last_line_with(recorder.log, "cannot write") or (
        f"cannot write {swarm.plan.out / 'recording.db'} (the recorder exited with status "
        f"{recorder.exit_code})"
    )
    t = swarm.clock.t
    swarm.warn(
        "recorder_failed", f"the recorder stopped: {why}; the run was stopped at t = {t:.6g} s", t
    )
    return f"{why}; the run was stopped at t = {t:.6g} s"


def last_line_with(path: Path, text: str) -> str | None:
    """The end of the last line of the log at ``path`` that contains ``text``, from it on."""
    with contextlib.suppress(OSError):
        for line in reversed(path.read_text(errors="replace").splitlines()):
            if text in line:
                return line[line.index(text) :]
    return None
