"""Joining a running swarm from the command line as one more peer, read-mostly."""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import AsyncIterator
from typing import Any

from hobs.deploy import registry
from hobs.errors import HobsError
from hobs.node import session
from hobs.node.bridge import Link
from hobs.node.port import Port
from hobs.protocol.keys import check_swarm
from hobs.protocol.messages import ControlWire


def add_client_arguments(p: Any) -> None:
    p.add_argument(
        "--swarm", metavar="NAME", help="the swarm (may be left out when one is running)"
    )
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="an endpoint of the swarm, for a swarm started elsewhere (repeatable)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=3.0,
        metavar="S",
        help="give up after this many seconds (default 3)",
    )


def resolve(swarm: str | None, connect: list[str]) -> tuple[str, list[str], dict[str, Any] | None]:
    """``(swarm, endpoints, registry entry)`` of the swarm to join."""
    if swarm is not None:
        try:
            check_swarm(swarm)
        except ValueError as exc:
            raise HobsError(f"--swarm: {exc}") from None
    if connect:
        if swarm is None:
            raise HobsError("--swarm: give the swarm's name with --connect")
        return swarm, connect, None
    running = registry.running()
    if swarm is None:
        if not running:
            raise HobsError("no swarm is running here (start one with 'hobs swarm up CONFIG')")
        if len(running) > 1:
            names = ", ".join(e["swarm"] for e in running)
            raise HobsError(f"several swarms are running ({names}): choose one with --swarm NAME")
        entry = running[0]
        return entry["swarm"], entry["endpoints"], entry
    entry = registry.lookup(swarm)
    if entry is None:
        names = ", ".join(e["swarm"] for e in running) or "none"
        raise HobsError(f"no swarm named {swarm!r} is running here (running: {names})")
    return swarm, entry["endpoints"], entry


@contextlib.asynccontextmanager
async def joined(
    swarm: str,
    endpoints: list[str],
    listen: bool | list[str] = True,
    *,
    wire: ControlWire | None = None,
    role: str = "cli",
    ident: int | None = None,
) -> AsyncIterator[Port]:
    """A port in the swarm (``cli/<pid>`` unless ``role`` and ``ident`` say otherwise),
    listening on a free port, on ``listen`` when it is a list, or not at all. Without
    listening it only talks to the ``endpoints`` it connects to, and the other members never
    link to it: a command for one process then costs the rest nothing (a new peer makes
    every member it links to exchange state). ``wire``: the swarm's full wire, when the
    command knows the design (else only the control plane is decoded)."""
    if isinstance(listen, list):
        ports = listen
    else:
        ports = [session.endpoint(session.free_ports(1)[0])] if listen else []
    async with Link(session.config(ports, endpoints)) as link:
        yield Port(
            link,
            wire or ControlWire(swarm),
            role,
            os.getpid() if ident is None else ident,
        )


def member_endpoint(entry: dict[str, Any] | None, name: str, endpoints: list[str]) -> list[str]:
    """The endpoint of member ``name`` from the registry, else all of ``endpoints``."""
    if entry and name in entry.get("members", {}):
        return [entry["members"][name]]
    return endpoints


async def wait_for(
    port: Port, wanted: set[str], timeout: float, seen: set[str] | None = None
) -> set[str]:
    """Wait until the ``role/id`` members in ``wanted`` are seen alive; returns those seen
    (``seen``, when given, fills as they come)."""
    seen = set() if seen is None else seen
    event = asyncio.Event()

    def on_member(role: str, ident: int, alive: bool) -> None:
        if alive:
            seen.add(f"{role}/{ident}")
            if wanted <= seen:
                event.set()

    port.watch(on_member)
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(event.wait(), timeout)
    return seen
