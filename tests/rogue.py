"""A rogue peer for tests: it floods a running swarm's agents with bad and replayed traffic."""

from __future__ import annotations

import asyncio
import collections
import os
import random
import time

import msgpack
import numpy as np
import zenoh

from hobs.node.bridge import Link
from hobs.protocol import codec
from hobs.protocol.keys import Keys


def _repack(payload: bytes, **change) -> bytes:
    body = msgpack.unpackb(payload, raw=False)
    body.update(change)
    return msgpack.packb(body, use_bin_type=True)


def _array_of(payload: bytes, name: str) -> np.ndarray:
    body = msgpack.unpackb(payload, raw=False)
    field = body[name]
    return np.frombuffer(field["data"], field["dtype"]).reshape(field["shape"])


class Rogue:
    """Captures the real traffic of a swarm and sends it back broken, stale, early or twice.

    Every kind of message an agent reads is attacked: samples ``y``, neighbours' ``z``, the
    graph, the clock and network control. ``sent`` counts messages by the reject each is
    built to cause."""

    def __init__(self, link: Link, keys: Keys, m: int, seed: int = 0) -> None:
        self.link, self.keys, self.m = link, keys, m
        self.rng = random.Random(seed)
        self.seen: dict[str, collections.deque[tuple[str, bytes]]] = {
            kind: collections.deque(maxlen=400) for kind in ("y", "z", "graph", "clock")
        }
        self.sent: collections.Counter[str] = collections.Counter()
        link.subscribe(keys.everything, self._capture)

    def _capture(self, key: str, payload: bytes) -> None:
        chunks = self.keys.parse(key) or ()
        kind = {
            ("plant", "y"): "y",
            ("plant", "clock"): "clock",
            ("topology", "graph"): "graph",
        }.get(tuple(chunks[:2]))
        if kind is None and len(chunks) == 5 and chunks[0] == "agent" and chunks[2] == "z":
            kind = "z"
        if kind is not None:
            self.seen[kind].append((key, payload))

    def ready(self) -> bool:
        return all(len(self.seen[k]) >= 2 for k in ("y", "z", "graph", "clock"))

    def _put(self, reason: str, key: str, payload: bytes) -> None:
        self.link.session.put(  # not to our own subscriber: it captures the swarm's traffic
            key,
            payload,
            congestion_control=zenoh.CongestionControl.BLOCK,
            allowed_destination=zenoh.Locality.REMOTE,
        )
        self.sent[reason] += 1

    def _old(self, kind: str) -> tuple[str, bytes]:
        """A message seen a while ago (replayed: stale by now)."""
        items = self.seen[kind]
        return items[self.rng.randrange(0, max(1, len(items) // 2))]

    def one_round(self) -> None:
        """One of every attack."""
        rng, keys = self.rng, self.keys
        y_key, y = self.seen["y"][-1]
        z_key, z = self.seen["z"][-1]
        g_key, g = self.seen["graph"][-1]
        c_key, c = self.seen["clock"][-1]
        zb = msgpack.unpackb(z, raw=False)
        s, j, k = zb["from"].split("/")[1], zb["j"], zb["k"]
        other = str(rng.choice([a for a in range(1, self.m + 1) if str(a) != s]))
        targets = [y_key, z_key, g_key, c_key, keys.network]
        for key in targets:
            self._put("malformed", key, os.urandom(rng.randrange(0, 200)))
        for key, payload in ((y_key, y), (z_key, z), (g_key, g), (c_key, c)):
            self._put("malformed", key, payload[: rng.randrange(1, len(payload))])
            self._put("swarm", key, _repack(payload, swarm="another"))
            self._put("version", key, _repack(payload, v=99))
        for agent in range(1, self.m + 1):  # every agent's keys: the last seen may be one's
            self._put("kind", keys.z(agent, j, k), y)
            self._put("kind", keys.y(agent), z)
        n = _array_of(z, "z").shape[0]
        self._put("shape", z_key, _repack(z, z=codec.array(np.zeros(n + 1))))
        self._put("shape", y_key, _repack(y, y=codec.array(np.zeros((3, 7)))))
        self._put("nonfinite", z_key, _repack(z, z=codec.array(np.full(n, np.nan))))
        self._put(
            "nonfinite", y_key, _repack(y, y=codec.array(np.full_like(_array_of(y, "y"), np.inf)))
        )
        self._put("nonfinite", z_key, _repack(z, t=float("inf")))
        self._put("sender", keys.z(int(other), j, k), z)  # agent s's z on another's key
        self._put("sender", z_key, _repack(z, j=j + 1))  # the body's indices are not the key's
        self._put("duplicate", z_key, z)
        self._put("duplicate", y_key, y)
        for kind in ("y", "z", "graph", "clock"):
            self._put("stale", *self._old(kind))
        self._put("future", keys.z(int(s), j + 50, k), _repack(z, j=j + 50))
        self._put("future", y_key, _repack(y, k0=zb["j"] * 10**6))
        for body in ({"groups": "all"}, {"groups": [[1, 99]]}, {"nothing": 1}, [1, 2]):
            self._put("malformed", keys.network, msgpack.packb(body))

    async def flood(self, done, seconds: float, rate: float = 5000.0) -> None:
        """Attack until ``done()`` or ``seconds`` pass, at about ``rate`` messages a second."""
        deadline = time.monotonic() + seconds
        while not self.ready() and not done() and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        start, count = time.monotonic(), 0
        while not done() and time.monotonic() < deadline:
            self.one_round()
            count = sum(self.sent.values())
            behind = count / rate - (time.monotonic() - start)
            await asyncio.sleep(max(0.0, behind))
