"""Run directories: a new one for every run, and never one that holds a previous run.

Without ``--out``, ``hobs swarm up`` and ``hobs simulate --plot`` write to a new directory
``runs/NAME/<YYYYmmdd-HHMMSS>/`` (``-2``, ``-3``, ... after it when two runs start in the
same second), and ``runs/NAME/latest`` links to the newest. With ``--out DIR``, a ``DIR``
that holds a previous run (its recording, summary or trajectory) is refused unless
``--force``; a directory with only credentials in it (``hobs creds init``) is not a run.
A directory in use (a running swarm's, or one ``hobs simulate`` is writing) is refused,
``--force`` or not: the process using it holds the lock ``DIR/.lock`` for as long as it
lives (``hobs.files.hold``), which names it. A command that reads a run takes
``runs/NAME`` for its ``latest``.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
from pathlib import Path

from hobs.errors import HobsError
from hobs.files import Locked, hold

ROOT = Path("runs")
LATEST = "latest"
RECORDED = ("recording.db", "summary.json", "trajectory.npz")
"""What makes a directory a run's: replacing one loses a result."""
LOCK = ".lock"
"""The lock a run directory's user holds (``take``)."""


def previous_run(path: Path) -> list[str]:
    """The files in ``path`` that belong to a run (none: it may be written)."""
    return [name for name in RECORDED if (path / name).exists()]


def take(path: str | Path, user: str, swarm: str | None = None, flag: str = "--out") -> None:
    """Hold the lock of the run directory ``path`` (which exists) for as long as this process
    lives, as ``user`` (``the swarm 'paper'``; ``swarm``: its name, for the hint how to end
    it). Raises ``HobsError`` naming ``flag`` if another process holds it."""
    path = Path(path)
    note = {"user": user, "swarm": swarm, "pid": os.getpid(), "host": socket.gethostname()}
    try:
        os.chmod(path, 0o700)  # a directory given with --out may have been made open
        hold(path / LOCK, note)
    except Locked as exc:
        raise HobsError(f"{flag}: {in_use(path, exc.note)}") from None
    except OSError as exc:
        raise HobsError(f"{flag}: cannot write the run directory {path}: {exc.strerror}") from None


def in_use(path: Path, note: dict[str, object]) -> str:
    """The refusal of a run directory whose lock another process holds."""
    user = note.get("user") or "another process"
    pid = f" (pid {note['pid']})" if note.get("pid") else ""
    swarm = note.get("swarm")
    end = f", or end it first: hobs swarm down {swarm}" if swarm else ", or wait until it ends"
    return (
        f"{path} is in use by {user}{pid}: a directory in use is never replaced, --force or "
        f"not; give another directory{end}"
    )


def refuse_previous(
    path: str | Path, force: bool, flag: str = "--out", user: str = "hobs", swarm: str | None = None
) -> None:
    """Raise (``HobsError`` naming ``flag``) if ``path`` is in use by another process
    (``take``: then this one holds it), or holds a previous run and not ``force``; creates
    nothing but the lock of a directory that exists."""
    if Path(path).is_dir():
        take(path, user, swarm, flag)
    there = previous_run(Path(path))
    if there and not force:
        raise HobsError(
            f"{flag}: {path} holds a previous run ({', '.join(there)}); give another "
            "directory, or --force to replace it"
        )


def claim(
    path: str | Path,
    force: bool,
    flag: str = "--out",
    user: str = "hobs",
    swarm: str | None = None,
) -> Path:
    """``path``, created and held (``take``) by this process as ``user``, unless another
    process uses it, or it holds a previous run and not ``force``."""
    path = Path(path)
    refuse_previous(path, force, flag, user, swarm)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HobsError(f"{flag}: cannot make {path}: {exc.strerror}") from None
    take(path, user, swarm, flag)
    return path


def new(name: str, root: Path = ROOT, user: str = "hobs", swarm: str | None = None) -> Path:
    """A new ``root/name/<timestamp>`` directory, created and held (``take``) by this
    process as ``user``, and ``root/name/latest`` pointing at it."""
    base = root / name
    stamp = time.strftime("%Y%m%d-%H%M%S")
    try:
        base.mkdir(parents=True, exist_ok=True)
        for n in range(1, 1000):
            path = base / (stamp if n == 1 else f"{stamp}-{n}")
            try:
                path.mkdir()
                break
            except FileExistsError:
                continue
        else:
            raise HobsError(f"{base}: a thousand runs started within one second")
        link = base / f".{LATEST}.{os.getpid()}"
        with contextlib.suppress(FileNotFoundError):
            link.unlink()
        link.symlink_to(path.name)
        os.replace(link, base / LATEST)
    except OSError as exc:
        raise HobsError(f"cannot make a run directory in {base}: {exc.strerror}") from None
    take(path, user, swarm)
    return path


def resolve(path: str | Path) -> Path:
    """``path``, or its ``latest`` run when it is a directory of runs."""
    path = Path(path)
    if not previous_run(path) and (path / LATEST).is_dir():
        return (path / LATEST).resolve()
    return path
