"""Benchmarks of the reliability issue's time limits, all measured in this one run.

Run ``python bench/bench_reliability.py`` (``--repeat N``, default 3):

1. Ctrl-C of ``hobs swarm up`` with one agent frozen from outside (``kill -STOP``): from
   SIGINT until every member's pid is gone (limit 2 s);
2. ``kill -9`` of the launcher while a member is stopped (``--stop 2@1``): until every
   member's pid is gone (limit: none may outlive it);
3. a plant stopped for good (``--stop plant@2``): how long ``swarm up`` runs past the run's
   end by the wall clock (realtime, limit "a few seconds"), or past the freeze (lockstep);
4. lockstep faults: when each scripted fault acted (simulated time) and the largest
   difference between two identical runs' per-agent errors (limit: exactly the scripted
   times, and 0).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
PYTHON = sys.executable


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def start(config: Path, work: Path, *args: str) -> tuple[subprocess.Popen, Path, Path]:
    name = f"b{uuid.uuid4().hex[:8]}"
    registry = work / "registry"
    out = work / name
    env = {**os.environ, "HOBS_RUNTIME_DIR": str(registry)}
    argv = [PYTHON, "-m", "hobs", "swarm", "up", str(config), "--swarm", name, "--out", str(out)]
    proc = subprocess.Popen(
        [*argv, "--quiet", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
    )
    return proc, registry / f"{name}.json", out


def members(entry: Path, within: float = 30.0) -> dict[str, int]:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError, ValueError):
            pids = json.loads(entry.read_text())["pids"]
            if len(pids) >= 6 and all(pids.values()):
                return pids
        time.sleep(0.05)
    raise RuntimeError("the swarm did not come up")


def gone_after(pids: dict[str, int], limit: float = 20.0) -> float:
    started = time.monotonic()
    while any(alive(p) for p in pids.values()) and time.monotonic() - started < limit:
        time.sleep(0.005)
    return time.monotonic() - started


def cleanup(proc: subprocess.Popen, pids: dict[str, int]) -> None:
    with contextlib.suppress(ProcessLookupError):
        proc.kill()
    proc.wait()
    for pid in pids.values():
        if alive(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def ctrl_c_with_a_frozen_member(work: Path) -> float:
    proc, entry, _ = start(EXAMPLES / "paper.toml", work, "--duration", "60")
    pids = members(entry)
    try:
        time.sleep(2.0)
        os.kill(pids["agent/2"], signal.SIGSTOP)
        time.sleep(1.5)
        proc.send_signal(signal.SIGINT)
        return gone_after(pids)
    finally:
        cleanup(proc, pids)


def kill_9_with_a_stopped_member(work: Path) -> float:
    proc, entry, _ = start(EXAMPLES / "paper.toml", work, "--duration", "60", "--stop", "2@1")
    pids = members(entry)
    try:
        time.sleep(3.0)
        proc.kill()
        return gone_after(pids)
    finally:
        cleanup(proc, pids)


def frozen_plant(work: Path, mode: str) -> tuple[float, float]:
    """Wall seconds of the whole ``swarm up``, and of its run (start-up and report excluded)."""
    args = ["--duration", "6", "--speed", "2"] if mode == "realtime" else ["--duration", "30"]
    at = "2" if mode == "realtime" else "5"
    started = time.monotonic()
    proc, _, out = start(
        EXAMPLES / "paper.toml", work, "--mode", mode, *args, "--stop", f"plant@{at}"
    )
    proc.wait(timeout=120)
    whole = time.monotonic() - started
    run = json.loads((out / "summary.json").read_text())["wall"]["run_wall_s"]
    return whole, run


def lockstep_faults(work: Path, config: Path, *faults: str) -> tuple[list[float], float]:
    """The simulated times the faults acted at (two runs), and the largest difference of
    the two runs' per-agent errors over every event."""
    times, errors = [], []
    for _ in range(2):
        proc, _, out = start(config, work, "--mode", "lockstep", "--duration", "24", *faults)
        proc.wait(timeout=120)
        with contextlib.closing(sqlite3.connect(out / "recording.db")) as db:
            times.append(
                [
                    t
                    for (t,) in db.execute(
                        "SELECT t FROM faults WHERE kind NOT IN ('graph', 'rejoin') ORDER BY wall"
                    )
                ]
            )
        summary = json.loads((out / "summary.json").read_text())
        errors.append(summary["per_agent_error"])
    worst = 0.0
    for agent, first in errors[0].items():
        a = np.array(first, dtype=float)
        b = np.array(errors[1][agent], dtype=float)
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        worst = max(worst, float(np.nanmax(np.abs(a - b))) if not same.all() else 0.0)
    assert times[0] == times[1], times
    return times[0], worst


def fmt(values: list[float]) -> str:
    return f"median {statistics.median(values):.2f} s, max {max(values):.2f} s ({len(values)})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    rows: list[tuple[str, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        rows.append(
            (
                "Ctrl-C, one agent frozen from outside -> every member gone (limit 2 s)",
                fmt([ctrl_c_with_a_frozen_member(work) for _ in range(args.repeat)]),
            )
        )
        rows.append(
            (
                "kill -9 of the launcher, one agent stopped -> every member gone",
                fmt([kill_9_with_a_stopped_member(work) for _ in range(args.repeat)]),
            )
        )
        whole, run = frozen_plant(work, "realtime")
        rows.append(
            (
                "realtime paper.toml 6 s at speed 2 (3 s of wall time), plant stopped at 2 s",
                f"run {run:.2f} s ({run - 3:.2f} s past its end), swarm up {whole:.2f} s in all",
            )
        )
        whole, run = frozen_plant(work, "lockstep")
        rows.append(
            (
                "lockstep paper.toml, plant stopped at 5 s",
                f"run {run:.2f} s (ended as stalled), swarm up {whole:.2f} s in all",
            )
        )
        partition = work / "partition.toml"
        partition.write_text(
            (EXAMPLES / "resilient4.toml").read_text()
            + "\n[[faults]]\nat = 8.0\npartition = [[1, 2], [3, 4]]\nuntil = 11.0\n"
        )
        for label, config, faults in (
            (
                "--kill 2@5 --restart 2@12",
                EXAMPLES / "resilient4.toml",
                ("--kill", "2@5", "--restart", "2@12"),
            ),
            (
                "--stop 2@8 --cont 2@14",
                EXAMPLES / "resilient4.toml",
                ("--stop", "2@8", "--cont", "2@14"),
            ),
            ("partition {1, 2} {3, 4} from 8 s to 11 s", partition, ()),
        ):
            times, worst = lockstep_faults(work, config, *faults)
            rows.append(
                (
                    f"lockstep resilient4.toml {label}: faults acted at, and two runs' difference",
                    f"t = {', '.join(f'{t:g}' for t in times)} s; largest difference {worst:g}",
                )
            )
    width = max(len(r[0]) for r in rows)
    print(f"| {'measurement'.ljust(width)} | result |")
    print(f"|{'-' * (width + 2)}|---|")
    for what, result in rows:
        print(f"| {what.ljust(width)} | {result} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
