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


@dataclass(frozen=True)
class Kept:
    """What one agent's typed final statuses (every process of it) say it missed: whether
    a realtime run kept up, read from the run's own record, not from the machine's speed."""

    z_awaited: int
    z_missing: int
    z_late: int
    missing_from: dict[int, int]
    """``z`` its iterations went without, by neighbour."""
    samples: int
    """Samples gone through: observed and predicted over."""
    samples_predicted: int
    pauses: int
    """Times one of its processes did not run for half a lease or more."""
    processes: int


def statuses_of(run: SwarmRun | Path, role: str, ident: int) -> list:
    """The typed final statuses every process of ``role/ident`` left, the first first."""
    from hobs.deploy.member import final_status_file
    from hobs.files import versions
    from hobs.node.runtime import read_final_status

    out = run.out if isinstance(run, SwarmRun) else run
    return [read_final_status(p) for p in versions(final_status_file(out, role, ident))]


def kept(run: SwarmRun | Path) -> dict[int, Kept]:
    """Every agent that left a final status: what it missed, summed over its processes."""
    out = run.out if isinstance(run, SwarmRun) else run
    found: dict[int, Kept] = {}
    for path in sorted((out / "logs").glob("agent-*.status.json")):
        statuses = statuses_of(out, "agent", int(path.name.split(".")[0].split("-")[1]))
        missing_from: dict[int, int] = {}
        for s in statuses:
            for neighbour, n in s.missing_from.items():
                missing_from[int(neighbour)] = missing_from.get(int(neighbour), 0) + n
        found[statuses[-1].id] = Kept(
            sum(s.counts.get("z_awaited", 0) for s in statuses),
            sum(s.missing for s in statuses),
            sum(s.late for s in statuses),
            missing_from,
            sum(s.counts.get("samples", 0) + s.counts.get("samples_missing", 0) for s in statuses),
            sum(s.counts.get("samples_missing", 0) for s in statuses),
            sum(s.pauses for s in statuses),
            len(statuses),
        )
    return found


def missed_nothing(run: SwarmRun | Path) -> bool:
    """Whether every agent ran as if the machine were idle: no ``z`` missing, no sample
    predicted over, no pause (``worst_miss`` is 0)."""
    return worst_miss(run) == 0


def worst_miss(
    run: SwarmRun | Path,
    cut: tuple[int, ...] = (),
    skip: tuple[int, ...] = (),
    samples: bool = True,
) -> float:
    """The largest fraction of the neighbours' ``z`` or of its samples that an agent missed,
    leaving out the arcs of the agents in ``cut`` (a fault took them), the agents in
    ``skip`` themselves (a fault froze them), and with ``samples`` false the samples (a
    fault took the plant); 1.0 if an agent did not run for half a lease or more. 0: the
    run kept up."""
    worst = 0.0
    for i, k in kept(run).items():
        if i in skip:
            continue
        if k.pauses:
            return 1.0
        z = sum(n for s, n in k.missing_from.items() if s not in cut)
        worst = max(worst, z / max(k.z_awaited, 1))
        if samples:
            worst = max(worst, k.samples_predicted / max(k.samples, 1))
    return worst


def assert_misses_said(run: SwarmRun | Path, summary: dict) -> dict[int, Kept]:
    """The summary states what each agent's statuses say it missed, and warns (``misses``)
    exactly when one missed more than ``MISSES_FRACTION`` of its z or its samples: a run
    that did not keep up says so. Returns what each missed."""
    from hobs.report.warnings import MISSES_FRACTION

    agents = kept(run)
    said = summary["misses"]
    for i, k in agents.items():
        assert said[str(i)] == {
            "z_awaited": k.z_awaited,
            "z_missing": k.z_missing,
            "z_late": k.z_late,
            "samples": k.samples,
            "samples_predicted": k.samples_predicted,
            "processes": k.processes,
        }, (i, said[str(i)], k)
    beyond = sorted(
        i
        for i, k in agents.items()
        if k.z_missing > MISSES_FRACTION * k.z_awaited
        or k.samples_predicted > MISSES_FRACTION * k.samples
    )
    warned = [w["message"] for w in summary["warnings"] if w["kind"] == "misses"]
    if summary.get("mode") != "realtime" or not beyond:
        assert warned == [], warned
    else:
        assert len(warned) == 1 and all(f"agent {i}: " in warned[0] for i in beyond), warned
    return agents


def others(summary: dict) -> list[dict]:
    """The summary's warnings but ``misses`` (which ``assert_misses_said`` checks)."""
    return [w for w in summary["warnings"] if w["kind"] != "misses"]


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


def recorded(run: SwarmRun | Path, sql: str, params: tuple = ()) -> tuple | None:
    """The first row of ``sql`` on the run's recording as it is now (None: no row, or the
    recording not there yet)."""
    import sqlite3

    out = run.out if isinstance(run, SwarmRun) else run
    db = out / "recording.db"
    if not db.exists():
        return None
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
            return conn.execute(sql, params).fetchone()
    except sqlite3.Error:
        return None


def wait_recorded(
    run: SwarmRun | Path, sql: str, params: tuple = (), *, within: float, what: str
) -> tuple:
    """Until ``sql`` has a row on the run's recording (the row); fails after ``within``
    seconds, saying ``what`` was awaited."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        row = recorded(run, sql, params)
        if row is not None and row[0] is not None:
            return row
        time.sleep(0.05)
    raise AssertionError(f"not recorded within {within} s: {what}")


def wait_simulated(run: SwarmRun | Path, t: float, within: float) -> float:
    """Until the recorded truth reaches simulated time ``t``: the run's own clock, which
    a loaded machine slows down but never makes skip (the time reached)."""
    row = wait_recorded(
        run, "SELECT max(t) FROM truth HAVING max(t) >= ?", (t,), within=within, what=f"t = {t}"
    )
    return float(row[0])
