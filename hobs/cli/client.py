"""Joining a running swarm from the command line as one more peer, read-mostly.

On a swarm over TLS a command is one of two identities: ``observer`` (reads) or
``operator`` (also kills, restarts and changes the graph), found in the local run's
``creds/`` through the registry, or given with ``--identity DIR``. What the identity may
not do is refused here, by the same policy the members enforce, with one line saying so
(the members would drop it without a word, and the command would time out).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections.abc import AsyncIterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hobs.deploy import registry
from hobs.errors import HobsError
from hobs.node import session
from hobs.node.bridge import Link
from hobs.node.port import Port
from hobs.protocol import access
from hobs.protocol.keys import check_swarm
from hobs.protocol.messages import ControlWire

if TYPE_CHECKING:
    from hobs.deploy.creds import Credential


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
        "--identity",
        metavar="DIR",
        help="an identity directory (RUN/creds/operator or observer) for a swarm over TLS "
        "(default: the local run's)",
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
    credential: Credential | None = None,
) -> AsyncIterator[Port]:
    """A port in the swarm (``cli/<pid>`` unless ``role`` and ``ident`` say otherwise),
    listening on ``listen`` when it is a list, on a free port of 127.0.0.1 when it is True
    and the swarm's ``endpoints`` are on this machine's loopback, or not at all. Listening,
    it is linked to by the members it cannot reach itself: one whose port is flooded with
    connections that never start TLS accepts no new link while Zenoh holds its accept loop
    (100 ms for each such connection it drops: ``hobs.node.session``), but links to this
    session from its side, told where by Zenoh's gossip. The commands that connect to every
    member listen; it costs the members nothing more, since each links to the command
    either way. A command for one process connects to it alone and does not listen: the
    other members never link to it and it costs them nothing (a new peer makes every
    member it links to exchange state).
    ``wire``: the swarm's full wire, when the command knows the design (else only the
    control plane is decoded). ``credential``: who it is, on a swarm over TLS."""
    if isinstance(listen, list):
        ports = listen
    elif listen and all(session.on_loopback(e) for e in endpoints):
        secure = credential is not None
        ports = [session.endpoint(session.free_ports(1)[0], secure=secure)]
    else:
        ports = []
    security = None if credential is None else credential.security()
    async with Link(session.config(ports, endpoints, security=security)) as link:
        yield Port(
            link,
            wire or ControlWire(swarm),
            role,
            os.getpid() if ident is None else ident,
        )


def credential(
    identity: str | None, swarm: str, endpoints: list[str], entry: dict[str, Any] | None, want: str
) -> Credential | None:
    """Who a command is on the swarm: None on an open (``tcp/``) swarm; else the identity
    ``identity`` names, or the local run's ``want`` (``observer`` or ``operator``)."""
    try:
        secure = session.is_secure(endpoints)
    except ValueError as exc:
        raise HobsError(f"--connect: {exc}") from None
    if not secure:
        if identity:
            raise HobsError("--identity: the swarm is open (tcp/ endpoints): no identity is used")
        return None
    from hobs.deploy import creds

    run = Path(entry["run"]) if entry and entry.get("run") else None
    missing = (
        f"swarm {swarm!r} is over TLS: give an identity directory (RUN/creds/{want} of its run)"
    )
    return creds.find(identity, run, want, swarm, missing)


def refusal(who: Credential | None, operation: str, key: str) -> str | None:
    """Why the swarm's policy refuses ``who`` the ``operation`` on ``key`` (None: it may)."""
    if who is None:
        return None
    allowed, refused = access.narrow(who.swarm, who.agents, who.subject, operation, key)
    if allowed == [key] or (allowed and not refused):
        return None
    prefix = f"{access.ROOT}/{who.swarm}/"
    verb = {"subscribe": "read", "query": "query", "put": "put"}[operation]
    if not allowed and not refused:
        return (
            f"refused by the swarm's access policy: {key.removeprefix(prefix)} is not a key of "
            f"the swarm that anyone may {verb} (see 'hobs creds policy')"
        )
    what = ", ".join(k.removeprefix(prefix) for k in refused) or key.removeprefix(prefix)
    hint = ""
    if (
        who.subject == "observer"
        and not access.narrow(who.swarm, who.agents, "operator", operation, key)[1]
    ):
        hint = f" (the operator may: --identity {who.place.parent / 'operator'})"
    return f"refused by the swarm's access policy: {who.subject} may not {verb} {what}{hint}"


def permitted(who: Credential | None, operation: str, key: str) -> list[str]:
    """The key expressions to use for ``operation`` on ``key``: ``key`` itself, or the parts
    of it ``who`` may use (the rest is said once on stderr). Raises ``HobsError`` when the
    policy allows none of it."""
    if who is None:
        return [key]
    allowed, _ = access.narrow(who.swarm, who.agents, who.subject, operation, key)
    why = refusal(who, operation, key)
    if not allowed:
        raise HobsError(why or f"refused by the swarm's access policy: {key}")
    if why is not None:
        from hobs.cli.common import stderr

        detail = why.removeprefix("refused by the swarm's access policy: ")
        stderr.print(
            f"[yellow]not shown[/], by the swarm's access policy: {detail}", soft_wrap=True
        )
    return allowed


def require(who: Credential | None, operation: str, key: str) -> None:
    """Raise ``HobsError`` if the policy refuses ``who`` the ``operation`` on ``key``."""
    why = refusal(who, operation, key)
    if why is not None:
        raise HobsError(why)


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
