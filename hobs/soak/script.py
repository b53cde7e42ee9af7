"""A schedule as the two things that carry it out: a config whose ``[[faults]]`` hold its
scripted steps (and, for a reproduction, all of them), and the command lines of its
operator's steps.

The config is the user's own, read as TOML data, with ``run.duration``, ``[network]`` and
``[[faults]]`` set; it is written back with ``toml_text``, a writer of the data a config
holds (tables, arrays of tables, numbers, strings, booleans and arrays of them) that checks
its own output reads back as the same data.
"""

from __future__ import annotations

import json
import math
import tomllib
from typing import Any

from hobs.errors import HobsError
from hobs.soak.schedule import Schedule, Step

MEMBER_FLAG = {"plant/0": "plant", "topology/0": "topology", "recorder/0": "recorder"}


def fault_entry(step: Step, heal: float | None = None) -> dict[str, Any] | None:
    """``step`` as one ``[[faults]]`` entry (None for a ``heal`` or ``restore``: it is its
    partition's or cut's ``until``, given as ``heal``)."""
    entry: dict[str, Any] = {"at": step.at}
    role, _, ident = step.target.partition("/")
    if step.action == "partition":
        assert step.groups is not None and heal is not None
        return entry | {"partition": [list(g) for g in step.groups], "until": heal}
    if step.action == "cut":
        assert heal is not None
        return entry | {"cut_host": ident, "until": heal}
    if step.action in ("heal", "restore"):
        return None
    if step.action in ("set", "remove", "add"):
        entry |= {"topology": step.action, "agent": int(ident)}
        if step.neighbors is not None:
            entry["neighbors"] = list(step.neighbors)
        if step.effective is not None:
            entry["effective"] = step.effective
        return entry
    if role == "agent":
        return entry | {step.action: int(ident)}
    if role == "router":
        return entry | {f"{step.action}_router": int(ident)}
    return entry | {f"{step.action}_{role}": True}


def config_data(base: dict[str, Any], schedule: Schedule, everything: bool = False) -> dict:
    """``base`` (a config as TOML data) running ``schedule``: its duration, its network
    faults, and its scripted steps added to the config's own ``[[faults]]`` (with
    ``everything``, the operator's steps too, as a reproduction)."""
    data = json.loads(json.dumps(base))
    data.setdefault("run", {})["duration"] = schedule.duration
    if schedule.network:
        data["network"] = dict(schedule.network)
    faults = list(data.get("faults", []))
    steps = schedule.steps
    for k, step in enumerate(steps):
        if step.by != "script" and not everything:
            continue
        heal = None
        if step.action in ("partition", "cut"):
            undo = "heal" if step.action == "partition" else "restore"
            heal = next(s.at for s in steps[k + 1 :] if (s.action, s.target) == (undo, step.target))
        entry = fault_entry(step, heal)
        if entry is not None:
            faults.append(entry)
    if faults:
        data["faults"] = faults
    return data


def operator_argv(step: Step, swarm: str) -> list[str]:
    """The ``hobs`` arguments an operator types for ``step`` on the swarm ``swarm``."""
    role, _, ident = step.target.partition("/")
    if step.action in ("set", "remove", "add"):
        argv = ["topology", step.action, ident]
        if step.neighbors is not None:
            argv += ["--neighbors", ",".join(map(str, step.neighbors))]
        if step.effective is not None:
            argv += ["--at", f"{step.effective:g}"]
        return [*argv, "--swarm", swarm, "--json"]
    verb = {"stop": "pause", "cont": "resume"}.get(step.action, step.action)
    who = ident if role == "agent" else MEMBER_FLAG.get(step.target, step.target)
    return ["swarm", verb, who, "--swarm", swarm, "--json"]


# -- TOML ----------------------------------------------------------------------------------
def toml_text(data: dict[str, Any], header: str = "") -> str:
    """``data`` as TOML, ``header`` as comment lines above it; raises ``HobsError`` if
    the text would not read back as ``data`` (a value this writer cannot express)."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    _table(data, [], lines)
    text = "\n".join(lines).strip() + "\n"
    if tomllib.loads(text) != data:
        raise HobsError("soak: the config does not survive being written again as TOML")
    return text


def _table(data: dict[str, Any], path: list[str], lines: list[str]) -> None:
    plain = {k: v for k, v in data.items() if not _is_table(v) and not _is_tables(v)}
    for key, value in plain.items():
        lines.append(f"{_key(key)} = {_value(value)}")
    for key, value in data.items():
        if _is_table(value):
            lines += ["", f"[{'.'.join(_key(k) for k in [*path, key])}]"]
            _table(value, [*path, key], lines)
        elif _is_tables(value):
            for item in value:
                lines += ["", f"[[{'.'.join(_key(k) for k in [*path, key])}]]"]
                _table(item, [*path, key], lines)


def _is_table(value: object) -> bool:
    return isinstance(value, dict)


def _is_tables(value: object) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def _key(key: str) -> str:
    bare = key.replace("_", "").replace("-", "")
    return key if key and bare.isascii() and bare.isalnum() else json.dumps(key)


def _value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(v)}" for k, v in value.items()) + "}"
    raise HobsError(f"soak: cannot write {type(value).__name__} {value!r} as TOML")
