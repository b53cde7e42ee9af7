"""Statuses for fake members: every field a real one has, with the defaults of an agent
that has started and done nothing yet, and of a recorder that writes without trouble; a
test names only what it is about."""

from __future__ import annotations

from typing import Any

from hobs.protocol.control import AgentStatus, RecorderStatus

AGENT_DEFAULTS: dict[str, Any] = {
    "event": 1,
    "iteration": 0,
    "started_run": True,
    "finished": False,
    "quiescent_at": None,
    "awaiting_plant": False,
    "partition": None,
    "sample": 0,
    "neighbors": [],
    "graph_version": 0,
    "graph_latest": 0,
    "horizon": None,
    "counts": {},
    "late": 0,
    "missing": 0,
    "iteration_period_s": {},
    "slot_lateness_s": {},
    "alive": {},
    "listening": [],
    "network_faults": {},
    "first_event": {},
    "sends_from_event": 1,
    "clock": None,
    "estimate": [],
    "last_z": None,
}


def agent_status(common: dict[str, Any], **fields: Any) -> AgentStatus:
    """An agent's status: ``common`` (``Port.common_status``) and ``fields`` over the defaults."""
    return AgentStatus(**common, **(AGENT_DEFAULTS | fields))


RECORDER_DEFAULTS: dict[str, Any] = {
    "t": 0.0,
    "written": 0,
    "pending": 0,
    "path": "recording.db",
    "estimates": {},
    "degraded": False,
    "write_errors": 0,
    "last_write_error": None,
    "unwritten": 0,
    "lost": 0,
    "after_close": 0,
}


def recorder_status(common: dict[str, Any], **fields: Any) -> RecorderStatus:
    """The recorder's status: ``common`` and ``fields`` over the defaults."""
    return RecorderStatus(**common, **(RECORDER_DEFAULTS | fields))


def deaf_to(port: Any, lost: str) -> None:
    """Zenoh's failure seen on a 30-agent mesh: ``port``'s liveliness subscriptions are
    never told of the token ``lost`` (announced before or after they were declared)."""
    watch = port.transport.watch_liveliness

    def watch_liveliness(key, handler) -> None:
        watch(key, lambda k, alive: None if k == lost else handler(k, alive))

    port.transport.watch_liveliness = watch_liveliness
