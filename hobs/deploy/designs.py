"""A run's design as its processes read it: the config it came from and the computed
matrices, in formats that execute nothing.

The launcher copies the config into the run directory (``config.toml``, for people and
for ``hobs report``) and writes the whole design, checked, to ``design.npz``
(``numpy.savez`` of plain arrays and one JSON string for the scalars, the disturbance,
the noise and the graph schedule; ``numpy.load`` refuses object arrays). A process reads
the design back from it: the same numbers to the bit, without parsing the config again or
importing scipy.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from hobs.core import graph as graphs
from hobs.core.design import AgentDesign, Design
from hobs.core.plant import Disturbance, Noise
from hobs.errors import HobsError
from hobs.files import write_atomic

CONFIG = "config.toml"
DESIGN = "design.npz"
_AGENT_ARRAYS = ("C", "L", "Abar", "Cbar", "K", "poles", "Phi", "Gamma", "Q", "P", "w0", "xhat0")
_MATRICES = ("A", "x0", "b", "Ad", "bd", "expA_tau", "expA_rest")


def write(design: Design, config_text: str, run: Path) -> Path:
    """``RUN/config.toml`` (``config_text``) and ``RUN/design.npz``; returns the latter."""
    arrays: dict[str, np.ndarray] = {name: getattr(design, name) for name in _MATRICES}
    for a in design.agents:
        for name in _AGENT_ARRAYS:
            arrays[f"agent{a.id}.{name}"] = getattr(a, name)
        arrays[f"agent{a.id}.K_source"] = np.array(a.K_source)
    arrays["m"] = np.array(design.m)
    arrays["meta"] = np.array(json.dumps(_meta(design)))
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_atomic(run / CONFIG, config_text)
    write_atomic(run / DESIGN, buffer.getvalue())
    return run / DESIGN


def read(run: Path, duration: float | None = None) -> Design:
    """The design of the run in ``run``, lasting ``duration`` (default: as long as the
    launcher's run). Raises ``HobsError`` naming the file that is unreadable."""
    path = run / DESIGN
    try:
        with np.load(path) as f:  # plain arrays only: numpy refuses objects by default
            m = int(f["m"])
            meta = json.loads(str(f["meta"]))
            agents = tuple(
                AgentDesign(
                    id=i,
                    K_source=str(f[f"agent{i}.K_source"]),
                    **{name: f[f"agent{i}.{name}"] for name in _AGENT_ARRAYS},
                )
                for i in range(1, m + 1)
            )
            matrices = {name: f[name] for name in _MATRICES}
        noise = meta["noise"]
        design = Design(
            name=str(meta["name"]),
            disturbance=Disturbance(**meta["disturbance"]),
            noise=None if noise is None else Noise(noise["std"], noise["seed"], noise["outputs"]),
            agents=agents,
            T=float(meta["T"]),
            tau=float(meta["tau"]),
            q=int(meta["q"]),
            h=float(meta["h"]),
            omega=float(meta["omega"]),
            graph=_schedule(meta["graph"]),
            duration=float(meta["duration"] if duration is None else duration),
            rejoin_listen=tuple(float(v) for v in meta["rejoin_listen"]),
            **matrices,
        )
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile) as exc:
        raise HobsError(f"{path}: not a readable design ({type(exc).__name__}: {exc})") from None
    return design


def _meta(design: Design) -> dict[str, Any]:
    """Everything of ``design`` that is not an array, as JSON."""
    d, noise = design.disturbance, design.noise
    return {
        "name": design.name,
        "T": design.T,
        "tau": design.tau,
        "q": design.q,
        "h": design.h,
        "omega": design.omega,
        "duration": design.duration,
        "rejoin_listen": list(design.rejoin_listen),
        "disturbance": {
            "kind": d.kind,
            "amplitude": d.amplitude,
            "frequency": d.frequency,
            "start": d.start,
        },
        "noise": None
        if noise is None
        else {"std": noise.std, "seed": noise.seed, "outputs": noise.outputs},
        "graph": _graph_meta(design.graph),
    }


def _graph_meta(schedule: graphs.GraphSchedule) -> dict[str, Any]:
    if isinstance(schedule, graphs.FixedGraph):
        return {"kind": "fixed", "adjacency": schedule.graph(0).astype(int).tolist()}
    if isinstance(schedule, graphs.PiecewiseGraph):
        return {
            "kind": "piecewise",
            "starts": [schedule.start(v) for v in range(len(schedule._graphs))],
            "adjacencies": [g.astype(int).tolist() for g in schedule._graphs],
        }
    if isinstance(schedule, graphs.RandomGraph):
        return {
            "kind": "random",
            "m": schedule.m,
            "seed": schedule.seed,
            "switch_every": schedule.switch_every,
            "arc_probability": schedule.arc_probability,
        }
    raise TypeError(f"no file format for a {type(schedule).__name__}")


def _schedule(meta: dict[str, Any]) -> graphs.GraphSchedule:
    kind = meta["kind"]
    if kind == "fixed":
        return graphs.FixedGraph(np.array(meta["adjacency"], dtype=bool))
    if kind == "piecewise":
        adjs = [np.array(a, dtype=bool) for a in meta["adjacencies"]]
        return graphs.PiecewiseGraph(meta["starts"], adjs)
    if kind == "random":
        return graphs.RandomGraph(
            int(meta["m"]), int(meta["seed"]), meta["switch_every"], meta["arc_probability"]
        )
    raise ValueError(f"graph schedule of kind {kind!r}")
