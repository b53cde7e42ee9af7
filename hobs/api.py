"""The Python API: ``hobs.load``, ``hobs.design``, ``hobs.simulate``, ``hobs.open_run``.

```python
import hobs

design = hobs.design("examples/paper.toml")   # a config file, a dict, or a StateSpace
run = hobs.simulate(design, duration=10)      # the exact reference simulation
print(run.summary["final_relative_error"])
frame = run.to_pandas()                       # one row per event and agent (pandas)
same = hobs.open_run("runs/paper/latest")     # a swarm's recording, or a simulation's output
truth = same.tables()["truth"]                # the recording's tables, as hobs export writes
```

A ``Run`` is the same object whichever made it: the design, the summary (the dict
``hobs simulate --json`` and ``hobs report --json`` print) and the trajectory (numpy
arrays; a recording's agents missing at an event are NaN there).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hobs.errors import ConfigError, HobsError

if TYPE_CHECKING:
    import pandas

    from hobs.config import Config
    from hobs.core.design import Design
    from hobs.sim.simulator import Trajectory


def load(source: str | Path | Mapping[str, Any], **overrides: object) -> Config:
    """A validated config from a TOML file or a dict of the same tables (``ConfigError``
    names the field); ``overrides`` replace fields of top-level tables, as in
    ``load(path, run={"duration": 5})``."""
    from hobs import config

    if isinstance(source, Mapping):
        data = {"name": "swarm", **source}
        for table, fields in overrides.items():
            data[table] = {**data.get(table, {}), **fields} if isinstance(fields, dict) else fields
        return _faults_checked(config.parse(data))
    return _faults_checked(config.load(source, **overrides))


def _faults_checked(cfg: Config) -> Config:
    """``cfg``, once its ``[[faults]]`` name members it has (as ``hobs swarm up`` and every
    command check them): a fault on agent 9 of 3 fails here, not when a swarm starts."""
    from hobs.deploy.faults import from_config

    from_config(cfg)
    return cfg


def design(
    source: str | Path | Mapping[str, Any] | Config | Any,
    outputs: Sequence[Any] | None = None,
    **tables: Any,
) -> Design:
    """Every agent's design (``L_i``, ``Abar_i``, ``K_i``, ...) and the paper's constants'
    inputs, from a config file, a dict, a ``Config``, or a ``control.StateSpace`` (from
    python-control; its ``A``) with the agents' output matrices ``outputs`` (``C_i``) and
    the other tables as keywords: ``design(sys, [C1, C2], observer={"T": 1, "tau": 0.5,
    "q": 45}, graph={"neighbors": [[1, 2], [1, 2]]}, system={"x0": [...]})``."""
    from hobs.config import Config
    from hobs.core.design import Design, build

    if isinstance(source, Design):
        return source
    if isinstance(source, Config):
        return build(_faults_checked(source))
    if hasattr(source, "A") and not isinstance(source, (str, Path, Mapping)):
        if outputs is None:
            raise ConfigError("outputs", "a state-space model needs the agents' C_i")
        system = {"A": np.asarray(source.A, dtype=float).tolist(), **tables.pop("system", {})}
        agents = [{"C": np.atleast_2d(np.asarray(c, dtype=float)).tolist()} for c in outputs]
        data = {"system": system, "agents": agents, **tables}
        return build(load(data))
    if outputs is not None:
        raise ConfigError("outputs", "given only with a state-space model")
    return build(load(source, **tables))


@dataclass(frozen=True)
class Run:
    """A finished run, simulated or recorded (see the module)."""

    design: Design
    summary: dict[str, Any]
    trajectory: Trajectory
    path: Path | None = None
    """The run directory it was read from (None: made in this process)."""

    @property
    def source(self) -> str:
        """``"simulator"`` or ``"swarm"``."""
        return str(self.summary.get("source", "simulator"))

    def errors(self) -> np.ndarray:
        """``|xhat_i(t_j) - x(t_j)| / |x(t_j)|``, shape (events, agents)."""
        traj = self.trajectory
        err = np.linalg.norm(traj.event_xhat - traj.event_x[:, None, :], axis=2)
        return err / np.linalg.norm(traj.event_x, axis=1)[:, None]

    def to_pandas(self) -> pandas.DataFrame:
        """One row per event and agent: ``t``, ``agent``, the relative error, and the
        estimate and the true state, one column per component (``xhat1``, ``x1``, ...)."""
        try:
            import pandas
        except ImportError:
            raise HobsError("to_pandas needs pandas: pip install 'hobs[data]'") from None
        traj = self.trajectory
        events, m, n = traj.event_xhat.shape
        rel = self.errors()
        frame = {
            "t": np.repeat(traj.event_t, m),
            "agent": np.tile(np.arange(1, m + 1), events),
            "relative_error": rel.reshape(-1),
        }
        for c in range(n):
            frame[f"xhat{c + 1}"] = traj.event_xhat[:, :, c].reshape(-1)
        for c in range(n):
            frame[f"x{c + 1}"] = np.repeat(traj.event_x[:, c], m)
        return pandas.DataFrame(frame)

    def tables(self) -> dict[str, pandas.DataFrame]:
        """The recording's tables as ``hobs export`` writes them, one DataFrame each:
        ``meta``, ``truth``, ``estimates``, ``graph``, ``membership``, ``faults`` and
        ``errors`` (``j``, ``t``, ``agent``, ``error``, ``relative``), vectors as float
        columns ``x1 .. xn``. A run made in this process is recorded first, as ``hobs
        simulate --out`` records it (its ``meta`` has no config text)."""
        try:
            import pandas
        except ImportError:
            raise HobsError("tables needs pandas: pip install 'hobs[data]'") from None
        import tempfile

        from hobs.recorder.store import Recording
        from hobs.report import export
        from hobs.sim import recording

        if self.path is not None:
            found = export.tables(self.design, Recording(self.path))
        else:
            with tempfile.TemporaryDirectory(prefix="hobs-run-") as tmp:
                recording.write(self.design, self.trajectory, "", Path(tmp))
                found = export.tables(self.design, Recording(tmp))
        dtypes = {"int": "int64", "float": "float64", "text": object}
        return {
            t.name: pandas.DataFrame(
                {c: pandas.Series(v, dtype=dtypes[t.kinds[c]]) for c, v in t.columns.items()}
            )
            for t in found
        }


def simulate(source: Design | str | Path | Mapping[str, Any], duration: float | None = None) -> Run:
    """The exact reference simulation of a design (or of what ``design`` accepts). The
    simulator runs no scripted faults: a config's ``[[faults]]`` are named in the
    summary's ``warnings`` (``faults_not_simulated``)."""
    from hobs.config import Config
    from hobs.core import theory
    from hobs.core.design import Design, build
    from hobs.deploy import faults
    from hobs.report.runs import run_summary
    from hobs.sim.simulator import simulate as run_simulation

    unsimulated: list[dict[str, Any]] = []
    if isinstance(source, Design):
        d = source
    else:
        cfg = source if isinstance(source, Config) else load(source)
        unsimulated = faults.not_simulated(faults.from_config(cfg))  # also checks them
        d = build(cfg)
    if duration is not None:
        d = d.replace(duration=_checked_duration(duration, d))
    traj = run_simulation(d)
    summary = run_summary(d, theory.analyze(d), traj, source="simulator", warnings=unsimulated)
    return Run(d, summary, traj)


def _checked_duration(duration: object, d: Design) -> float:
    """``duration`` as ``hobs simulate --duration`` takes it, or ``ConfigError`` naming it."""
    import math

    from hobs.core.design import check_duration

    if isinstance(duration, bool) or not isinstance(duration, int | float):
        raise ConfigError("duration", f"must be a number of seconds; it is {duration!r}")
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError("duration", f"must be a finite number of seconds > 0; it is {duration!r}")
    check_duration(float(duration), d.T, d.h, "duration")
    return float(duration)


def open_run(path: str | Path) -> Run:
    """A run directory, a swarm's or one ``hobs simulate --out`` wrote (both have
    ``recording.db``; a simulation's trajectory is read from its ``trajectory.npz``);
    ``runs/NAME`` is its latest run. Every row of the recording is checked against its
    checksum (``RecordingError`` naming the table and the row); one without checksums is
    read, with an ``unverified`` warning in the summary."""
    from hobs import rundir
    from hobs.core import theory
    from hobs.recorder.store import Recording
    from hobs.report.runs import (
        from_recording,
        load_run_design,
        read_summary,
        run_summary,
        source_of,
    )
    from hobs.report.warnings import unverified
    from hobs.sim.simulator import Trajectory

    run = rundir.resolve(path)
    simulated = (run / "trajectory.npz").exists()
    if (run / "recording.db").exists():
        d = load_run_design(run)
        rec = Recording(run)
        # a simulation's own trajectory has the local observers too
        traj = Trajectory.load(run / "trajectory.npz") if simulated else from_recording(d, rec)
        summary = read_summary(run)
        if not summary:
            summary = run_summary(d, theory.analyze(d), traj, source=source_of(rec))
        said = [w for w in unverified(rec) if w not in summary.get("warnings", [])]
        if said:  # an older hobs's recording: its summary.json does not say so
            summary = {**summary, "warnings": [*summary.get("warnings", []), *said]}
        return Run(d, summary, traj, run)
    if simulated:
        d = load_run_design(run)
        traj = Trajectory.load(run / "trajectory.npz")
        return Run(d, read_summary(run), traj, run)
    raise HobsError(f"{run}: neither recording.db nor trajectory.npz here (is it a run directory?)")
