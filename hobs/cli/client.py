"""Joining a running swarm from the command line as one more peer, read-mostly."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from typing import Any

from hobs.deploy import registry
from hobs.errors import HobsError
from hobs.node import session
from hobs.protocol.keys import Keys, check_swarm, member
from hobs.node.bridge import Link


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
    swarm: str, endpoints: list[str], listen: bool | list[str] = True
) -> AsyncIterator[tuple[Link, Keys]]:
    """A session in the swarm, listening on a free port, on ``listen`` when it is a list, or
    not at all. Without listening it only talks to the ``endpoints`` it connects to, and the
    other members never link to it: a command for one process then costs the rest nothing
    (a new peer makes every member it links to exchange state)."""
    if isinstance(listen, list):
        ports = listen
    else:
        ports = [session.endpoint(session.free_ports(1)[0])] if listen else []
    async with Link(session.config(ports, endpoints)) as link:
        yield link, Keys(swarm)


def member_endpoint(entry: dict[str, Any] | None, name: str, endpoints: list[str]) -> list[str]:
    """The endpoint of member ``name`` from the registry, else all of ``endpoints``."""
    if entry and name in entry.get("members", {}):
        return [entry["members"][name]]
    return endpoints


async def wait_for(
    link: Link, keys: Keys, wanted: set[str], timeout: float, seen: set[str] | None = None
) -> set[str]:
    """Wait until the ``role/id`` members in ``wanted`` are seen alive; returns those seen
    (``seen``, when given, fills as they come)."""
    seen = set() if seen is None else seen
    event = asyncio.Event()

    def on_alive(key: str, alive: bool) -> None:
        who = member(keys.parse(key) or ())
        if who is not None and alive:
            seen.add(f"{who[0]}/{who[1]}")
            if wanted <= seen:
                event.set()

    link.watch_liveliness(keys.all_alive, on_alive)
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(event.wait(), timeout)
    return seen
