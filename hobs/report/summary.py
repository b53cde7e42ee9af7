"""The run summary: one builder for ``hobs simulate --json`` and ``hobs report --json``.

Its ``warnings`` list the conditions under which its numbers do not mean what they seem,
each ``{"kind", "t", "message"}``; ``warning_lines`` is how every command shows them.
"""

from __future__ import annotations

import json
import math
import warnings
from typing import Any

import numpy as np

MACHINE_FLOOR = 1e-12
"""Relative error below which a run is at machine precision and stops "decaying"."""


def event_errors(event_x: np.ndarray, event_xhat: np.ndarray) -> np.ndarray:
    """``|x_i(t_j) - x(t_j)|_2`` for every event ``j`` and agent ``i``: shape ``(E, m)``."""
    return np.linalg.norm(event_xhat - event_x[:, None, :], axis=2)


def decaying_part(t: np.ndarray, error: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Indices of the first events, until the error reaches its floor.

    The floor is the larger of machine precision (relative to ``|x|``) and the level the
    error settles at (the least error of the last quarter of the run, which a disturbance
    or noise keeps above zero); the decay is over once the error is within 10x of it.
    """
    if error.size == 0:
        return np.arange(0)
    last = error[-max(1, error.size // 4) :]
    tail = float(np.nanmin(last)) if np.isfinite(last).any() else 0.0
    floor = np.maximum(MACHINE_FLOOR * scale, tail)
    below = np.flatnonzero(error <= 10 * floor)
    end = int(below[0]) if below.size else error.size
    return np.arange(end)


def empirical_rate(t: np.ndarray, error: np.ndarray, scale: np.ndarray) -> float | None:
    """Least-squares slope of ``-ln error`` against time over the decaying part."""
    idx = decaying_part(t, error, scale)
    idx = idx[np.isfinite(error[idx]) & (error[idx] > 0)]
    if idx.size < 3:
        return None
    slope = np.polyfit(t[idx], -np.log(error[idx]), 1)[0]
    return float(slope)


def build_summary(
    event_t: np.ndarray,
    event_x: np.ndarray,
    event_xhat: np.ndarray,
    agent_ids: list[int],
    lambda_: float | None,
    **extra: Any,
) -> dict[str, Any]:
    """The summary object: errors at every event, rates, and ``extra`` fields as given.

    ``extra["warnings"]`` come first in ``warnings``, then this function's own (numbers
    that are not finite)."""
    given = extra.pop("warnings", None) or []
    per_agent = event_errors(event_x, event_xhat)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an event no agent reported is NaN
        error = np.nanmax(per_agent, axis=1) if per_agent.size else np.zeros(0)
    scale = np.linalg.norm(event_x, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = np.where(scale > 0, error / scale, np.inf)
    summary: dict[str, Any] = {
        "event_times": event_t.tolist(),
        "error": error.tolist(),
        "relative_error": relative.tolist(),
        "per_agent_error": {str(i): per_agent[:, k].tolist() for k, i in enumerate(agent_ids)},
        "empirical_rate": empirical_rate(event_t, error, scale),
        "agents_reporting": np.isfinite(per_agent).sum(axis=1).tolist() if per_agent.size else [],
        "final_error": float(error[-1]) if error.size else None,
        "final_relative_error": float(relative[-1]) if error.size else None,
        "lambda": lambda_,
        "warnings": merge_warnings(given, nonfinite_warnings(event_t, error, per_agent, scale)),
    }
    summary.update(extra)
    return jsonable(summary)


def warning(kind: str, t: float | None, message: str) -> dict[str, Any]:
    """One entry of ``warnings``: what kind, from when (simulated seconds, or None), and one
    sentence saying what happened and what it does to the numbers."""
    return {"kind": kind, "t": None if t is None else float(t), "message": message}


def merge_warnings(*lists: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The lists one after the other, each warning once (its first time)."""
    out: list[dict[str, Any]] = []
    for entries in lists:
        for entry in entries:
            entry = jsonable(dict(entry))
            if entry not in out:
                out.append(entry)
    return out


def misses_line(summary: dict[str, Any]) -> str | None:
    """One line with every agent's misses (``summary["misses"]``), to print under the numbers:
    the neighbours' ``z`` its iterations went without (and how many came late), in
    realtime, and the samples it predicted over; None for a summary without them."""
    misses = summary.get("misses")
    if not isinstance(misses, dict) or not misses:
        return None
    realtime = summary.get("mode") == "realtime"
    each = []
    for agent, m in misses.items():
        if not isinstance(m, dict):
            each.append(f"agent {agent}: left no status")
            continue
        samples = f"{m['samples_predicted']} of {m['samples']} samples predicted over"
        awaited = "" if m["z_awaited"] is None else f" of {m['z_awaited']}"
        z = f"{m['z_missing']}{awaited} z missing ({m['z_late']} late), "
        each.append(f"agent {agent}: {z if realtime else ''}{samples}")
    return "misses: " + "; ".join(each)


def warning_lines(summary: dict[str, Any]) -> list[str]:
    """``warning: <message>`` for each of the summary's warnings, to print under its numbers."""
    return [f"warning: {w.get('message') or w.get('kind')}" for w in summary.get("warnings") or []]


def nonfinite_warnings(
    event_t: np.ndarray, error: np.ndarray, per_agent: np.ndarray, scale: np.ndarray
) -> list[dict[str, Any]]:
    """A warning from the first event whose state or error overflowed (an agent missing at
    an event is NaN in ``per_agent`` and is not one)."""
    if not error.size:
        return []
    bad = ~np.isfinite(error) | ~np.isfinite(scale) | np.isinf(per_agent).any(axis=1)
    if not bad.any():
        return []
    t = float(event_t[int(np.argmax(bad))])
    return [
        warning(
            "nonfinite",
            t,
            f"the state or the estimates are not finite from t = {t:.6g} s: the errors from "
            "then on mean nothing",
        )
    ]


def jsonable(value: Any) -> Any:
    """Replace NaN and infinities by ``None`` (JSON has neither) and numpy scalars by floats."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def dumps(summary: dict[str, Any]) -> str:
    return json.dumps(jsonable(summary), allow_nan=False)
