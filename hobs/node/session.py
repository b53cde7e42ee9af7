"""Zenoh session configuration for a swarm on one machine (measured choices, see the README).

Every process is a peer listening on its own ``tcp/127.0.0.1:<port>`` and connecting to the
endpoints it is given; multicast scouting is off, so only processes told about each other
meet, and two swarms on different ports never mix. Gossip stays on, so a peer that reaches
one member learns the others and connects to them directly (peer to peer, no broker).
``open`` returns at once instead of waiting half a second for endpoints still starting, and
failed connections are retried every 50 ms at first. The lease is 1 s (keep-alive every
250 ms), on every process, so a frozen peer is declared dead in about a second.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Sequence

import zenoh

LEASE_MS = 1000


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{port}"


def config(listen: Sequence[str], connect: Sequence[str], lease_ms: int = LEASE_MS) -> zenoh.Config:
    """A peer-mode config listening on ``listen`` and connecting to ``connect``."""
    conf = zenoh.Config()
    settings = {
        "mode": "peer",
        "listen/endpoints": list(listen),
        "connect/endpoints": [e for e in connect if e not in listen],
        "scouting/multicast/enabled": False,
        "open/return_conditions/connect_scouted": False,
        "connect/retry": {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2},
        "transport/link/tx/lease": lease_ms,
        "transport/link/tx/keep_alive": 4,
    }
    for key, value in settings.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def free_ports(count: int) -> list[int]:
    """``count`` distinct TCP ports on 127.0.0.1 that are free right now."""
    sockets, ports = [], []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            sockets.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in sockets:
            s.close()
    return ports
