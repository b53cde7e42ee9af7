"""Zenoh session configuration for a swarm on one machine (measured choices, see the README).

Every process is a peer listening on its own ``tcp/127.0.0.1:<port>`` and connecting to the
endpoints it is given; multicast scouting is off, so only processes told about each other
meet, and two swarms on different ports never mix. Gossip stays on, so a peer that reaches
one member learns the others and connects to them directly (peer to peer, no broker).
``open`` returns at once instead of waiting half a second for endpoints still starting, and
failed connections are retried every 50 ms at first. The lease is 1 s (keep-alive every
250 ms), on every process, so a frozen peer is declared dead in about a second.

A secure session (an ``Identity``) uses ``tls/`` endpoints with mutual authentication: a
peer without a certificate of the swarm's CA gets no session at all. Its ``access_control``
policy (``hobs.protocol.access``) then decides, per peer, what may come in and go out.

Incoming links that never finish their handshake are given ``ACCEPT_TIMEOUT_MS``, and up
to ``ACCEPT_PENDING`` of them may wait at once. Over TLS one more limit is Zenoh's own and
cannot be configured: its TLS listener stops accepting for 100 ms after every handshake
that fails (zenoh issue #2685), so 150 connections that never start TLS, once they time
out (``tls_handshake_timeout_ms``, 10 s) or close, hold every new link to that member off
for 15 s, whatever the timeout (2 s only starts it sooner). Links already open are not
affected, nor the ones the member opens itself: that is why a command listens too
(``hobs.cli.client.joined``), and the flooded member links to it. ``open_timeout`` (10 s)
is left as it is: a connecting session that gives up sooner only adds one more failed
handshake to the member it waited for.

A link that dies with data still unsent (a host whose cable is pulled) is closed by Zenoh
with ``SO_LINGER`` at 10 s, fixed in Zenoh (zenoh issue #2350): the ``close`` blocks the
receiving worker thread that closes it for those 10 s. Zenoh receives on two such threads,
so a member with two links to a cut host heard nobody for 10 s. Every hobs process is given
``RX_WORKERS`` of them (``ZENOH_RUNTIME``, unless the environment sets it).
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

LEASE_MS = 1000
ACCEPT_TIMEOUT_MS = 3000
"""``transport/unicast/accept_timeout``: how long an incoming link may take over Zenoh's
handshake (after TLS, over TLS) before it is dropped; Zenoh's default is 10 s. Measured
(``python bench/bench_dos.py --part accept``; and a bare listener, plain TCP, 1000 idle
connections with 1000 places): new sessions are kept out for about this long once every
place is taken, 10-13 s at 10 s and 3-6 s at 3 s. The handshake itself takes a few round
trips (milliseconds)."""
ACCEPT_PENDING = 1000
"""``transport/unicast/accept_pending``: incoming links in that handshake at once, past
which new ones are refused; Zenoh's default, 100, was taken by 150 idle connections on an
open (``--insecure``) swarm, keeping every new session out for 10 s. A place costs about
11 kB (1000 idle links: 42 MB against 31 MB)."""
RX_WORKERS = 4
"""Zenoh's receiving threads in every hobs process (Zenoh's default, 2): while a link to a
host cut off is being closed, one is blocked for 10 s (see the module); with 4, a member
keeps hearing the others while up to 3 of its links close at once (a host with more of
the members it links to, cut off, can still leave it deaf for those 10 s). Measured
(``tests/test_hosts.py``, two hosts cut at once): with 2, the member heard nothing for
9.9-10.2 s from the lease's end; with 3 or 8, it missed nothing. 8 cost more CPU for m = 10
in lockstep (``bench/bench_speed.py``; see BENCHMARKS.md), 4 nothing measurable."""
RUNTIME = f"(rx: (worker_threads: {RX_WORKERS}))"


@dataclass(frozen=True)
class Identity:
    """Who a process is to the others: its certificate and private key, and the CA whose
    certificates it accepts."""

    cert: Path
    key: Path
    ca: Path


@dataclass(frozen=True)
class Security:
    """An identity and the access policy the process enforces (Zenoh's ``access_control``)."""

    identity: Identity
    policy: dict[str, Any]


def endpoint(port: int, host: str = "127.0.0.1", secure: bool = False) -> str:
    return f"{'tls' if secure else 'tcp'}/{host}:{port}"


def on_loopback(endpoint_: str) -> bool:
    """Whether ``endpoint_`` (``tcp/HOST:PORT``, ``tls/HOST:PORT``) is on 127.0.0.1."""
    host = endpoint_.split("/", 1)[-1].rsplit(":", 1)[0]
    return host in ("127.0.0.1", "localhost")


def is_secure(endpoints: Sequence[str]) -> bool:
    """Whether ``endpoints`` are TLS ones (all of them are, or none: mixing is refused)."""
    schemes = {e.split("/", 1)[0] for e in endpoints}
    if len(schemes) > 1:
        raise ValueError(f"endpoints mix {' and '.join(sorted(schemes))}: {', '.join(endpoints)}")
    return schemes == {"tls"}


def config(
    listen: Sequence[str],
    connect: Sequence[str],
    lease_ms: int = LEASE_MS,
    security: Security | None = None,
    mode: str = "peer",
) -> zenoh.Config:
    """A config (a ``peer``, or a ``router``) listening on ``listen`` and connecting to
    ``connect``; with ``security``, over mutual TLS and under its access policy. Zenoh's
    threads are set (``RUNTIME``) before the first session opens, unless the environment
    already says how many."""
    os.environ.setdefault("ZENOH_RUNTIME", RUNTIME)
    conf = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": mode,
        "listen/endpoints": list(listen),
        "connect/endpoints": [e for e in connect if e not in listen],
        "scouting/multicast/enabled": False,
        "open/return_conditions/connect_scouted": False,
        "connect/retry": {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2},
        "transport/link/tx/lease": lease_ms,
        "transport/link/tx/keep_alive": 4,
        "transport/unicast/accept_timeout": ACCEPT_TIMEOUT_MS,
        "transport/unicast/accept_pending": ACCEPT_PENDING,
    }
    if security is not None:
        me = security.identity
        settings["transport/link/tls"] = {
            "root_ca_certificate": str(me.ca),
            "listen_certificate": str(me.cert),
            "listen_private_key": str(me.key),
            "connect_certificate": str(me.cert),
            "connect_private_key": str(me.key),
            "enable_mtls": True,
        }
        settings["access_control"] = security.policy
    for key, value in settings.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def free_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct TCP ports on ``host`` (an address of this machine) free right now."""
    sockets, ports = [], []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((host, 0))
            sockets.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in sockets:
            s.close()
    return ports
