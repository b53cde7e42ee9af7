"""Wire format: msgpack maps with a schema version, the swarm, the sender and simulated time.

Every payload is a map ``{"v": VERSION, "kind": ..., "swarm": ..., "from": "<role>/<id>",
"t": <simulated seconds>, ...}``; numpy arrays travel as ``{"dtype": "<f8", "shape": [...],
"data": <raw little-endian bytes>}``. ``decode`` checks all of it against what the key and
the receiver expect and raises ``Rejected`` with a short reason (the status counters'
names) on the first problem, so nothing malformed reaches the estimator.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

VERSION = 1
FLOAT = "<f8"
MAX_BYTES = 1 << 20
"""The most bytes a message may have unless its kind says otherwise, refused before it is
decoded: msgpack takes time and memory in proportion (a 5 MB array of nils, 0.3-0.6 s and
200 MB, stalled agents past their lease)."""


class Rejected(Exception):
    """A payload that failed validation; ``reason`` is one of ``REASONS``."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


REASONS = (
    "malformed",  # not msgpack, not a map, a field missing or of the wrong type
    "version",  # unknown schema version
    "kind",  # another kind of message than the key carries
    "swarm",  # another swarm's name
    "sender",  # sender (or event / iteration) does not match the key
    "shape",  # an array of the wrong shape
    "dtype",  # an array of the wrong element type
    "nonfinite",  # NaN or infinity
    "stale",  # older than what the receiver is working on
    "future",  # implausibly far ahead
    "duplicate",  # a message already received
)


def array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=FLOAT)
    return {"dtype": FLOAT, "shape": list(a.shape), "data": a.tobytes()}


def encode(kind: str, swarm: str, sender: str, t: float, **fields: Any) -> bytes:
    """One message; numpy arrays among ``fields`` are packed as raw bytes."""
    body = {"v": VERSION, "kind": kind, "swarm": swarm, "from": sender, "t": float(t)}
    for name, value in fields.items():
        body[name] = array(value) if isinstance(value, np.ndarray) else value
    return msgpack.packb(body, use_bin_type=True)


def decode(
    payload: bytes,
    kind: str | None,
    swarm: str,
    sender: str | None = None,
    limit: int = MAX_BYTES,
) -> dict[str, Any]:
    """The map of a ``kind`` message (any kind: None) from ``sender`` in ``swarm``, checked,
    of at most ``limit`` bytes; raises ``Rejected``."""
    if len(payload) > limit:
        raise Rejected("malformed", f"{len(payload)} bytes: more than {limit} (not decoded)")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for garbage
        raise Rejected("malformed", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise Rejected("malformed", "not a map")
    if body.get("v") != VERSION:
        raise Rejected("version", f"schema version {body.get('v')!r}, expected {VERSION}")
    if kind is not None and body.get("kind") != kind:
        raise Rejected("kind", f"{body.get('kind')!r} on a {kind} key")
    if body.get("swarm") != swarm:
        raise Rejected("swarm", f"swarm {body.get('swarm')!r}")
    if sender is not None and body.get("from") != sender:
        raise Rejected("sender", f"from {body.get('from')!r} on {sender}'s key")
    t = body.get("t")
    if not isinstance(t, float) or not math.isfinite(t):
        raise Rejected("malformed" if not isinstance(t, float) else "nonfinite", "time t")
    return body


def integer(body: Mapping[str, Any], name: str, low: int = 0, high: int = 2**62) -> int:
    value = body.get(name)
    if not isinstance(value, int) or isinstance(value, bool):
        raise Rejected("malformed", f"{name} is not an integer")
    if not low <= value <= high:
        raise Rejected("malformed", f"{name} = {value} out of range")
    return value


def real(body: Mapping[str, Any], name: str) -> float:
    value = body.get(name)
    if not isinstance(value, (float, int)) or isinstance(value, bool):
        raise Rejected("malformed", f"{name} is not a number")
    if not math.isfinite(value):
        raise Rejected("nonfinite", name)
    return float(value)


def unpack_array(body: Mapping[str, Any], name: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """The array field ``name``; ``None`` in ``shape`` accepts any length along that axis."""
    field = body.get(name)
    if not isinstance(field, dict):
        raise Rejected("malformed", f"{name} is not an array")
    if field.get("dtype") != FLOAT:
        raise Rejected("dtype", f"{name} has dtype {field.get('dtype')!r}, expected {FLOAT}")
    got = field.get("shape")
    data = field.get("data")
    if (
        not isinstance(got, list)
        or len(got) != len(shape)
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in got)
        or any(want is not None and d != want for d, want in zip(got, shape, strict=True))
    ):
        raise Rejected("shape", f"{name} has shape {got!r}, expected {list(shape)}")
    if not isinstance(data, bytes) or len(data) != 8 * math.prod(got):
        raise Rejected(
            "shape", f"{name} has {len(data) if isinstance(data, bytes) else 'no'} bytes"
        )
    a = np.frombuffer(data, dtype=FLOAT).reshape(got)
    if not np.isfinite(a).all():
        raise Rejected("nonfinite", name)
    return a


def neighbor_table(value: Any, m: int) -> list[list[int]]:
    """``m`` lists of agent labels in ``1..m`` (a graph on the wire)."""
    if not isinstance(value, list) or len(value) != m:
        raise Rejected(
            "shape", f"neighbour table of {len(value) if isinstance(value, list) else '?'} rows"
        )
    for row in value:
        if not isinstance(row, list) or not all(
            isinstance(j, int) and not isinstance(j, bool) and 1 <= j <= m for j in row
        ):
            raise Rejected("malformed", "neighbour labels")
    return value


def inspect(payload: bytes) -> dict[str, Any]:
    """Any hobs message as a plain map, arrays as numpy arrays (for tools that show
    messages: nothing is checked beyond the framing). Raises ``Rejected``."""
    try:
        body = msgpack.unpackb(payload, raw=False)
    except Exception as exc:
        raise Rejected("malformed", f"not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        return {"value": body}
    return {str(k): _arrays(v) for k, v in body.items()}


def _arrays(value: Any) -> Any:
    if isinstance(value, dict):
        if value.keys() == {"dtype", "shape", "data"} and isinstance(value["data"], bytes):
            with contextlib.suppress(Exception):
                return np.frombuffer(value["data"], dtype=value["dtype"]).reshape(value["shape"])
        return {str(k): _arrays(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_arrays(v) for v in value]
    return value
