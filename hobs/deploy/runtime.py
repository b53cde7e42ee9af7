"""What every swarm process shares: its identity, design, Zenoh link, status and lifetime.

A process is started by ``hobs swarm up`` (which passes ``--listen``, ``--connect`` and a
cached design) or by hand (``hobs agent CONFIG --id 2``), in which case the swarm's
endpoints come from the local registry. ``serve`` runs the process's coroutine inside one
``Link`` with its liveliness token and status queryable, stops it on SIGTERM or SIGINT,
and undeclares and closes everything on the way out.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ctypes
import faulthandler
import json
import logging
import os
import pickle
import signal
import socket
import sys
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from hobs.core.design import Design
from hobs.deploy import registry
from hobs.errors import HobsError
from hobs.protocol import session
from hobs.protocol.codec import Rejected
from hobs.protocol.keys import Keys
from hobs.protocol.link import UNFINISHED_CLOSES, Link
from hobs.protocol.messages import Wire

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


@dataclass
class Process:
    """A running swarm process: who it is and what it is connected to."""

    role: str
    ident: int
    design: Design
    swarm: str
    mode: str
    speed: float
    link: Link
    wire: Wire
    keys: Keys
    stop: asyncio.Event
    started_wall: float = field(default_factory=time.time)
    rejected: Counter[str] = field(default_factory=Counter)
    status_extra: Callable[[], dict[str, Any]] | None = None
    network: dict[str, Any] = field(default_factory=dict)
    """Injected network faults (the config's ``[network]`` table, or the launcher's)."""
    on_resumed: Callable[[float], None] | None = None
    """Called with the seconds this process did not run, after a pause of at least
    ``FREEZE_NOTICE`` (SIGSTOP, or a starved machine): the others may have counted it dead."""
    pauses: list[float] = field(default_factory=list)
    failure: str | None = None
    """Why this process gave up (``fail``): it then stops and exits with status 1."""
    exit_status: int = 0
    supervised: bool = False
    """Started by a launcher (``--parent``), which starts it again when it exits with
    ``EXIT_REJOIN``."""
    run_dir: Path | None = None
    """The launcher's run directory (where its cached design is), if any."""
    resume: Path | None = None
    """``--resume``: the state a cut-off predecessor left (see ``resume_file``)."""

    @property
    def name(self) -> str:
        return f"{self.role}/{self.ident}"

    def fail(self, why: str) -> None:
        """Stop this process as failed: what it would send next cannot be trusted, and the
        others stop waiting for a member that has gone."""
        if self.failure is None:
            self.failure = why
            self.exit_status = 1
            log.error("%s: stopping", why)
        self.link.loop.call_soon_threadsafe(self.stop.set)  # may be on Zenoh's thread

    def leave(self, status: int, why: str) -> None:
        """Stop and exit with ``status`` (``EXIT_REJOIN``: start me again)."""
        self.exit_status = status
        log.warning("%s", why)
        self.link.loop.call_soon_threadsafe(self.stop.set)

    def reject(self, key: str, error: Rejected) -> None:
        """Count a rejected message by reason; log each reason the first time only."""
        self.rejected[error.reason] += 1
        if self.rejected[error.reason] == 1:
            log.warning(
                "rejected a message on %s: %s (further %s rejects are counted, not logged)",
                key,
                error,
                error.reason,
            )

    def status(self) -> dict[str, Any]:
        now = time.time()
        out = {
            "role": self.role,
            "id": self.ident,
            "swarm": self.swarm,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": self.started_wall,
            "uptime_s": now - self.started_wall,
            "mode": self.mode,
            "rejected": dict(self.rejected),
            "queryables": list(self.link.queryables),
            "pauses": len(self.pauses),
            "paused_s": sum(self.pauses),
            "inbox": {
                "wakeups": self.link.inbox.wakeups,
                "delivered": self.link.inbox.delivered,
                "dropped": self.link.inbox.dropped,
            },
        }
        if self.status_extra is not None:
            out.update(self.status_extra())
        return out


def add_process_arguments(p: argparse.ArgumentParser) -> None:
    """The options every swarm process takes."""
    p.add_argument("config", metavar="CONFIG", help="the TOML config file")
    p.add_argument("--swarm", help="swarm name (default: the config's name)")
    p.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        help="lockstep: as fast as data flows; realtime: simulated time = wall time x speed "
        "(default: the running swarm's, else realtime)",
    )
    p.add_argument(
        "--speed",
        type=float,
        help="realtime: simulated seconds per wall second (default: the running swarm's, else 1)",
    )
    p.add_argument(
        "--listen", metavar="ENDPOINT", help="where to listen (default: a free port on 127.0.0.1)"
    )
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="a swarm member to connect to (repeatable; default: from the local registry)",
    )
    p.add_argument("--design", metavar="FILE", help=argparse.SUPPRESS)
    p.add_argument("--network", metavar="JSON", help=argparse.SUPPRESS)
    p.add_argument("--parent", type=int, metavar="PID", help=argparse.SUPPRESS)
    p.add_argument("--log-level", default="INFO", help=argparse.SUPPRESS)


def load(args: argparse.Namespace) -> Design:
    """The design: from the launcher's cache when given (fast start), else built from the config."""
    if args.design:
        return cached_design(args.design)
    from hobs import config as config_module
    from hobs.core.design import build

    return build(config_module.load(args.config))


def network_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The injected network faults: from the launcher, else the config's ``[network]`` table."""
    if args.network:
        return json.loads(args.network)
    from hobs import config as config_module

    return config_module.load(args.config).network.model_dump(by_alias=True)


def endpoints(args: argparse.Namespace, swarm: str) -> tuple[list[str], list[str]]:
    listen = [args.listen] if args.listen else [session.endpoint(session.free_ports(1)[0])]
    connect = list(args.connect)
    if not connect:
        entry = registry.lookup(swarm)
        if entry is None:
            raise HobsError(
                f"no swarm named {swarm!r} is running here; start one with "
                f"'hobs swarm up CONFIG' or give --connect ENDPOINT"
            )
        connect = entry["endpoints"]
    return listen, connect


def like_the_running_swarm(args: argparse.Namespace, swarm: str, design: Design) -> Design:
    """A process started by hand into a swarm of this machine takes the swarm's mode and
    speed (unless given) and its run's duration (which the launcher may have overridden),
    so that ``hobs agent CONFIG --id I`` is all it takes to bring an agent back."""
    entry = None if args.design or args.connect else registry.lookup(swarm)
    entry = entry or {}
    args.mode = args.mode or entry.get("mode") or "realtime"
    args.speed = args.speed if args.speed is not None else float(entry.get("speed") or 1.0)
    if entry.get("design"):
        try:
            running = cached_design(entry["design"])
        except (OSError, HobsError):
            return design
        if running.duration != design.duration:
            log.info(
                "the running swarm's run lasts %g s, not the config's %g s: using %g s",
                running.duration,
                design.duration,
                running.duration,
            )
            design = design.replace(duration=running.duration)
    return design


def die_with_parent(parent: int | None) -> None:
    """Ask Linux to SIGTERM this process when the launcher dies, so none is orphaned."""
    if parent is None:
        return
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def serve(
    role: str,
    ident: int,
    args: argparse.Namespace,
    body: Callable[[Process], Awaitable[None]],
) -> int:
    """Run ``body(process)`` as swarm process ``role/ident`` until it returns or is stopped."""
    setup_logging(args.log_level, f"{role}/{ident}")
    faulthandler.register(
        signal.SIGUSR1, all_threads=True
    )  # kill -USR1 PID dumps every stack to the log
    die_with_parent(args.parent)
    design = load(args)
    from hobs.cli.common import check_positive, swarm_name

    swarm = swarm_name(args.swarm, design.name)
    listen, connect = endpoints(args, swarm)
    design = like_the_running_swarm(args, swarm, design)
    network = network_settings(args) if role == "agent" else {}
    check_positive("--speed", args.speed)

    procs: list[Process] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in STOP_SIGNALS:
            loop.add_signal_handler(sig, stop.set)
        wire = Wire(swarm, design.n, [a.s_i for a in design.agents], design.q, design.events)
        async with Link(session.config(listen, connect)) as link:
            proc = Process(
                role,
                ident,
                design,
                swarm,
                args.mode,
                args.speed,
                link,
                wire,
                Keys(swarm),
                stop,
                network=network,
            )
            proc.supervised = args.parent is not None
            proc.run_dir = Path(args.design).parent if args.design else None
            proc.resume = Path(args.resume) if getattr(args, "resume", None) else None
            procs.append(proc)
            status_key = proc.keys.status(role, ident)
            link.queryable(
                status_key,
                lambda q: q.reply(status_key, msgpack.packb(proc.status(), use_bin_type=True)),
            )
            log.info("listening on %s, connecting to %s", ", ".join(listen), ", ".join(connect))
            heartbeat(proc, loop)
            task = asyncio.create_task(body(proc))
            stopper = asyncio.create_task(stop.wait())
            await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            stopper.cancel()
            if task.done() and not task.cancelled() and task.exception() is not None:
                raise task.exception()
            log.info("stopping")

    asyncio.run(main())
    code = procs[0].exit_status if procs else 0
    if any(t.is_alive() for t in UNFINISHED_CLOSES):
        # Zenoh's close still waits on a frozen peer in a thread; everything of ours is done
        logging.shutdown()
        os._exit(code)
    return code


def heartbeat(proc: Process, loop: asyncio.AbstractEventLoop) -> None:
    """Tick every ``HEARTBEAT`` s; a late tick means this process did not run meanwhile."""
    last = time.monotonic()

    def tick() -> None:
        nonlocal last
        now = time.monotonic()
        paused = now - last - HEARTBEAT
        last = now
        if paused >= FREEZE_NOTICE:
            proc.pauses.append(paused)
            log.warning(
                "this process did not run for %.2f s (stopped, or the machine is starved); "
                "the others count a member dead after %.1f s",
                paused,
                session.LEASE_MS / 1000,
            )
            if proc.on_resumed is not None:
                proc.on_resumed(paused)
        if not proc.link.closed:
            loop.call_later(HEARTBEAT, tick)

    loop.call_later(HEARTBEAT, tick)


def resume_file(agent: int) -> str:
    """The file in the run directory where agent ``agent``, cut off in realtime, leaves its
    estimate and local observer for the process the launcher starts in its place."""
    return f"resume-agent-{agent}.npz"


def cache_design(design: Design, path: Path) -> Path:
    with open(path, "wb") as f:
        pickle.dump(design, f)
    return path


def cached_design(path: str | Path) -> Design:
    """A design ``cache_design`` wrote. Raises ``OSError`` or ``HobsError``."""
    try:
        with open(path, "rb") as f:
            return pickle.load(f)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
        raise HobsError(f"{path}: not a readable design ({type(exc).__name__})") from None
