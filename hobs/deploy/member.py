"""One member process from its command line: design, endpoints, mode, then ``run(port)``.

A member is started by ``hobs swarm up`` (which passes ``--listen``, ``--connect`` and its
run directory, where the design is: ``hobs.deploy.designs``) or by hand (``hobs agent
CONFIG --id 2``), in which case the swarm's endpoints, mode, speed and duration come from
the local registry. ``start`` then runs the process under ``hobs.node.runtime.serve``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import faulthandler
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

from hobs.core.design import Design
from hobs.deploy import designs, registry
from hobs.errors import ConfigError, HobsError
from hobs.node import runtime, session
from hobs.node.netfaults import NetFaults
from hobs.node.port import Port
from hobs.protocol.messages import Wire

log = logging.getLogger("hobs")
FORK_SERVER: int | None = None
"""The pid of the fork server (``hobs.deploy.forkserver``) this process was forked from."""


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
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="where to listen (repeatable; default: a free port on 127.0.0.1)",
    )
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="a swarm member to connect to (repeatable; default: from the local registry)",
    )
    p.add_argument(
        "--client",
        action="store_true",
        help="join as a Zenoh client of the swarm's router (no listening port; default on a "
        "swarm laid out as a hub, see 'hobs swarm up --links')",
    )
    p.add_argument(
        "--identity",
        metavar="DIR",
        help="this process's identity directory, on a swarm over TLS (default: the running "
        "swarm's RUN/creds/<role>.<id>)",
    )
    p.add_argument("--run", metavar="RUN", help=argparse.SUPPRESS)
    p.add_argument("--duration", type=float, metavar="S", help=argparse.SUPPRESS)
    p.add_argument("--network", metavar="JSON", help=argparse.SUPPRESS)
    p.add_argument("--parent", type=int, metavar="PID", help=argparse.SUPPRESS)
    p.add_argument("--until-stdin-closes", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--log-level", default="INFO", help=argparse.SUPPRESS)


def load(args: argparse.Namespace) -> Design:
    """The design: the launcher's run directory's when given (fast start: nothing is
    computed again), else built from the config."""
    if args.run:
        return designs.read(Path(args.run), args.duration)
    from hobs import config as config_module
    from hobs.core.design import build

    design = build(config_module.load(args.config))
    return design if args.duration is None else design.replace(duration=args.duration)


def network_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The injected network faults: from the launcher, else the config's ``[network]`` table."""
    if args.network:
        return json.loads(args.network)
    from hobs import config as config_module

    return config_module.load(args.config).network.model_dump(by_alias=True)


def endpoints(args: argparse.Namespace, swarm: str) -> tuple[list[str], list[str], Path | None]:
    """``(listen, connect, run directory)``: the run directory is the launcher's, or the
    running swarm's when the process is started by hand (None when it is not known)."""
    connect = list(args.connect)
    run = Path(args.run) if args.run else None
    if not connect:
        entry = registry.lookup(swarm)
        if entry is None:
            raise HobsError(
                f"no swarm named {swarm!r} is running here; start one with "
                f"'hobs swarm up CONFIG' or give --connect ENDPOINT"
            )
        connect = entry["endpoints"]
        run = run or Path(entry["run"])
        if entry.get("links") == "hub" and not args.listen:
            args.client = True
            connect = [entry["members"]["router/0"]]
    try:
        secure = session.is_secure(connect)
    except ValueError as exc:
        raise HobsError(f"--connect: {exc}") from None
    if args.client:
        if args.listen:
            raise HobsError("--listen: a client (--client) listens nowhere; give one or the other")
        return [], connect, run
    listen = list(args.listen) or [session.endpoint(session.free_ports(1)[0], secure=secure)]
    try:
        mixed = session.is_secure(listen) != secure
    except ValueError as exc:
        raise HobsError(f"--listen: {exc}") from None
    if mixed:
        raise HobsError(f"--listen: {listen[0]} and the swarm's {connect[0]} use different schemes")
    return listen, connect, run


def security(
    args: argparse.Namespace,
    role: str,
    ident: int,
    swarm: str,
    m: int,
    secure: bool,
    run: Path | None,
) -> session.Security | None:
    """The identity and access policy of member ``role/ident`` on a swarm over TLS."""
    if not secure:
        if args.identity:
            raise HobsError("--identity: the swarm's endpoints are tcp/ (open); use tls/ ones")
        return None
    from hobs.deploy import creds
    from hobs.protocol import access

    wanted = access.subject_of(role, ident)
    missing = "the swarm is over TLS: give this process's identity directory"
    credential = creds.find(args.identity, run, wanted, swarm, missing)
    flag = "--identity" if args.identity else "the run's credentials"
    place = credential.place
    if credential.subject != wanted:
        raise HobsError(f"{flag}: {place} is {credential.subject}'s identity, not {wanted}'s")
    if credential.agents != m:
        raise HobsError(f"{flag}: {place} is for a swarm of {credential.agents} agents, not {m}")
    return credential.security()


def like_the_running_swarm(args: argparse.Namespace, swarm: str, design: Design) -> Design:
    """A process started by hand into a swarm of this machine takes the swarm's mode and
    speed (unless given) and its run's duration (which the launcher may have overridden),
    so that ``hobs agent CONFIG --id I`` is all it takes to bring an agent back."""
    entry = None if args.run or args.connect else registry.lookup(swarm)
    entry = entry or {}
    args.mode = args.mode or entry.get("mode") or "realtime"
    args.speed = args.speed if args.speed is not None else float(entry.get("speed") or 1.0)
    duration = entry.get("duration")
    if isinstance(duration, (int, float)) and duration != design.duration:
        log.info(
            "the running swarm's run lasts %g s, not the config's %g s: using %g s",
            duration,
            design.duration,
            duration,
        )
        design = design.replace(duration=float(duration))
    return design


def die_with_parent(parent: int | None) -> None:
    """Ask Linux to SIGTERM this process when the launcher (or the fork server it was
    forked from, which dies with the launcher) dies, so none is orphaned."""
    if parent is None:
        return
    with contextlib.suppress(Exception):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    if os.getppid() not in (parent, FORK_SERVER):
        os.kill(os.getpid(), signal.SIGTERM)


def die_with_stdin() -> None:
    """SIGTERM this process when its stdin closes: started over ssh, it is how the end of
    the launcher (or of its connection) reaches it."""

    def watch() -> None:
        with contextlib.suppress(OSError):
            while os.read(0, 4096):  # the raw descriptor: no lock held at interpreter exit
                pass
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="stdin-watch", daemon=True).start()


def setup_logging(level: str, name: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def start(
    role: str,
    ident: int,
    args: argparse.Namespace,
    body: Callable[[Port, Design], Coroutine[Any, Any, Any]],
) -> int:
    """Run ``body(port, design)`` as member ``role/ident`` until it returns or is stopped."""
    setup_logging(args.log_level, f"{role}/{ident}")
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1 PID: every stack
    die_with_parent(args.parent)
    if args.until_stdin_closes:
        die_with_stdin()
    design = load(args)
    if role == "agent" and not 1 <= ident <= design.m:
        raise ConfigError("--id", f"{ident} is not an agent (agents are 1..{design.m})")
    from hobs.cli.common import check_positive, swarm_name

    swarm = swarm_name(args.swarm, design.name)
    listen, connect, run = endpoints(args, swarm)
    args.run_dir = run  # the launcher's, or the running swarm's for a process started by hand
    secured = security(args, role, ident, swarm, design.m, session.is_secure(connect), run)
    design = like_the_running_swarm(args, swarm, design)
    check_positive("--speed", args.speed)
    faults = NetFaults(network_settings(args), ident) if role == "agent" else None
    return runtime.serve(
        role,
        ident,
        Wire.of(swarm, design),
        listen,
        connect,
        lambda port: body(port, design),
        mode=args.mode,
        faults=faults,
        final_status=final_status_file(Path(args.run), role, ident) if args.run else None,
        security=secured,
        zenoh_mode="router" if role == "router" else "client" if args.client else "peer",
        reserve_status=role == "recorder",  # its account of a full disk must survive one
    )


def final_status_file(run: Path, role: str, ident: int) -> Path:
    """Where a member of the run in ``run`` leaves its last status (``runtime.serve``)."""
    return run / "logs" / f"{role}-{ident}.status.json"
