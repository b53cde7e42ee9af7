"""Every control-plane message kind, and every way of getting one wrong, through a Port.

Each bad message must be counted under its own reason, exactly once, and reach no handler;
the good one is taken once, and the same bytes again are ``stale``.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from dataclasses import dataclass
from typing import Any

import msgpack
import pytest

from hobs.node.memory import MemoryBus
from hobs.protocol.control import (
    Command,
    FaultRecord,
    HoldFor,
    Joined,
    LauncherRequest,
    Partition,
    Release,
)
from hobs.protocol.messages import Numbering, Wire

SWARM = "demo"


def wire() -> Wire:
    return Wire(SWARM, n=4, outputs=[1, 1, 1], q=5, events=10)


@dataclass(frozen=True)
class Case:
    kind: type
    good: Any
    sender: tuple[str, int]
    """Who may send it."""
    intruder: tuple[str, int]
    """A member that may not."""
    key: str
    query: bool = False


KEYS = wire().keys
CASES = [
    Case(Partition, Partition([[1, 2], [3]]), ("launcher", 0), ("agent", 2), KEYS.network),
    Case(HoldFor, HoldFor("agent/2"), ("launcher", 0), ("recorder", 0), KEYS.hold),
    Case(Release, Release(500), ("launcher", 0), ("plant", 0), KEYS.hold),
    Case(
        FaultRecord,
        FaultRecord("kill", "agent/2", "SIGKILL agent/2 (pid 7)", 1.7e9),
        ("launcher", 0),
        ("agent", 1),
        KEYS.fault,
    ),
    Case(
        Command,
        Command("remove", 3, None, 4.0, False),
        ("cli", 4242),
        ("agent", 1),
        KEYS.command,
        query=True,
    ),
    Case(
        LauncherRequest,
        LauncherRequest("kill", "agent/2"),
        ("cli", 4242),
        ("agent", 3),
        KEYS.launcher,
        query=True,
    ),
    Case(Joined, Joined(2, 7), ("agent", 2), ("plant", 0), KEYS.joined(2)),
]
BROKEN_FIELDS = {
    Partition: {"groups": [[1, 99]]},
    HoldFor: {"member": "agent/9"},
    Release: {"k": "five hundred"},
    FaultRecord: {"detail": 7},
    Command: {"op": "explode"},
    LauncherRequest: {"who": "agent/0"},
    Joined: {"agent": 9},
}
NONFINITE = {FaultRecord: {"wall": float("nan")}, Command: {"at": float("inf")}}


def repack(payload: bytes, body: dict | None = None, **envelope: Any) -> bytes:
    msg = msgpack.unpackb(payload, raw=False)
    msg.update(envelope)
    if body is not None:
        msg["body"] = {**msg["body"], **body}
    return msgpack.packb(msg, use_bin_type=True)


def variants(case: Case, good: bytes, intruder: bytes) -> list[tuple[str, bytes]]:
    out = [
        ("malformed", b"\x93\x01\x02"),
        ("malformed", good[: len(good) // 2]),
        ("malformed", repack(good, BROKEN_FIELDS[case.kind])),
        ("malformed", _without(good, "body")),
        ("version", repack(good, v=99)),
        ("kind", repack(good, kind="status.agent")),
        ("swarm", repack(good, swarm="another")),
        ("sender", intruder),
        ("nonfinite", repack(good, t=float("nan"))),
    ]
    if case.kind in NONFINITE:
        out.append(("nonfinite", repack(good, NONFINITE[case.kind])))
    if getattr(case.kind, "CONTROL", False):
        out.append(("malformed", _without(good, "seq")))
    return out


def _without(payload: bytes, field: str) -> bytes:
    msg = msgpack.unpackb(payload, raw=False)
    del msg[field]
    return msgpack.packb(msg, use_bin_type=True)


async def settle() -> None:
    for _ in range(5):
        await asyncio.sleep(0)


async def deliver(case: Case, payloads: list[bytes]) -> tuple[list[Any], Counter, list]:
    """Send ``payloads`` to a fresh receiver of ``case``; what it took, what it rejected."""
    bus = MemoryBus()
    receiver = bus.port(wire(), "topology" if case.kind is Command else "agent", 1)
    sender = bus.port(wire(), "cli", 1)
    taken: list[Any] = []
    errors: list = []
    if case.query:

        def on_request(request) -> None:
            if request.error is not None:
                errors.append(request.error.reason)
            else:
                taken.append(request.message)

        receiver.queryable(case.key, on_request, kinds=case.kind)
        for payload in payloads:
            await sender.query_payloads(case.key, payload, timeout=0.5)
    else:
        receiver.subscribe(case.key, case.kind, taken.append)
        for payload in payloads:
            sender.publish_payload(case.key, payload)
        await settle()
    return taken, receiver.rejected, errors


def encoded(case: Case, who: tuple[str, int]) -> bytes:
    return wire().encode(case.good, f"{who[0]}/{who[1]}", Numbering().next)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.kind.__name__)
async def test_a_good_control_message_is_taken_once_and_its_replay_is_stale(case: Case) -> None:
    good = encoded(case, case.sender)
    taken, rejected, errors = await deliver(case, [good, good])
    if getattr(case.kind, "CONTROL", False):
        assert taken == [case.good]
        assert rejected == Counter({"stale": 1})
        assert errors == (["stale"] if case.query else [])
    else:  # a joiner's word is not an order: hearing it twice is fine
        assert taken == [case.good, case.good]
        assert rejected == Counter() and errors == []


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.kind.__name__)
async def test_each_bad_control_message_is_counted_under_its_own_reason(case: Case) -> None:
    good = encoded(case, case.sender)
    intruder = encoded(case, case.intruder)
    if case.kind is Joined:  # it names its agent: another agent cannot send it
        intruder = encoded(case, ("agent", 3))
    for reason, payload in variants(case, good, intruder):
        taken, rejected, errors = await deliver(case, [payload])
        assert taken == [], (reason, taken)
        assert rejected == Counter({reason: 1}), (case.kind.__name__, reason, rejected)
        if case.query:
            assert errors == [reason]


async def test_an_empty_map_on_the_network_key_is_not_a_heal() -> None:
    """The case that broke: ``{"nothing": 1}`` on ``control/network`` healed a partition."""
    bus = MemoryBus()
    agent = bus.port(wire(), "agent", 1)
    launcher = bus.port(wire(), "launcher", 0)
    got: list[Partition] = []
    agent.subscribe(KEYS.network, Partition, got.append)
    launcher.publish(KEYS.network, Partition([[1], [2, 3]]))
    launcher.publish_payload(KEYS.network, msgpack.packb({"nothing": 1}))
    good = launcher.publish(KEYS.network, Partition(None))
    nothing = _without(repack(good, seq=msgpack.unpackb(good)["seq"] + 1), "body")
    launcher.publish_payload(KEYS.network, nothing)
    await settle()
    assert got == [Partition([[1], [2, 3]]), Partition(None)]
    assert agent.rejected == Counter({"version": 1, "malformed": 1})  # no envelope; no body
