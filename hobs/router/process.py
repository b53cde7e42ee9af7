"""A Zenoh session in router mode, as a member of the swarm: it relays between the peers
that reach it (two subnets with no IP route between them meet only through it), declares
its liveliness token and answers its status like every member, and enforces the same
access policy on what enters and leaves it (its own subject may relay everything; each
peer it relays for is held to that peer's row)."""

from __future__ import annotations

from hobs.core.design import Design
from hobs.node.port import Port
from hobs.protocol.control import RouterStatus


async def run(port: Port, design: Design) -> None:
    """Relay until stopped (the relaying is Zenoh's own: nothing passes through Python)."""
    port.serve_status(lambda common: RouterStatus(**common))
    port.ready()
    await port.stopped.wait()
