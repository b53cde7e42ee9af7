"""Running swarms on this machine, by name: how a later command finds a swarm's endpoints.

``hobs swarm up`` writes ``<dir>/<swarm>.json`` (endpoints, pids, run directory) and removes
it when the swarm stops; ``<dir>`` is ``$HOBS_RUNTIME_DIR``, else ``$XDG_RUNTIME_DIR/hobs``,
else ``/tmp/hobs-<uid>``. An entry whose launcher is no longer alive is ignored.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def directory() -> Path:
    base = os.environ.get("HOBS_RUNTIME_DIR")
    if base:
        path = Path(base)
    elif os.environ.get("XDG_RUNTIME_DIR"):
        path = Path(os.environ["XDG_RUNTIME_DIR"]) / "hobs"
    else:
        path = Path(f"/tmp/hobs-{os.getuid()}")
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def register(swarm: str, entry: dict[str, Any]) -> Path:
    path = directory() / f"{swarm}.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(entry, indent=1))
    tmp.replace(path)
    return path


def unregister(swarm: str, pid: int | None = None) -> None:
    path = directory() / f"{swarm}.json"
    entry = _read(path)
    if entry is not None and (pid is None or entry.get("pid") == pid):
        path.unlink(missing_ok=True)


def _read(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def lookup(swarm: str) -> dict[str, Any] | None:
    """The entry of a running swarm, or None."""
    entry = _read(directory() / f"{swarm}.json")
    if entry is None or not _alive(int(entry.get("pid", 0))):
        return None
    return entry


def running() -> list[dict[str, Any]]:
    """Every swarm whose launcher is alive."""
    out = []
    for path in sorted(directory().glob("*.json")):
        entry = _read(path)
        if entry is not None and _alive(int(entry.get("pid", 0))):
            out.append(entry)
    return out
