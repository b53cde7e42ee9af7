"""A run's design as its processes read it: the config it came from and the computed
matrices, in formats that execute nothing.

The launcher copies the config into the run directory (``config.toml``) and writes the
slow part of the design (gains, samplings, exponentials) to ``design.npz`` (``numpy.savez``
of plain arrays; ``numpy.load`` refuses object arrays). A process rebuilds the design from
the two: the same numbers to the bit, without importing scipy.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from hobs.core.design import AgentDesign, Computed, Design, build
from hobs.errors import HobsError
from hobs.files import write_atomic

CONFIG = "config.toml"
DESIGN = "design.npz"
_AGENT_ARRAYS = ("C", "L", "Abar", "Cbar", "K", "poles", "Phi", "Gamma", "Q", "P", "w0", "xhat0")
_MATRICES = ("Ad", "bd", "expA_tau", "expA_rest")


def write(design: Design, config_text: str, run: Path) -> Path:
    """``RUN/config.toml`` (``config_text``) and ``RUN/design.npz``; returns the latter."""
    arrays: dict[str, np.ndarray] = {name: getattr(design, name) for name in _MATRICES}
    for a in design.agents:
        for name in _AGENT_ARRAYS:
            arrays[f"agent{a.id}.{name}"] = getattr(a, name)
        arrays[f"agent{a.id}.K_source"] = np.array(a.K_source)
    arrays["m"] = np.array(design.m)
    arrays["duration"] = np.array(design.duration)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_atomic(run / CONFIG, config_text)
    write_atomic(run / DESIGN, buffer.getvalue())
    return run / DESIGN


def read(run: Path, duration: float | None = None) -> Design:
    """The design of the run in ``run``, lasting ``duration`` (default: as long as the
    launcher's run). Raises ``HobsError`` naming the file that is unreadable."""
    from hobs import config as config_module

    cfg = config_module.load(run / CONFIG)
    path = run / DESIGN
    try:
        with np.load(path) as f:  # plain arrays only: numpy refuses objects by default
            m = int(f["m"])
            agents = tuple(
                AgentDesign(
                    id=i,
                    K_source=str(f[f"agent{i}.K_source"]),
                    **{name: f[f"agent{i}.{name}"] for name in _AGENT_ARRAYS},
                )
                for i in range(1, m + 1)
            )
            computed = Computed(agents, *(f[name] for name in _MATRICES))
            launched = float(f["duration"])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise HobsError(f"{path}: not a readable design ({type(exc).__name__}: {exc})") from None
    return build(cfg, computed).replace(duration=launched if duration is None else duration)
