"""Checked packing of the control plane's frozen dataclasses, from their type hints.

A control message (status, partition, hold, command, request, reply, fault) is a frozen
dataclass whose fields are annotated with one of: ``int``, ``float``, ``str``, ``bool``,
``np.ndarray``, another such dataclass, ``list[T]``, ``dict[str, T]`` or ``T | None`` of
these. ``pack`` turns one into plain values for the codec; ``unpack`` rebuilds it and
raises ``Rejected`` naming the field on the first value of the wrong type, a missing
field, or a float that is NaN or infinite (a ``float`` field takes an ``int`` too).
Unknown fields are ignored, so a newer sender may add fields.

The checker of each class is built once from its annotations and cached.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np

from hobs.protocol.codec import FLOAT, Rejected, array

Check = Callable[[Any, str], Any]


def pack(obj: Any) -> Any:
    """Plain values for the codec: dataclasses as maps, arrays as typed byte blobs."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: pack(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return array(obj)
    if isinstance(obj, (list, tuple)):
        return [pack(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): pack(v) for k, v in obj.items()}
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def unpack(cls: type, body: Any, where: str = "") -> Any:
    """An instance of dataclass ``cls`` from the map ``body``; raises ``Rejected``."""
    return _checker(cls)(body, where)


@cache
def _checker(tp: Any) -> Check:
    if dataclasses.is_dataclass(tp):
        return _dataclass_checker(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1:
            raise TypeError(f"unsupported union {tp}")
        check = _checker(inner[0])
        return lambda v, w: None if v is None else check(v, w)
    if origin is list:
        item = _checker(args[0])

        def check_list(v: Any, w: str) -> list:
            if not isinstance(v, list):
                raise Rejected("malformed", f"{w} is not a list")
            return [item(x, f"{w}[{i}]") for i, x in enumerate(v)]

        return check_list
    if origin is dict:
        if args[0] is not str:
            raise TypeError(f"unsupported mapping {tp}")
        value = _checker(args[1])

        def check_dict(v: Any, w: str) -> dict:
            if not isinstance(v, dict) or not all(isinstance(k, str) for k in v):
                raise Rejected("malformed", f"{w} is not a map")
            return {k: value(x, f"{w}.{k}") for k, x in v.items()}

        return check_dict
    if tp is Any:
        return lambda v, w: v
    simple = _SIMPLE.get(tp)
    if simple is None:
        raise TypeError(f"unsupported field type {tp}")
    return simple


def _dataclass_checker(cls: type) -> Check:
    hints = typing.get_type_hints(cls)
    fields = [
        (f.name, _checker(hints[f.name]), _has_default(f))
        for f in dataclasses.fields(cls)
        if f.init
    ]

    def check(v: Any, w: str) -> Any:
        if not isinstance(v, dict):
            raise Rejected("malformed", f"{w or cls.__name__} is not a map")
        values = {}
        for name, check_field, optional in fields:
            if name not in v:
                if optional:
                    continue
                raise Rejected("malformed", f"{_join(w, name)} is missing")
            values[name] = check_field(v[name], _join(w, name))
        return cls(**values)

    return check


def _has_default(f: dataclasses.Field) -> bool:
    return f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _int(v: Any, w: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool):
        raise Rejected("malformed", f"{w} is not an integer")
    return v


def _float(v: Any, w: str) -> float:
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        raise Rejected("malformed", f"{w} is not a number")
    if not math.isfinite(v):
        raise Rejected("nonfinite", w)
    return float(v)


def _str(v: Any, w: str) -> str:
    if not isinstance(v, str):
        raise Rejected("malformed", f"{w} is not a string")
    return v


def _bool(v: Any, w: str) -> bool:
    if not isinstance(v, bool):
        raise Rejected("malformed", f"{w} is not true or false")
    return v


def _array(v: Any, w: str) -> np.ndarray:
    if not isinstance(v, dict) or v.get("dtype") != FLOAT:
        raise Rejected("malformed" if not isinstance(v, dict) else "dtype", f"{w} is not an array")
    shape, data = v.get("shape"), v.get("data")
    if (
        not isinstance(shape, list)
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
        or not isinstance(data, bytes)
        or len(data) != 8 * math.prod(shape)
    ):
        raise Rejected("shape", f"{w} has shape {shape!r} and {len(data or b'')} bytes")
    a = np.frombuffer(data, dtype=FLOAT).reshape(shape)
    if not np.isfinite(a).all():
        raise Rejected("nonfinite", w)
    return a


_SIMPLE: dict[Any, Check] = {
    int: _int,
    float: _float,
    str: _str,
    bool: _bool,
    np.ndarray: _array,
}
