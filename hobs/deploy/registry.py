"""Running swarms on this machine, by name: how a later command finds a swarm's endpoints.

``hobs swarm up`` writes ``<dir>/<swarm>.json`` (endpoints, pids, run directory) and removes
it when the swarm stops; ``<dir>`` is ``$HOBS_RUNTIME_DIR``, else ``$XDG_RUNTIME_DIR/hobs``,
else ``/tmp/hobs-<uid>``. An entry whose launcher is no longer alive is ignored.

A name is claimed atomically: ``claim`` holds ``<dir>/<swarm>.lock`` (an ``flock``, see
``hobs.files.hold``) for as long as the launcher lives, so of two ``swarm up`` of one name
started at the same moment exactly one runs, and the other is told which.

The directory is made with mode 0700; one that is not this user's own, or that others
may write to, is refused (another local user who made ``/tmp/hobs-<uid>`` first could
otherwise point every swarm command at endpoints and files of theirs).
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

from hobs.errors import HobsError
from hobs.files import Locked, hold


def directory() -> Path:
    base = os.environ.get("HOBS_RUNTIME_DIR")
    if base:
        path = Path(base)
    elif os.environ.get("XDG_RUNTIME_DIR"):
        path = Path(os.environ["XDG_RUNTIME_DIR"]) / "hobs"
    else:
        path = Path(f"/tmp/hobs-{os.getuid()}")
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    check_private(path)
    return path


def check_private(path: Path) -> None:
    """Refuse a runtime directory that is a symbolic link, not this user's, or writable
    by group or others. Raises ``HobsError`` naming it."""
    st = os.lstat(path)
    fix = "remove it, or set HOBS_RUNTIME_DIR to a directory of your own"
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise HobsError(f"runtime directory {path}: is not a directory but a link or file; {fix}")
    if st.st_uid != os.getuid():
        raise HobsError(
            f"runtime directory {path}: owned by uid {st.st_uid}, not by you (uid "
            f"{os.getuid()}); refusing to use it: {fix}"
        )
    if st.st_mode & 0o022:
        raise HobsError(
            f"runtime directory {path}: writable by {'group' if st.st_mode & 0o020 else 'others'}"
            f" (mode {stat.S_IMODE(st.st_mode):o}); refusing to use it: chmod 700 {path}"
        )


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def claim(swarm: str) -> None:
    """Make this process the only one that runs a swarm named ``swarm`` on this machine,
    for as long as it lives; raises ``HobsError`` naming the launcher that has the name."""
    try:
        hold(directory() / f"{swarm}.lock", {"pid": os.getpid()})
    except Locked as exc:
        pid = exc.note.get("pid")
        entry = _read(directory() / f"{swarm}.json") or {}
        where = (
            f", run directory {entry['run']}"
            if entry.get("pid") == pid and entry.get("run")
            else ""
        )
        by = f" (launcher pid {pid}{where})" if pid else ""
        raise HobsError(
            f"a swarm named {swarm!r} is already running here{by}; give --swarm NAME"
        ) from None
    except OSError as exc:
        raise HobsError(f"runtime directory {directory()}: {exc.strerror}") from None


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
