"""Files written whole: a reader sees the old content or the new, never a torn file."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Replace ``path`` with ``data`` (text as UTF-8): written to a temporary file in the same
    directory, flushed and fsynced, then renamed over ``path``. On an ``OSError`` (a full
    disk) the temporary file is removed and the error raised; ``path`` is left untouched."""
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable
        dirfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dirfd)
        finally:
            os.close(dirfd)


def keep_earlier(path: Path) -> None:
    """Before ``path`` is written anew by another process: move what is there aside, to the
    first free ``NAME.1.json``, ``NAME.2.json``, ... (for ``NAME.json``; ``versions`` lists
    them). A member's final status is kept so when the member is started again."""
    if not path.exists():
        return
    stem, suffix = path.name.rsplit(".", 1)
    n = 1
    while (path.parent / f"{stem}.{n}.{suffix}").exists():
        n += 1
    path.replace(path.parent / f"{stem}.{n}.{suffix}")


def versions(path: Path) -> list[Path]:
    """``path``'s versions ``keep_earlier`` kept, the earliest first, then ``path`` itself
    if it is there."""
    stem, suffix = path.name.rsplit(".", 1)
    kept = {}
    for p in path.parent.glob(f"{stem}.*.{suffix}"):
        number = p.name[len(stem) + 1 : -len(suffix) - 1]
        if number.isascii() and number.isdigit():
            kept[int(number)] = p
    return [kept[n] for n in sorted(kept)] + ([path] if path.exists() else [])


class Locked(Exception):
    """The lock is held by another process; ``note`` is what that process wrote in it (empty
    when it had not yet)."""

    def __init__(self, path: Path, note: dict[str, object]) -> None:
        super().__init__(f"{path} is locked by another process")
        self.path = path
        self.note = note


_HELD: dict[Path, int] = {}
"""The locks this process holds, by path, with their open descriptors (closing one would
release it)."""


def hold(path: str | Path, note: dict[str, object]) -> None:
    """Take the exclusive lock of ``path`` (created 0600) for as long as this process lives,
    and write ``note`` (JSON) in it for whoever is refused. Raises ``Locked`` with the
    holder's note if another process holds it, ``OSError`` if it cannot be made.

    An ``flock``: atomic, released by the kernel when the holder dies however it dies
    (``kill -9`` too), and never inherited by a program it starts (descriptors are closed
    on exec), so a stale lock cannot outlive its holder."""
    import fcntl
    import json

    path = Path(path).absolute()
    if path in _HELD:
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            text = os.pread(fd, 4096, 0).decode(errors="replace")
        finally:
            os.close(fd)
        try:
            found = json.loads(text)
        except ValueError:
            found = {}
        raise Locked(path, found if isinstance(found, dict) else {}) from None
    except BaseException:
        os.close(fd)
        raise
    payload = json.dumps(note).encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, payload, 0)
    _HELD[path] = fd


def release(path: str | Path) -> None:
    """Give up a lock ``hold`` took (nothing if this process does not hold it)."""
    fd = _HELD.pop(Path(path).absolute(), None)
    if fd is not None:
        os.close(fd)


def release_all() -> None:
    """Give up every lock this process holds."""
    for path in list(_HELD):
        release(path)
