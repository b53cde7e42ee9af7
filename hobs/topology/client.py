"""Asking the topology controller for a runtime change: a ``Command`` on ``topology/command``,
answered with a ``CommandReply``.

One path for both senders: ``hobs topology set|remove|add`` (an operator) and the launcher's
scripted ``topology`` faults, so a scripted command is the same typed message, taken and
refused by the same controller code, as one typed at the command line.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hobs.protocol.control import Command, CommandReply

if TYPE_CHECKING:
    from hobs.node.port import Port


async def send(port: Port, command: Command, timeout: float) -> CommandReply | None:
    """The controller's answer to ``command`` (None: none within ``timeout`` seconds)."""
    replies = await port.query(port.keys.command, CommandReply, command, timeout)
    return replies[0] if replies else None


def describe(command: Command) -> str:
    """``command`` as the command line writes it: ``set 2 --neighbors 1,2 --at 9``."""
    words = [command.op, str(command.agent)]
    if command.neighbors is not None:
        words += ["--neighbors", ",".join(map(str, command.neighbors))]
    if command.at is not None:
        words += ["--at", f"{command.at:g}"]
    if command.force:
        words.append("--force")
    return " ".join(words)
