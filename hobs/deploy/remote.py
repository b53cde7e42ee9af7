"""Members on another machine, started over ssh (a deployment host with ``start = "ssh"``).

The launcher copies what the host's members need into the run directory there
(``workdir/<swarm>``: the config, the design, and the identity of each member it runs,
nothing else of the credentials), starts each member as ``ssh HOST 'exec hobs ROLE ...'``
with a pipe on its stdin, and at the end copies back what they left (the recording when the
recorder ran there, the members' last statuses). A member's log is the ssh command's output,
written on the launcher's host as for every other member.

Ending: a member started this way stops itself when its stdin closes (``--until-stdin-
closes``): the launcher closes it to stop the member (SIGTERM's part), and it closes by
itself when the ssh connection or the launcher is gone. The other signals (kill, stop,
cont) go as ``kill -SIG PID`` over a new ssh to the pid the member's shell left in
``RUN/logs/ROLE-ID.pid`` there; if that ssh fails, the local ssh process is ended instead,
which closes the member's stdin.
"""

from __future__ import annotations

import contextlib
import io
import shlex
import signal as signals
import subprocess
import tarfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING

from hobs.errors import HobsError

if TYPE_CHECKING:
    from hobs.deploy.swarm import Running

COPY_TIMEOUT = 30.0
"""Seconds one copy to or from a host may take."""
BASE_OPTIONS = ("-o", "BatchMode=yes", "-o", "ConnectTimeout=5", "-o", "ServerAliveInterval=2")
"""ssh options always given: never ask for a password, and give up on a dead host."""


@dataclass(frozen=True)
class Ssh:
    """How to reach one host: ``ssh OPTIONS TARGET``, hobs's command there, its run
    directory there."""

    target: str
    options: tuple[str, ...] = ()
    hobs: tuple[str, ...] = ("hobs",)
    run_dir: str = "hobs-runs/run"

    def ssh(self, command: str) -> list[str]:
        """The local command line that runs the shell ``command`` on the host."""
        return ["ssh", *BASE_OPTIONS, *self.options, self.target, "--", command]

    def path(self, *parts: str) -> str:
        return str(PurePosixPath(self.run_dir, *parts))

    def member(self, argv: Sequence[str], pidfile: str) -> list[str]:
        """The local command line that runs hobs's ``argv`` there, leaving its pid in
        ``pidfile`` (the shell ``exec``s hobs, so the pid is the member's)."""
        command = f"echo $$ > {shlex.quote(pidfile)} && exec {shlex.join([*self.hobs, *argv])}"
        return self.ssh(command)

    def signal(self, pidfile: str, sig: int) -> subprocess.Popen[bytes]:
        """Send ``sig`` to the member whose pid is in ``pidfile`` (returns the ssh process,
        which the caller reaps)."""
        name = signals.Signals(sig).name.removeprefix("SIG")
        command = f'kill -s {name} "$(cat {shlex.quote(pidfile)})"'
        return subprocess.Popen(
            self.ssh(command),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    def _run(self, command: str, data: bytes | None, what: str) -> bytes:
        try:
            done = subprocess.run(
                self.ssh(command), input=data, capture_output=True, timeout=COPY_TIMEOUT
            )
        except subprocess.TimeoutExpired:
            raise HobsError(f"{self.target}: {what} took more than {COPY_TIMEOUT:g} s") from None
        except FileNotFoundError:
            raise HobsError("ssh is not installed here (a host has start = 'ssh')") from None
        if done.returncode != 0:
            why = done.stderr.decode(errors="replace").strip().splitlines()
            raise HobsError(f"{self.target}: {what} failed: {why[-1] if why else done.returncode}")
        return done.stdout

    def push(self, root: Path, names: Iterable[str]) -> str:
        """Copy ``names`` (files and directories under ``root``) into the run directory
        there, made anew (a previous run's recording there must not come back as this
        one's); returns what ``hobs --version`` says there."""
        buffer = io.BytesIO()
        with tarfile.open(fileobj=buffer, mode="w") as tar:
            for name in names:
                tar.add(root / name, arcname=name)
        run = shlex.quote(self.run_dir)
        program = shlex.quote(self.hobs[0])
        command = (
            f"rm -rf {run} && mkdir -p {run}/logs && tar -x -C {run} -f - && "
            f"{{ command -v {program} >/dev/null || "
            f"{{ echo 'hobs = {self.hobs[0]}: no such command there' >&2; exit 127; }}; }} && "
            f"{shlex.join([*self.hobs, '--version'])}"
        )
        out = self._run(command, buffer.getvalue(), "copying the run's files there")
        return out.decode(errors="replace").strip()

    def pull(self, root: Path, patterns: Iterable[str]) -> list[str]:
        """Copy the files of the run directory there that match ``patterns`` (shell globs,
        relative to it) into ``root``; returns their names (none: nothing matched)."""
        globs = " ".join(patterns)
        command = (
            f"cd {shlex.quote(self.run_dir)} && "
            f"set -- $(ls -d {globs} 2>/dev/null); "
            '[ $# -eq 0 ] || tar -c -f - "$@"'
        )
        data = self._run(command, None, "copying the run's files back")
        if not data:
            return []
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:
            names = tar.getnames()
            tar.extractall(root, filter="data")
        return names


class RemoteChild:
    """A member started over ssh as the launcher holds it: the local ssh process stands for
    it (it ends when the member does), signals go to the member itself (see the module)."""

    def __init__(self, local: Running, ssh: Ssh, pidfile: str) -> None:
        self.ssh = ssh
        self.pidfile = pidfile
        self.local = local
        """The local ssh process (its pid is the guardian's to know)."""
        self.signals: list[subprocess.Popen[bytes]] = []

    @property
    def pid(self) -> int | None:
        return self.local.pid

    @property
    def returncode(self) -> int | None:
        return self.local.returncode

    async def wait(self) -> int:
        code = await self.local.wait()
        self.reap()
        return code

    def gone(self) -> bool:
        return self.local.gone()

    def send_signal(self, sig: int) -> None:
        if self.local.returncode is not None:
            return
        self.reap()
        stdin = getattr(getattr(self.local, "process", None), "stdin", None)
        if sig == signals.SIGTERM and stdin is not None:
            stdin.close()  # over the open connection: at once, where a new ssh takes 0.1-2 s
            return
        try:
            self.signals.append(self.ssh.signal(self.pidfile, sig))
        except OSError:
            self.local.send_signal(signals.SIGTERM)

    def reap(self) -> None:
        """Forget the signal-sending ssh processes that are done (kill those left at the
        end: a host that stopped answering). One that failed to end the member ends the
        local ssh instead: the member's stdin closes and it stops itself."""
        for p in list(self.signals):
            if p.poll() is not None:
                self.signals.remove(p)
                if p.returncode != 0 and self.local.returncode is None:
                    self.local.send_signal(signals.SIGTERM)
            elif self.local.returncode is not None:
                with contextlib.suppress(OSError):
                    p.kill()
                p.wait()
                self.signals.remove(p)
