"""The launcher's guardian: a tiny process that outlives the launcher only to end its members.

Each member asks the kernel to SIGTERM it when the launcher dies (``PR_SET_PDEATHSIG``), but
a stopped (SIGSTOP) member cannot act on a signal until it is continued, so a frozen member
would outlive a launcher killed with -9. The guardian holds the read end of a pipe whose
write end only the launcher has; the launcher tells it, one line each, which pids are its
members (``add PID START``, ``del PID``). When the pipe closes without ``done`` (the
launcher died, however), the guardian continues, terminates and, after ``GRACE`` seconds,
kills every member still there, then exits. ``START`` is the process's start time (field 22
of ``/proc/PID/stat``), so that a pid the kernel has since given to another process is never
signalled.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

GRACE = 1.5
"""Seconds between SIGTERM and SIGKILL."""


def start_time(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks since boot, None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def running(pid: int, started: int) -> bool:
    """Whether ``pid`` is still the process that started at ``started`` (and not a zombie)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    fields = stat.rsplit(")", 1)[1].split()
    return fields[0] != "Z" and int(fields[19]) == started


def end_all(members: dict[int, int], grace: float = GRACE) -> None:
    """SIGCONT and SIGTERM every member, SIGKILL whoever is still there after ``grace``."""
    for sig in (signal.SIGCONT, signal.SIGTERM):
        for pid, started in members.items():
            if running(pid, started):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, sig)
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline and any(running(p, s) for p, s in members.items()):
        time.sleep(0.02)
    for pid, started in members.items():
        if running(pid, started):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def main() -> int:
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)  # only the pipe's end tells it the launcher is gone
    members: dict[int, int] = {}
    for line in sys.stdin:
        words = line.split()
        if words == ["done"]:
            return 0
        if len(words) == 3 and words[0] == "add":
            members[int(words[1])] = int(words[2])
        elif len(words) == 2 and words[0] == "del":
            members.pop(int(words[1]), None)
    end_all(members)
    return 0


class Guardian:
    """The launcher's end of the pipe."""

    def __init__(self) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "hobs.deploy.guardian"],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            text=True,
        )

    def _send(self, line: str) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.process.stdin.write(line + "\n")
            self.process.stdin.flush()

    def add(self, pid: int) -> None:
        started = start_time(pid)
        if started is not None:
            self._send(f"add {pid} {started}")

    def remove(self, pid: int) -> None:
        self._send(f"del {pid}")

    def close(self) -> None:
        """The launcher has stopped its members itself: the guardian can go."""
        self._send("done")
        with contextlib.suppress(OSError, ValueError):
            self.process.stdin.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=2.0)


if __name__ == "__main__":
    sys.exit(main())
