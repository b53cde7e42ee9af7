"""A simulation written as a swarm's recording (``RUN/recording.db``, ``hobs.recorder.store``).

The rows are those a lockstep swarm of the same design records: the true state at the
instants the simulator keeps and at every event (the plant's ``plant/truth``), every
agent's estimate ``x_i(t_j)`` at every event (``wall`` NULL: no process sent it), and the
graph versions the topology controller would publish for the design's schedule (reason
``config``), each with its checksum (written by the same ``Store``). There is no membership (no process came or went) and no fault. ``meta`` has
the config's text, ``mode = "simulator"``, the name, the start time and hobs' version.
So ``hobs report``, ``hobs export`` and ``hobs.open_run`` read a simulation as they read a
swarm's run.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path

from hobs import __version__
from hobs.core.design import Design
from hobs.protocol.messages import GraphVersion
from hobs.recorder.store import FILENAME, Store, vector
from hobs.sim.simulator import Trajectory
from hobs.topology.controller import Controller

MODE = "simulator"
"""``meta.mode`` of a simulated recording (a swarm's is ``lockstep`` or ``realtime``)."""

BATCH = 10_000
"""Rows per transaction: well under the store's bound on rows held."""


def rows(design: Design, traj: Trajectory, config_text: str) -> Iterator[tuple[str, tuple]]:
    """``(table, row)`` for every row of the recording of ``traj``, in the store's layout."""
    meta = {
        "config": config_text,
        "mode": MODE,
        "name": design.name,
        "duration": repr(design.duration),
        "started": repr(time.time()),
        "version": __version__,
    }
    for key, value in meta.items():
        yield "meta", (key, value)
    for v in graph_versions(design, float(traj.t[-1]) if traj.t.size else 0.0):
        yield "graph", (v.version, v.at, json.dumps(v.neighbors), json.dumps(v.absent), v.reason)
    h, E = design.h, design.event_samples
    truth = {round(t / h): x for t, x in zip(traj.t, traj.x, strict=True)}
    truth |= {(j + 1) * E: x for j, x in enumerate(traj.event_x)}
    for k in sorted(truth):
        yield "truth", (k, k * h, vector(truth[k]))
    ids = [a.id for a in design.agents]
    for j, xhat in enumerate(traj.event_xhat, start=1):
        for i, x in zip(ids, xhat, strict=True):
            yield "estimates", (j, i, j * design.T, vector(x), None)


def graph_versions(design: Design, until: float) -> list[GraphVersion]:
    """The versions the topology controller publishes for ``design`` up to ``until``, with
    no runtime change: as a swarm records them, one event period at a time."""
    controller = Controller(design, lead=0.0)
    for j in range(int(until // design.T) + 1):
        controller.advance(j * design.T)
    controller.advance(until)
    return controller.versions


def write(design: Design, traj: Trajectory, config_text: str, run: Path) -> Path:
    """Write ``run/recording.db`` for ``traj``, replacing any recording there; returns its
    path. The file appears whole: it is written beside and renamed into place."""
    path = run / FILENAME
    partial = run / f".{FILENAME}.{os.getpid()}"
    for stale in (partial, *_journals(partial)):
        with contextlib.suppress(FileNotFoundError):
            stale.unlink()
    store = Store(partial)
    try:
        for table, row in rows(design, traj, config_text):
            store.add(table, row)
            if len(store) >= BATCH:
                store.flush()
    finally:
        store.close()
    for old in _journals(path):  # an old recording's journal must not apply to this one
        with contextlib.suppress(FileNotFoundError):
            old.unlink()
    os.replace(partial, path)
    return path


def _journals(db: Path) -> tuple[Path, Path]:
    return db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")
