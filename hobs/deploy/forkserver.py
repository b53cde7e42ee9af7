"""A fork server: members of a swarm on this machine forked from one process that has
already imported what they run, instead of each starting Python and importing it again.

Started as ``python -m hobs.deploy.forkserver``, the server imports numpy, zenoh-python,
asyncio and hobs's member modules (one thread, no session, no event loop: safe to fork),
says ``ready``, and then serves one JSON line per request on its stdin:

- ``{"argv": [...], "log": PATH, "append": BOOL}``: fork; the child starts a session of
  its own, writes to ``PATH``, and runs ``hobs ARGV`` as ``python -m hobs ARGV`` would
  (the same exit status, the same interpreter shutdown). The server answers
  ``{"pid": PID}``.
- when a child exits, the server says ``{"exited": PID, "code": CODE}`` (negative: the
  signal that ended it, as ``asyncio`` reports it).

Each member then costs its own work only: importing took 0.36 s of CPU a member, 12 s for
a swarm of 30 agents on two cores; and the pages of what was imported are shared by every
member (copy on write). The server dies with the launcher (``PR_SET_PDEATHSIG``) and its
members with it; when its stdin closes it exits. Members on other hosts, in other network
namespaces or over ssh are started as before (``ProcessSpawner``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import selectors
import shlex
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

log = logging.getLogger("hobs")
PRELOADED = (
    "setproctitle",
    "hobs.cli",
    "hobs.cli.process_cmds",
    "hobs.deploy.member",
    "hobs.agent.process",
    "hobs.plant.process",
    "hobs.topology.process",
    "hobs.router.process",
)
"""What the server imports for its members; the recorder's storage and live view, which
only the recorder uses, are left to it (every page here is resident in every member)."""
READY_TIMEOUT = 20.0
"""Seconds the launcher waits for the server to have imported everything."""


# -- the server -----------------------------------------------------------------------
def _reply(fd: int, message: dict[str, Any]) -> None:
    os.write(fd, (json.dumps(message) + "\n").encode())


def _reap(fd: int) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        _reply(fd, {"exited": pid, "code": os.waitstatus_to_exitcode(status)})


def _become(request: dict[str, Any], closing: list[int]) -> int:
    """In the child: the member ``request`` names, run to its end; its exit status."""
    import setproctitle

    from hobs.cli import main
    from hobs.deploy import member

    for fd in closing:
        os.close(fd)
    signal.set_wakeup_fd(-1)
    for sig in (signal.SIGCHLD, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    os.setsid()
    flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if request["append"] else os.O_TRUNC)
    output = os.open(request["log"], flags, 0o644)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(output, 1)
    os.dup2(output, 2)
    os.close(null)
    os.close(output)
    member.FORK_SERVER = os.getppid()
    sys.argv = ["hobs", *request["argv"]]
    setproctitle.setproctitle(shlex.join([sys.executable, "-m", "hobs", *request["argv"]]))
    return main()


def serve() -> int:
    """The server's loop; in a forked child, returns the member's exit status instead."""
    import importlib

    from hobs.cli import ONE_THREAD  # imports no numpy: the variables still take effect

    for name in ONE_THREAD:
        os.environ.setdefault(name, "1")

    for name in PRELOADED:
        importlib.import_module(name)
    from hobs.deploy import member

    member.die_with_parent(os.getppid())
    for sig in (signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)  # the launcher ends it, by closing its stdin
    replies = os.dup(1)
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    pending = b""
    _reply(replies, {"ready": os.getpid()})
    with selectors.DefaultSelector() as selector:
        selector.register(0, selectors.EVENT_READ)
        selector.register(wake_r, selectors.EVENT_READ)
        while True:
            for key, _ in selector.select():
                if key.fd == wake_r:
                    with contextlib.suppress(BlockingIOError):
                        os.read(wake_r, 4096)
                    _reap(replies)
                    continue
                chunk = os.read(0, 65536)
                if not chunk:
                    return 0
                *lines, pending = (pending + chunk).split(b"\n")
                for line in lines:
                    pid = os.fork()
                    if pid == 0:
                        selector.close()
                        return _become(json.loads(line), [replies, wake_r, wake_w])
                    _reply(replies, {"pid": pid})
            _reap(replies)


# -- the launcher's end ---------------------------------------------------------------
class Forked:
    """A member forked by the server, as ``swarm.Child`` holds it."""

    def __init__(self, pid: int, loop: asyncio.AbstractEventLoop) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self.done = loop.create_future()

    async def wait(self) -> int:
        return await asyncio.shield(self.done)

    def exited(self, code: int) -> None:
        if self.returncode is None:
            self.returncode = code
            self.done.set_result(code)


class ForkServer:
    """The launcher's end: starts the server at once (it imports while the launcher lays
    out the run), asks it for members, and learns of their exits from a reader thread."""

    def __init__(self, log: Path) -> None:
        self.loop = asyncio.get_running_loop()
        self.log = log
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "wb") as logf:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "hobs.deploy.forkserver"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=logf,
                start_new_session=True,
            )
        self.ready = self.loop.create_future()
        self.children: dict[int, Forked] = {}
        self.started: asyncio.Queue[Forked | None] = asyncio.Queue()
        self.lost: str | None = None
        self.closing = False
        threading.Thread(target=self._read, name="fork-server", daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            try:
                reply = json.loads(line)
            except ValueError:
                continue
            self.loop.call_soon_threadsafe(self._on, reply)
        code = self.process.wait()
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody is waiting
            self.loop.call_soon_threadsafe(self._on, {"ended": code})

    def _on(self, reply: dict[str, Any]) -> None:
        if "ready" in reply and not self.ready.done():
            self.ready.set_result(None)
        elif "pid" in reply:
            child = self.children[reply["pid"]] = Forked(reply["pid"], self.loop)
            self.started.put_nowait(child)
        elif "exited" in reply:
            child = self.children.pop(reply["exited"], None)
            if child is not None:
                child.exited(reply["code"])
        elif "ended" in reply:
            try:
                lines = self.log.read_text(errors="replace").strip().splitlines()
            except OSError:  # the run directory is gone
                lines = []
            said = f": {lines[-1]}" if lines else ""
            self.lost = f"it ended with status {reply['ended']}{said}"
            if not self.closing:
                log.warning(
                    "the fork server %s: its members end with it (its log: %s)",
                    self.lost.removeprefix("it "),
                    self.log,
                )
            if not self.ready.done():
                self.ready.set_exception(RuntimeError(self.lost))
            for child in self.children.values():  # they died with it (PR_SET_PDEATHSIG)
                child.exited(-signal.SIGTERM)
            self.started.put_nowait(None)

    async def fork(self, argv: list[str], log: Path, append: bool) -> Forked:
        """Member ``hobs ARGV``, its output in ``log``; ``RuntimeError`` if the server
        cannot start it (it failed to start, or has ended)."""
        try:
            await asyncio.wait_for(asyncio.shield(self.ready), READY_TIMEOUT)
        except TimeoutError:
            raise RuntimeError(f"not ready after {READY_TIMEOUT:g} s") from None
        if self.lost is not None:
            raise RuntimeError(self.lost)
        request = {"argv": argv, "log": str(log), "append": append}
        try:
            assert self.process.stdin is not None
            self.process.stdin.write((json.dumps(request) + "\n").encode())
            self.process.stdin.flush()
        except OSError as exc:
            raise RuntimeError(f"cannot reach it: {exc}") from None
        child = await self.started.get()
        if child is None:
            raise RuntimeError(self.lost or "it has ended")
        return child

    def close(self) -> None:
        """Every member has ended: the server can go (it exits when its stdin closes)."""
        self.closing = True
        with contextlib.suppress(OSError):
            if self.process.stdin is not None:
                self.process.stdin.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=2.0)


if __name__ == "__main__":
    sys.exit(serve())
