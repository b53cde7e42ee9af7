"""Figures of a run, as in the paper: one component of ``x_1`` and ``x``, its error, and ``|x_1 - x|``."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

TINY = 1e-17
BOUND_STYLES = [
    {"ls": "--", "color": "tab:orange", "lw": 1.3},
    {"ls": ":", "color": "tab:green", "lw": 1.8},
]


def paper_figure(
    t: np.ndarray,
    x: np.ndarray,
    xhat: np.ndarray,
    event_t: np.ndarray,
    event_error: np.ndarray,
    bounds: list[tuple[str, np.ndarray]],
    path: Path,
    title: str,
    agent: int = 1,
    component: int = 3,
    marks: list[tuple[float, str]] | None = None,
) -> Path:
    """Panels (a) ``x_agent^(c)`` and ``x^(c)``, (b) their difference, (c) ``|x_agent - x|_2`` (log).

    Panel (c) overlays ``bounds``: ``(label, values at t)`` curves such as Theorem 1's envelope
    and the certified bound. ``marks`` are ``(time, label)`` pairs drawn as vertical lines
    (faults, graph changes).
    """
    c = min(component, x.shape[1]) - 1
    a = agent - 1
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True, constrained_layout=True)
    ax = axes[0]
    ax.plot(t, x[:, c], color="black", lw=1.4, label=f"$x^{{({c + 1})}}$ (plant)")
    ax.plot(
        t,
        xhat[:, a, c],
        color="tab:red",
        lw=1.0,
        label=f"$x_{{{agent}}}^{{({c + 1})}}$ (agent {agent})",
    )
    ax.set_ylabel(f"state component {c + 1}")
    ax.set_title(f"(a) {title}: component {c + 1} of agent {agent}'s estimate and of the state")
    ax.legend(loc="upper right")

    ax = axes[1]
    ax.plot(t, xhat[:, a, c] - x[:, c], color="tab:blue", lw=1.0)
    ax.axhline(0, color="gray", lw=0.5)
    ax.set_ylabel(f"$x_{{{agent}}}^{{({c + 1})}} - x^{{({c + 1})}}$")
    ax.set_title(f"(b) estimation error of component {c + 1}")

    ax = axes[2]
    err = np.linalg.norm(xhat[:, a, :] - x, axis=1)
    ax.semilogy(
        t, np.maximum(err, TINY), color="tab:blue", lw=1.0, label=f"$|x_{{{agent}}} - x|_2$"
    )
    if event_error.size:
        ax.semilogy(
            event_t,
            np.maximum(event_error, TINY),
            "o",
            ms=3,
            color="tab:blue",
            alpha=0.6,
            label="at event times $t_j$",
        )
    for (label, values), style in zip(bounds, BOUND_STYLES, strict=False):
        ax.semilogy(t, np.maximum(values, TINY), label=label, **style)
    finite = err[np.isfinite(err)]
    low = max(float(np.min(np.maximum(finite, TINY))) / 10 if finite.size else TINY, TINY)
    tops = [float(np.max(finite))] if finite.size else [1.0]
    tops += [float(np.nanmax(v)) for _, v in bounds if np.isfinite(v).any()]
    high = max(tops) * 10
    ax.set_ylim(low, high)
    ax.set_ylabel("$|x_i - x|_2$")
    ax.set_xlabel("time t (s)")
    ax.set_title(f"(c) norm of agent {agent}'s estimation error")
    ax.legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
        draw_marks(ax, marks or [], labelled=ax is axes[0])
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def short_label(mark: str) -> str:
    """``kill: kill agent/2 (pid 812)`` -> ``kill 2``; ``graph: remove agent 2`` -> ``graph -2``."""
    kind, _, detail = mark.partition(": ")
    if not detail:
        return re.sub(r"agent/(\d+)", r"agent \1", mark).replace("/0", "")
    detail = re.sub(r" \(pid \d+\)", "", detail)
    detail = re.sub(r"agent/(\d+)", r"\1", detail).replace("/0", "")
    if kind == "graph":
        detail = re.sub(r"^remove agent (\d+)$", r"-\1", detail)
        detail = re.sub(r"^add agent (\d+)$", r"+\1", detail)
        return f"graph {detail}"
    return detail if detail.startswith(kind) else f"{kind}: {detail}"


MARK_STYLE = {
    "fault": {"color": "tab:purple", "ls": "-"},
    "graph": {"color": "tab:gray", "ls": "--"},
    "member": {"color": "tab:red", "ls": ":"},
}


def draw_marks(ax: Any, marks: list[tuple[float, str]], labelled: bool = True) -> None:
    """Faults (solid), graph changes (dashed) and membership changes (dotted) as vertical
    lines, labelled at the top of the axes."""
    for when, mark in marks:
        kind = "graph" if mark.startswith("graph:") else "fault" if ": " in mark else "member"
        style = MARK_STYLE[kind]
        ax.axvline(when, lw=0.8, alpha=0.7, **style)
        if labelled:
            ax.annotate(
                short_label(mark),
                (when, 1.0),
                xycoords=("data", "axes fraction"),
                rotation=90,
                fontsize=7,
                va="top",
                ha="right",
                color=style["color"],
            )


def agents_figure(
    event_t: np.ndarray,
    per_agent: dict[str, list[float]],
    path: Path,
    title: str,
    marks: list[tuple[float, str]] | None = None,
) -> Path:
    """``max`` error of every agent at the event times, log scale."""
    fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
    for label, errors in per_agent.items():
        e = np.array([math.nan if v is None else v for v in errors], dtype=float)
        ax.semilogy(event_t, np.maximum(e, TINY), marker=".", lw=1, label=f"agent {label}")
    draw_marks(ax, marks or [])
    ax.set_xlabel("event time $t_j$ (s)")
    ax.set_ylabel("$|x_i(t_j) - x(t_j)|_2$")
    ax.set_title(f"{title}: every agent's error at the event times")
    ax.grid(True, alpha=0.3)
    if len(per_agent) <= 12:
        ax.legend(fontsize=8, ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def graph_figure(neighbors: list[list[int]], dead: list[int], path: str | Path, title: str) -> Path:
    """The neighbour graph: agents on a circle, an arrow ``s -> i`` for every ``s`` in
    ``N_i`` (``i`` listens to ``s``), dead agents and their arcs greyed out."""
    m = len(neighbors)
    angle = np.pi / 2 - 2 * np.pi * np.arange(m) / m
    pos = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    fig, ax = plt.subplots(figsize=(5, 5), constrained_layout=True)
    for i in range(1, m + 1):
        for s in neighbors[i - 1]:
            if s == i:
                continue
            gone = s in dead or i in dead
            ax.annotate(
                "",
                xy=pos[i - 1],
                xytext=pos[s - 1],
                arrowprops={
                    "arrowstyle": "-|>",
                    "color": "0.8" if gone else "tab:blue",
                    "lw": 1.2,
                    "shrinkA": 14,
                    "shrinkB": 14,
                    "connectionstyle": "arc3,rad=0.12",
                },
            )
    for i in range(1, m + 1):
        down = i in dead
        ax.scatter(*pos[i - 1], s=700, color="0.85" if down else "tab:green", zorder=3)
        ax.text(*pos[i - 1], str(i), ha="center", va="center", fontsize=11, zorder=4)
        if down:
            ax.text(pos[i - 1, 0], pos[i - 1, 1] - 0.2, "dead", ha="center", color="tab:red")
    ax.set_xlim(-1.4, 1.4)
    ax.set_ylim(-1.4, 1.4)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title(f"{title}\n(arrow s -> i: agent i listens to s)", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
