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
from matplotlib.figure import Figure

TINY = 1e-17
FLOOR = 1e-11
"""Where double-precision rounding stops the error's decay: the examples' errors level off
between 1e-12 and 5e-12, so bounds are drawn no lower than this (below it they would look
violated by rounding, which no bound covers)."""
BOUND_STYLES = [
    {"ls": "--", "color": "tab:orange", "lw": 1.3},
    {"ls": ":", "color": "tab:green", "lw": 1.8},
]
OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0}
"""Legends to the right of the axes, where they cover neither data nor marks."""
LINESTYLES = ["-", "--", "-.", ":"]
MARKERS = ["o", "s", "^", "v", "D", "P", "X", "*"]
COINCIDE = 0.003
"""Curves closer than this fraction of the axes' height (about a pixel) at every point hide one another."""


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
    """``draw_paper`` saved to ``path``."""
    fig = draw_paper(t, x, xhat, event_t, event_error, bounds, title, agent, component, marks or [])
    return save(fig, path)


def save(fig: Figure, path: str | Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def draw_paper(
    t: np.ndarray,
    x: np.ndarray,
    xhat: np.ndarray,
    event_t: np.ndarray,
    event_error: np.ndarray,
    bounds: list[tuple[str, np.ndarray]],
    title: str,
    agent: int = 1,
    component: int = 3,
    marks: list[tuple[float, str]] | None = None,
) -> Figure:
    """Panels (a) ``x_agent^(c)`` and ``x^(c)``, (b) their difference, (c) ``|x_agent - x|_2`` (log).

    Panel (c) overlays ``bounds``: ``(label, values at t)`` curves such as Theorem 1's envelope
    and the certified bound, drawn no lower than the rounding floor ``FLOOR``. ``marks`` are
    ``(time, label)`` pairs drawn as vertical lines (faults, graph changes), labelled above
    panel (a).
    """
    c = min(component, x.shape[1]) - 1
    a = agent - 1
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True, constrained_layout=True)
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
    ax.legend(**OUTSIDE)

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
        ax.semilogy(t, np.maximum(values, FLOOR), label=label, **style)
    finite = err[np.isfinite(err)]
    low = max(float(np.min(np.maximum(finite, TINY))) / 10 if finite.size else TINY, TINY)
    tops = [float(np.max(finite))] if finite.size else [1.0]
    tops += [float(np.nanmax(v)) for _, v in bounds if np.isfinite(v).any()]
    high = max(tops) * 10
    ax.set_ylim(low, high)
    if low < FLOOR:
        ax.axhline(
            FLOOR, color="0.6", lw=0.8, label=f"rounding floor {FLOOR:.0e}\n(bounds drawn no lower)"
        )
    ax.set_ylabel("$|x_i - x|_2$")
    ax.set_xlabel("time t (s)")
    ax.set_title(f"(c) norm of agent {agent}'s estimation error")
    ax.legend(fontsize=8, **OUTSIDE)
    for ax in axes:
        ax.grid(True, alpha=0.3)
        draw_marks(ax, marks or [], labelled=ax is axes[0])
    return fig


def short_label(mark: str) -> str:
    """``kill: kill agent/2 (pid 812)`` -> ``kill 2``; ``graph: remove agent 2`` -> ``graph -2``;
    ``topology: topology remove 3: accepted: ...`` -> ``topology remove 3``."""
    kind, _, detail = mark.partition(": ")
    if not detail:
        return re.sub(r"agent/(\d+)", r"agent \1", mark).replace("/0", "")
    if kind == "topology":  # the command; its answer is in the summary
        command, _, answer = detail.partition(": ")
        return command + (" (refused)" if answer.startswith("refused") else "")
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
MERGE = 0.015
"""Marks closer than this fraction of the time axis share one label."""


def mark_kind(mark: str) -> str:
    return "graph" if mark.startswith("graph:") else "fault" if ": " in mark else "member"


def draw_marks(ax: Any, marks: list[tuple[float, str]], labelled: bool = True) -> None:
    """Faults (solid), graph changes (dashed) and membership changes (dotted) as vertical
    lines; with ``labelled``, their labels stand above the axes (on a top axis), clear of
    the data and of the legend, and marks closer than ``MERGE`` share one."""
    for when, mark in marks:
        ax.axvline(when, lw=0.8, alpha=0.7, **MARK_STYLE[mark_kind(mark)])
    if not labelled or not marks:
        return
    lo, hi = ax.get_xlim()
    groups: list[list[tuple[float, str]]] = []
    for when, mark in sorted(marks):
        if groups and when - groups[-1][0][0] < MERGE * (hi - lo):
            groups[-1].append((when, mark))
        else:
            groups.append([(when, mark)])
    top = ax.secondary_xaxis("top")
    top.set_xticks(
        [g[0][0] for g in groups], [", ".join(short_label(m) for _, m in g) for g in groups]
    )
    top.tick_params(labelsize=7, labelrotation=90, length=3, pad=1)
    for text, g in zip(top.get_xticklabels(), groups, strict=True):
        kinds = {mark_kind(m) for _, m in g}
        text.set_color(MARK_STYLE[kinds.pop()]["color"] if len(kinds) == 1 else "black")


def agents_figure(
    event_t: np.ndarray,
    per_agent: dict[str, list[float]],
    path: Path,
    title: str,
    marks: list[tuple[float, str]] | None = None,
) -> Path:
    """``draw_agents`` saved to ``path``."""
    return save(draw_agents(event_t, per_agent, title, marks or []), path)


def draw_agents(
    event_t: np.ndarray,
    per_agent: dict[str, list[float]],
    title: str,
    marks: list[tuple[float, str]] | None = None,
) -> Figure:
    """``max`` error of every agent at the event times, log scale.

    Every agent has its own colour, line style and hollow marker, and the ones drawn first
    are wider, so an agent whose curve another covers still shows around it; agents whose
    curves coincide are named in the legend's title.
    """
    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    count = len(per_agent)
    curves = {}
    for i, (label, errors) in enumerate(per_agent.items()):
        e = np.array([math.nan if v is None else v for v in errors], dtype=float)
        curves[label] = np.maximum(e, TINY)
        wide = 1 - i / max(count - 1, 1)
        ax.semilogy(
            event_t,
            curves[label],
            ls=LINESTYLES[i % len(LINESTYLES)],
            marker=MARKERS[i % len(MARKERS)],
            mfc="none",
            ms=4 + 4 * wide,
            lw=1 + 1.6 * wide,
            label=f"agent {label}",
        )
    draw_marks(ax, marks or [])
    ax.set_xlabel("event time $t_j$ (s)")
    ax.set_ylabel("$|x_i(t_j) - x(t_j)|_2$")
    ax.set_title(f"{title}: every agent's error at the event times")
    ax.grid(True, alpha=0.3)
    if count <= 12:
        same = coinciding(ax, event_t, curves)
        note = "; ".join(f"agents {_and(g)} coincide" for g in same)
        ax.legend(fontsize=8, title=note or None, title_fontsize=7, **OUTSIDE)
    return fig


def coinciding(ax: Any, t: np.ndarray, curves: dict[str, np.ndarray]) -> list[list[str]]:
    """Groups of curves within ``COINCIDE`` of the axes' height of each other at every point."""

    ax.get_ylim()  # settles the autoscaled limits the heights are taken against

    def height(y: np.ndarray) -> np.ndarray:
        points = ax.transScale.transform(np.column_stack([t, y]))
        return ax.transLimits.transform(points)[:, 1]

    y = {label: height(v) for label, v in curves.items()}
    groups: list[list[str]] = []
    for label in curves:
        for g in groups:
            d = np.abs(y[label] - y[g[0]])
            if np.isfinite(d).any() and np.nanmax(d) < COINCIDE:
                g.append(label)
                break
        else:
            groups.append([label])
    return [g for g in groups if len(g) > 1]


def _and(labels: list[str]) -> str:
    return labels[0] if len(labels) == 1 else ", ".join(labels[:-1]) + " and " + labels[-1]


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
    return save(fig, path)
