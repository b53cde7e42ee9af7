"""The run summary: one builder for ``hobs simulate --json`` and ``hobs report --json``."""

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
    """The summary object: errors at every event, rates, and ``extra`` fields as given."""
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
    }
    summary.update(extra)
    return jsonable(summary)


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
