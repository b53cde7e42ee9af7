"""Running one process's ``run(port, ...)``: one task group, a heartbeat, signals, exit.

``supervise`` runs the process's coroutine and the heartbeat in one ``asyncio.TaskGroup``
until the coroutine returns, fails, or ``port.stop`` is called (by a signal, or by the
process itself); ``serve`` does that inside a Zenoh ``Link`` and returns the exit status,
leaving the process's last status in a file when asked (its counters outlive it).

The heartbeat ticks every ``HEARTBEAT`` seconds; a late tick means the process did not run
meanwhile (SIGSTOP, or a starved machine), and a pause of ``FREEZE_NOTICE`` or more goes to
``port.paused``: the others may have counted this process dead.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

from hobs.errors import HobsError
from hobs.files import keep_earlier, write_atomic
from hobs.node import session
from hobs.node.bridge import UNFINISHED_CLOSES, Link
from hobs.node.netfaults import NetFaults
from hobs.node.port import DRAIN_TIMEOUT, Port
from hobs.protocol import schema
from hobs.protocol.control import STATUS_OF_ROLE, ProcessStatus
from hobs.protocol.messages import ControlWire

log = logging.getLogger("hobs")

HEARTBEAT = 0.1
"""Seconds between the ticks by which a process notices that it did not run for a while."""
FREEZE_NOTICE = 0.5
"""A pause of this many seconds is reported: half the lease, after which the others may
already have counted this process dead."""
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
EXIT_REJOIN = 75
"""Exit status of a member that was cut off from the swarm: its launcher starts it again,
connected to every member (EX_TEMPFAIL: try again)."""
EXIT_CANNOT_WRITE = 74
"""Exit status of a member that cannot write what it must keep (the recorder's recording;
EX_IOERR): the launcher ends the run with the reason."""

STATUS_RESERVE = 8192
"""Bytes set aside from the start for the final status of a process that must leave one on
a full disk (the recorder, whose status counts the rows it could not write): some four
times the recorder's status, two pages of tmpfs."""

Body = Callable[[Port], Coroutine[Any, Any, Any]]


async def heartbeat(port: Port) -> None:
    last = port.last_beat = time.monotonic()
    while True:
        await asyncio.sleep(HEARTBEAT)
        now = time.monotonic()
        paused, last = now - last - HEARTBEAT, now
        port.last_beat = now
        if paused >= FREEZE_NOTICE:
            log.warning(
                "this process did not run for %.2f s (stopped, or the machine is starved); "
                "the others count a member dead after %.1f s",
                paused,
                session.LEASE_MS / 1000,
            )
            with port.lock:
                port.paused(paused)


async def supervise(port: Port, body: Coroutine[Any, Any, Any], beat: bool = True) -> int:
    """Run ``body`` (the process) and the heartbeat until ``body`` ends or the port stops;
    returns the exit status. An exception of ``body`` propagates (not as a group)."""
    try:
        async with asyncio.TaskGroup() as tg:
            work = tg.create_task(body)
            work.add_done_callback(lambda _: port.stopped.set())
            ticking = tg.create_task(heartbeat(port)) if beat else None
            await port.stopped.wait()
            work.cancel()
            if ticking is not None:
                ticking.cancel()
    except BaseExceptionGroup as group:
        raise group.exceptions[0] from None
    return port.exit_status


TWIN_WAIT = session.LEASE_MS / 1000 + 0.5
"""Seconds a starting member waits for a live token of its own name to go (a member frozen
past the lease goes then, a killed one at once) before it refuses to run beside it."""


class Twin(HobsError):
    """A member of this role and id is already running in the swarm."""


async def refuse_twin(port: Port) -> None:
    """Raise ``Twin`` (one line: who runs under this name, pid and host) if a member of
    ``port``'s role and id is alive in the swarm: two agents 2 would send two ``z`` for
    every iteration, which the neighbours reject as duplicates, and the estimates go wrong
    without a word (a second agent 2 ran 25 s beside the first: error 2.8e-5 to 0.50)."""
    who = await port.twin(TWIN_WAIT)
    if who is None:
        return
    agent = port.role == "agent"
    second = f"agent {port.ident}" if agent else port.role
    kill = port.ident if agent else port.role
    other = ", or give another --id" if agent else ""
    raise Twin(
        f"{port.name} is already running in swarm {port.keys.swarm!r} ({who}): a second "
        f"{second} would disturb it; end that one first (hobs swarm kill {kill}){other}"
    )


def reserve_path(path: Path) -> Path:
    """The hidden file beside a final status file that holds its space (``reserve``)."""
    return path.with_name(f".{path.name}.reserve")


def reserve(path: Path, size: int = STATUS_RESERVE) -> Path | None:
    """Set ``size`` bytes aside now for the final status at ``path``: a hidden file beside
    it, written (and synced, so that its blocks are the file's) for ``write_final_status``
    to overwrite in place and rename over ``path`` if by then the disk is full. Neither
    needs a free block on a file system that overwrites in place (tmpfs, ext4, xfs; not
    btrfs or zfs). None, with a warning, if the space is not there to begin with."""
    spare = reserve_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(spare, "wb") as f:
            f.write(b" " * size)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        log.warning("could not set space aside for the final status at %s: %s", path, exc)
        with contextlib.suppress(OSError):
            spare.unlink()
        return None
    return spare


def _into_reserve(spare: Path, path: Path, payload: bytes) -> bool:
    """``payload`` written over the start of ``spare``, cut to its length and renamed over
    ``path``: whether that worked."""
    try:
        fd = os.open(spare, os.O_WRONLY)
        try:
            done = 0
            while done < len(payload):
                done += os.pwrite(fd, payload[done:], done)
            os.ftruncate(fd, len(payload))
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(spare, path)
    except OSError:
        return False
    return True


def write_final_status(port: Port, path: Path, spare: Path | None = None) -> None:
    """The process's status as it leaves, for whoever reads the run afterwards; written
    into the space ``spare`` holds (``reserve``) when the disk has none left, and ``spare``
    removed either way. A status a predecessor left there (a member started again) is kept
    beside it (``keep_earlier``): what an agent missed before it was cut off still counts."""
    status = port.status()
    try:
        if status is None:
            return
        payload = (json.dumps(schema.pack(status), indent=1) + "\n").encode()
        try:
            keep_earlier(path)
            write_atomic(path, payload)
        except OSError as exc:
            if spare is None or not _into_reserve(spare, path, payload):
                log.warning("could not write the final status to %s: %s", path, exc)
    finally:
        if spare is not None:
            with contextlib.suppress(OSError):
                spare.unlink()


def read_final_status(path: Path) -> ProcessStatus:
    """A status ``write_final_status`` wrote, in its role's schema. Raises ``Rejected``
    (or ``OSError``, ``ValueError``)."""
    body = json.loads(path.read_text())
    return schema.unpack(STATUS_OF_ROLE[body["role"]], body)


def serve(
    role: str,
    ident: int,
    wire: ControlWire,
    listen: list[str],
    connect: list[str],
    body: Body,
    *,
    mode: str = "",
    faults: NetFaults | None = None,
    final_status: Path | None = None,
    security: session.Security | None = None,
    zenoh_mode: str = "peer",
    reserve_status: bool = False,
) -> int:
    """Process ``role/ident``: ``body(port)`` on a Zenoh session (``zenoh_mode``: a peer, a
    router, or a client of the router in ``connect``) listening on ``listen`` and connecting
    to ``connect`` (with ``security``: over mutual TLS, under its access policy), stopped by
    SIGTERM, SIGINT or SIGHUP. Its last status goes to ``final_status`` (JSON) on the way
    out, whatever ended it; with ``reserve_status``, even on a disk that fills meanwhile
    (``reserve``)."""
    spare = reserve(final_status) if final_status is not None and reserve_status else None

    async def main() -> int:
        conf = session.config(listen, connect, security=security, mode=zenoh_mode)
        async with Link(conf) as link:
            port = Port(link, wire, role, ident, mode=mode, faults=faults)
            loop = asyncio.get_running_loop()
            for sig in STOP_SIGNALS:
                loop.add_signal_handler(sig, port.stop)
            if zenoh_mode == "client":
                log.info("a client of %s", ", ".join(connect))
            else:
                log.info("listening on %s, connecting to %s", ", ".join(listen), ", ".join(connect))
            await refuse_twin(port)
            try:
                code = await supervise(port, body(port))
            finally:
                if final_status is not None:
                    write_final_status(port, final_status, spare)
            if role != "recorder" and not await port.drain():
                log.warning(
                    "the recorder did not confirm within %g s what this process sent last: "
                    "the recording may miss it",
                    DRAIN_TIMEOUT,
                )
            log.info("stopping")
            return code

    code = asyncio.run(main())
    if any(t.is_alive() for t in UNFINISHED_CLOSES):
        # Zenoh's close still waits on a frozen peer in a thread; everything of ours is done
        logging.shutdown()
        os._exit(code)
    return code
