"""Running real swarms from tests: bounded, isolated (own registry, unique name), always cleaned up."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

READY = "processes up in"


@dataclass
class SwarmRun:
    process: subprocess.Popen
    name: str
    out: Path
    env: dict[str, str]
    lines: queue.Queue = field(default_factory=queue.Queue)
    stderr: list[str] = field(default_factory=list)
    stdout: str = ""
    nice: int = 0
    """The niceness of the swarm, and of the commands ``hobs`` runs against it."""

    def wait_ready(self, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                raise AssertionError(f"swarm exited before it was up:\n{''.join(self.stderr)}")
            if READY in line:
                return
        raise AssertionError(f"swarm not up within {timeout} s:\n{''.join(self.stderr)}")

    def wait(self, timeout: float = 60.0) -> int:
        code = self.process.wait(timeout=timeout)
        self._reader.join(timeout=5)
        self.stdout = self.process.stdout.read() if self.process.stdout else ""
        return code

    def entry(self) -> dict:
        return json.loads((Path(self.env["HOBS_RUNTIME_DIR"]) / f"{self.name}.json").read_text())

    def pids(self) -> dict[str, int]:
        manifest = self.out / "processes.json"
        if manifest.exists():
            return {k: v["pid"] for k, v in json.loads(manifest.read_text()).items() if v["pid"]}
        return {k: v for k, v in self.entry()["pids"].items() if v}

    def hobs(self, *args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
        """Another hobs command against this swarm."""
        return subprocess.run(
            [sys.executable, "-m", "hobs", *args],
            capture_output=True,
            text=True,
            env=self.env,
            timeout=timeout,
            preexec_fn=_niced(self.nice),
        )

    def log(self, member: str) -> str:
        return (self.out / "logs" / f"{member.replace('/', '-')}.log").read_text()

    def final_status(self, member: str):
        """The typed status ``member`` (``role/id``) left as it exited."""
        from hobs.deploy.member import final_status_file
        from hobs.node.runtime import read_final_status

        role, _, ident = member.partition("/")
        return read_final_status(final_status_file(self.out, role, int(ident)))


def wait_gone(pids: dict[str, int], within: float) -> list[str]:
    """The members still alive after ``within`` seconds (looking every 20 ms)."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        left = [name for name, pid in pids.items() if alive(pid)]
        if not left:
            return []
        time.sleep(0.02)
    return [name for name, pid in pids.items() if alive(pid)]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _niced(niceness: int):
    """A ``preexec_fn`` that lowers the new process's priority (its members inherit it)."""
    if not niceness:
        return None
    return lambda: os.nice(niceness)


@contextlib.contextmanager
def swarm_up(
    config: Path,
    tmp_path: Path,
    *args: str,
    figures: bool = False,
    nice: int | None = None,
    name: str | None = None,
    out: Path | None = None,
) -> Iterator[SwarmRun]:
    """``hobs swarm up CONFIG`` in the background; stopped and every child reaped afterwards.
    Without ``figures`` it draws none (2 s a run that a test checking numbers does not need);
    ``nice``: its niceness (default: ``HOBS_TEST_NICE``, set for ``exact`` tests); ``name``
    and ``out``: its swarm name and run directory (default: unique ones)."""
    name = name or f"t{uuid.uuid4().hex[:10]}"
    niceness = int(os.environ.get("HOBS_TEST_NICE", "0")) if nice is None else nice
    env = {**os.environ, "HOBS_RUNTIME_DIR": str(tmp_path / "registry"), "PYTHONUNBUFFERED": "1"}
    out = out or tmp_path / "run"
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hobs",
            "swarm",
            "up",
            str(config),
            "--swarm",
            name,
            "--out",
            str(out),
            *(() if figures else ("--no-figures",)),
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=_niced(niceness),
    )
    run = SwarmRun(process, name, out, env, nice=niceness)

    def read() -> None:
        for line in process.stderr:
            run.stderr.append(line)
            run.lines.put(line)
        run.lines.put(None)

    run._reader = threading.Thread(target=read, daemon=True)
    run._reader.start()
    children: dict[str, int] = {}
    try:
        yield run
    finally:
        with contextlib.suppress(Exception):
            children = run.pids()
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=10)
        for pid in children.values():  # the launcher stops them; make sure, by pid
            if alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


def faults_done(summary: dict) -> list[str]:
    """What each injected fault did, without its time and pid: ``["kill agent/2"]``."""
    return [f.split(": ", 1)[1].split(" (")[0] for f in summary["faults_injected"]]
