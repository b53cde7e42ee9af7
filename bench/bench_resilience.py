"""Benchmarks of recovery (issue: resilience), all measured in this one run.

Run ``python bench/bench_resilience.py`` (``--quick`` for a shorter pass):

1. detection of a SIGKILLed agent (the socket closes) and of a SIGSTOPped one (only the
   lease notices): from the launcher's signal to the recorder's membership record, and to
   the neighbours' log lines, on ``examples/resilient4.toml`` in realtime;
2. rejoin: from a restart to the restarted agent's error below 1e-6 relative, and how far
   the others are pulled up meanwhile;
3. the effect of 0, 5, 10 and 20% message drop on the final error and the convergence
   rate of ``examples/paper.toml`` in realtime;
4. ``examples/paper.toml`` and ``examples/switching.toml`` in realtime with 10% drop and
   delays within half an iteration slot (at speed 2 a slot is 5.6 ms of wall time).
"""

from __future__ import annotations

import argparse
import datetime
import re
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_swarm import swarm

from hobs.recorder.store import Recording
from hobs.report.runs import from_recording, load_run_design

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) (agent/\d+) INFO (agent/\d+) left")


def relative_errors(out: Path) -> tuple[np.ndarray, np.ndarray]:
    design = load_run_design(out)
    traj = from_recording(design, Recording(out))
    err = np.linalg.norm(traj.event_xhat - traj.event_x[:, None, :], axis=2)
    return traj.event_t, err / np.linalg.norm(traj.event_x, axis=1)[:, None]


def neighbour_detections(out: Path) -> dict[str, list[float]]:
    """Wall times at which other agents logged ``agent/N left``, by ``agent/N``."""
    seen: dict[str, list[float]] = {}
    for log in (out / "logs").glob("agent-*.log"):
        for line in log.read_text().splitlines():
            m = LOG_TIME.match(line)
            if m:
                when = datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
                seen.setdefault(m.group(3), []).append(when.timestamp())
    return seen


def fmt_ms(values: list[float]) -> str:
    ms = [v * 1e3 for v in values]
    return f"median {statistics.median(ms):.1f} ms, max {max(ms):.1f} ms ({len(ms)})"


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="hobs-bench-"))
    rows: list[tuple[str, str]] = []

    def row(what: str, measured: str) -> None:
        rows.append((what, measured))
        print(f"{what:60s} {measured}", flush=True)

    # 1 and 2: kills, restarts and a freeze on resilient4, realtime at speed 2
    kills = [(1, 4.0, 8.0), (2, 18.0, 22.0), (3, 32.0, 36.0)]
    if args.quick:
        kills = kills[:1]
    faults = []
    for agent, at, back in kills:
        faults += ["--kill", f"{agent}@{at}", "--restart", f"{agent}@{back}"]
    stop_at = kills[-1][2] + 10
    faults += ["--stop", f"4@{stop_at}", "--cont", f"4@{stop_at + 3}"]
    duration = stop_at + 14
    run = swarm(
        EXAMPLES / "resilient4.toml",
        work,
        *("--speed", "2", "--duration", str(duration)),
        *faults,
    )
    out = run["out"]
    rec = Recording(out)
    membership = [
        (wall, f"{role}/{ident}", alive) for wall, _, role, ident, alive in rec.membership
    ]
    by_neighbours = neighbour_detections(out)
    detected: dict[str, list[float]] = {"kill": [], "stop": []}
    detected_n: dict[str, list[float]] = {"kill": [], "stop": []}
    for wall, _t, kind, detail in rec.faults:
        if kind not in detected:
            continue
        who = re.search(r"agent/\d+", detail).group(0)
        gone = next(w for w, name, alive in membership if name == who and not alive and w > wall)
        detected[kind].append(gone - wall)
        heard = [w - wall for w in by_neighbours.get(who, []) if 0 <= w - wall < 5]
        detected_n[kind].extend(heard)
    row("SIGKILL -> recorder sees the agent gone", fmt_ms(detected["kill"]))
    row("SIGKILL -> each neighbour drops it (log, 1 ms resolution)", fmt_ms(detected_n["kill"]))
    row("SIGSTOP -> recorder sees the agent gone (lease 1 s)", fmt_ms(detected["stop"]))
    row("SIGSTOP -> each neighbour drops it", fmt_ms(detected_n["stop"]))

    t, rel = relative_errors(out)
    back_times, pulls = [], []
    for agent, _at, back in kills:
        after = (t > back) & (rel[:, agent - 1] < 1e-6)
        if after.any():
            back_times.append(t[np.flatnonzero(after)[0]] - back)
        others = [a for a in range(rel.shape[1]) if a != agent - 1]
        window = (t > back) & (t <= back + 10)
        pulls.append(float(np.nanmax(rel[window][:, others])))
    row(
        "restart -> the restarted agent below 1e-6 relative (simulated s)",
        ", ".join(f"{b:.0f} s" for b in back_times)
        + f" (at T = 1 s events; {len(kills)} restarts)",
    )
    row(
        "  the others' largest error meanwhile (they were at ~1e-13)",
        ", ".join(f"{p:.1e}" for p in pulls),
    )
    frozen = (t > stop_at + 3) & (rel[:, 3] < 1e-6)
    if frozen.any():
        row(
            "SIGCONT -> the frozen agent below 1e-6 (simulated s)",
            f"{t[np.flatnonzero(frozen)[0]] - stop_at - 3:.0f} s",
        )
    row("  the whole run: final relative error, every agent", f"{np.nanmax(rel[-1]):.1e}")

    # 3: drop sweep on paper.toml
    drops = [0.0, 0.1] if args.quick else [0.0, 0.05, 0.1, 0.2]
    for p in drops:
        result = swarm(
            EXAMPLES / "paper.toml", work, "--speed", "2", "--duration", "20", "--drop", str(p)
        )
        s, agents = result["summary"], result["agents"]
        missing = sum(a["missing"] for a in agents.values())
        expected = 20 * 45 * 4  # arcs into agents 1..3 from their neighbours: 1 + 2 + 1
        row(
            f"realtime paper.toml, speed 2, 20 s, drop {p:.0%}",
            f"final rel. error {s['final_relative_error']:.1e}, rate {s['empirical_rate']:.2f}/s, "
            f"missing z {missing / expected:.1%}",
        )

    # 4: the network-fault case, on both examples: 10% drop, delay within half a slot
    for name in ("paper", "switching"):
        result = swarm(
            EXAMPLES / f"{name}.toml",
            work,
            *("--speed", "2", "--duration", "20", "--drop", "0.1"),
            *("--delay", "0.0015", "--jitter", "0.0012"),
        )
        s, agents = result["summary"], result["agents"]
        missing = sum(a["missing"] for a in agents.values())
        row(
            f"realtime {name}.toml, speed 2, 20 s, drop 10%, delay 1.5 +- 1.2 ms",
            f"final rel. error {s['final_relative_error']:.1e}, rate {s['empirical_rate']:.2f}/s, "
            f"{missing} z missing",
        )

    print()
    print("| measurement | result |")
    print("|---|---|")
    for what, measured in rows:
        print(f"| {what} | {measured} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
