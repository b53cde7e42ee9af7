"""Benchmark of the reference simulator (``hobs.sim.simulator.simulate``).

Run from the repository root::

    python bench/bench_simulator.py          # the numbers quoted in BENCHMARKS.md
    python bench/bench_simulator.py --quick  # fewer repetitions, for a smoke test

It measures three requirements and prints one table:

1. ``examples/paper.toml``, 100 s simulated at h = 1 ms: the wall time of ``simulate()``
   (design built beforehand) must be under 0.5 s; median and min over repetitions.
2. A swarm of m = 200 agents observing an n = 20 plant over a random switching graph
   (q = 50, 20 events, h = 10 ms): ``simulate()`` must take under 5 s, and is timed side
   by side with the per-agent Python loop ``hobs.sim.loop.simulate_per_agent`` on the same
   design, alternating the two so machine noise hits both alike.
3. The peak memory (``tracemalloc``) of ``simulate()`` on ``paper.toml`` at 25, 100, 400 and
   1600 s must be bounded: the simulator decimates what it records (``record_stride``).

Timing numbers belong here, never in unit tests. Only numpy, scipy, the standard
library and ``hobs`` are used.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import statistics
import sys
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy

import hobs.config
from hobs.core.design import Design, build
from hobs.sim import simulator
from hobs.sim.loop import simulate_per_agent
from hobs.sim.simulator import MAX_RECORDS, RECORD_BUDGET, record_stride, simulate

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"

PAPER_DURATION = 100.0
PAPER_LIMIT_S = 0.5
SWARM_LIMIT_S = 5.0
MEMORY_DURATIONS = (25.0, 100.0, 400.0, 1600.0)
MEMORY_GROWTH_LIMIT = 2.0
"""Requirement 3 holds when the peak at 1600 s is under this multiple of the peak at 100 s
(16 times the samples) and no run records more than ``cap + 1`` rows (see ``record_cap``)."""


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    """Wall time of one call of ``fn`` (garbage collected beforehand) and its result."""
    gc.collect()
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, result


def fmt_s(seconds: float) -> str:
    if seconds < 1.0:
        return f"{seconds * 1e3:.1f} ms"
    return f"{seconds:.2f} s"


def fmt_mb(size: float) -> str:
    return f"{size / 2**20:.2f} MiB"


# --------------------------------------------------------------------------------------
# The m = 200 swarm


def swarm_config(m: int = 200, blocks: int = 10, sigma: float = 0.01, seed: int = 0) -> dict:
    """A plant jointly observable by the swarm, of which no agent observes everything.

    ``A`` is block diagonal with ``blocks`` oscillators ``[[sigma, w_k], [-w_k, sigma]]`` of
    distinct frequencies ``w_k`` (``n = 2 * blocks``, slightly unstable). Agent ``i`` (from 0)
    senses one coordinate of block ``i mod blocks`` (the first or second coordinate in turn),
    so it observes exactly that block: ``n_i = 2``. Gains are left to the designer
    (``observer.omega``), the graph is a sparse random switching graph.
    """
    n = 2 * blocks
    freqs = 1.0 + 0.25 * np.arange(blocks)
    A = np.zeros((n, n))
    for k, w in enumerate(freqs):
        A[2 * k : 2 * k + 2, 2 * k : 2 * k + 2] = [[sigma, w], [-w, sigma]]
    agents = []
    for i in range(m):
        C = np.zeros((1, n))
        C[0, 2 * (i % blocks) + (i // blocks) % 2] = 1.0
        agents.append({"C": C.tolist()})
    x0 = np.random.default_rng(seed).standard_normal(n)
    return {
        "name": f"swarm{m}",
        "system": {"A": A.tolist(), "x0": x0.tolist()},
        "agents": agents,
        "observer": {"T": 1.0, "tau": 0.5, "q": 50, "omega": 1.0, "h": 0.01},
        "graph": {"random": {"seed": 1, "switch_every": 0.05, "arc_probability": 0.02}},
        "run": {"duration": 20.0},
    }


# --------------------------------------------------------------------------------------
# The three measurements


def bench_paper(reps: int) -> dict:
    """Requirement 1: paper.toml, 100 s at h = 1 ms."""
    build_cold, design = timed(lambda: build(hobs.config.load(PAPER)))
    builds = [timed(lambda: build(hobs.config.load(PAPER)))[0] for _ in range(reps)]
    simulate(design, duration=PAPER_DURATION)  # warm-up, not timed
    times = []
    for _ in range(reps):
        wall, traj = timed(lambda: simulate(design, duration=PAPER_DURATION))
        times.append(wall)
    samples = round(PAPER_DURATION / design.h)
    return {
        "design": design,
        "samples": samples,
        "events": samples // design.event_samples,
        "rows": len(traj.t),
        "build_cold": build_cold,
        "build_median": statistics.median(builds),
        "times": times,
        "median": statistics.median(times),
        "min": min(times),
    }


def bench_swarm(pairs: int) -> dict:
    """Requirement 2: m = 200, vectorised simulator against the per-agent loop, alternating."""
    data = swarm_config()
    # The first build also pays for the lazy ``import scipy.signal`` of ``place_observer``
    # (gains are designed automatically here); rebuilds show the design work alone.
    lazy_import = "scipy.signal" not in sys.modules
    build_s, design = timed(lambda: build(hobs.config.parse(data)))
    rebuilds = [timed(lambda: build(hobs.config.parse(data)))[0] for _ in range(3)]
    n_i = sorted({a.n_i for a in design.agents})
    assert max(n_i) < design.n, "some agent observes the whole state"
    simulate(design)  # warm-up (graph draws are cached in the design, as in every real run)
    vec, loop, ratios = [], [], []
    traj = ref = None
    for _ in range(pairs):
        tv, traj = timed(lambda: simulate(design))
        tl, ref = timed(lambda: simulate_per_agent(design))
        vec.append(tv)
        loop.append(tl)
        ratios.append(tl / tv)
    assert traj is not None and ref is not None
    agreement = float(np.max(np.abs(ref[2] - traj.event_xhat)))
    scale = float(np.max(np.abs(traj.event_x)))
    final_error = float(np.max(np.abs(traj.event_xhat[-1] - traj.event_x[-1])))
    return {
        "design": design,
        "n_i": n_i,
        "build": build_s,
        "build_lazy_import": lazy_import,
        "build_median": statistics.median(rebuilds),
        "vec": vec,
        "loop": loop,
        "ratios": ratios,
        "vec_median": statistics.median(vec),
        "loop_median": statistics.median(loop),
        "ratio_median": statistics.median(ratios),
        "agreement": agreement / scale,
        "final_error": final_error / scale,
        "events": len(traj.event_t),
    }


def record_cap(design: Design) -> tuple[int, int]:
    """Numbers per recorded row and the most rows ``record_stride`` aims for (its ``cap``)."""
    per_record = design.n + design.m * design.n + sum(a.n_i for a in design.agents)
    return per_record, max(100, min(MAX_RECORDS, RECORD_BUDGET // per_record))


def bench_memory(design: Design, durations: tuple[float, ...]) -> list[dict]:
    """Requirement 3: tracemalloc peak during simulate() on paper.toml."""
    simulate(design, duration=durations[0])  # warm-up: lazy imports, caches
    rows = []
    for duration in durations:
        samples = round(duration / design.h)
        gc.collect()
        tracemalloc.start()
        start = time.perf_counter()
        traj = simulate(design, duration=duration)
        wall = time.perf_counter() - start
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        kept = sum(getattr(traj, f).nbytes for f in traj.__dataclass_fields__)
        rows.append(
            {
                "duration": duration,
                "samples": samples,
                "events": len(traj.event_t),
                "stride": record_stride(design, samples),
                "rows": len(traj.t),
                "peak": peak,
                "result": kept,
                "wall": wall,
            }
        )
        del traj
    return rows


# --------------------------------------------------------------------------------------
# Output


def table(header: list[str], body: list[list[str]]) -> str:
    widths = [max(len(r[c]) for r in [header, *body]) for c in range(len(header))]
    line = "| " + " | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)) + " |"
    rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    rows = [
        "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |" for r in body
    ]
    return "\n".join([line, rule, *rows])


def verdict(ok: bool) -> str:
    return "MET" if ok else "MISSED"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    args = parser.parse_args(argv)
    reps, pairs = (3, 2) if args.quick else (7, 7)

    started = time.perf_counter()
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"{platform.machine()} {platform.system()}, {os.cpu_count()} cores"
        + (" (--quick)" if args.quick else "")
    )
    print(f"repetitions: {reps} (paper.toml), {pairs} alternating pairs (m = 200)\n", flush=True)

    print("[1/3] paper.toml, 100 s at h = 1 ms ...", flush=True)
    paper = bench_paper(reps)
    print("[2/3] m = 200 swarm: vectorised vs per-agent loop, alternating ...", flush=True)
    swarm = bench_swarm(pairs)
    print("[3/3] peak memory of simulate() on paper.toml ...\n", flush=True)
    memory = bench_memory(paper["design"], MEMORY_DURATIONS)

    ok1 = paper["median"] < PAPER_LIMIT_S
    ok2 = swarm["vec_median"] < SWARM_LIMIT_S
    peaks = {r["duration"]: r["peak"] for r in memory}
    growth = peaks[1600.0] / peaks[100.0]
    per_record, cap = record_cap(paper["design"])
    rows_ok = all(r["rows"] <= cap + 1 for r in memory)
    ok3 = rows_ok and growth < MEMORY_GROWTH_LIMIT

    sd = swarm["design"]
    print("Results (wall times are medians unless marked)\n")
    print(
        table(
            ["requirement", "measured", "limit", "status"],
            [
                [
                    "1. paper.toml, 100 s, h = 1 ms: simulate()",
                    f"median {fmt_s(paper['median'])}, min {fmt_s(paper['min'])} "
                    f"({len(paper['times'])} runs)",
                    f"< {fmt_s(PAPER_LIMIT_S)}",
                    verdict(ok1),
                ],
                [
                    "   paper.toml design build (one-time)",
                    f"first {fmt_s(paper['build_cold'])}, then median "
                    f"{fmt_s(paper['build_median'])}",
                    "-",
                    "info",
                ],
                [
                    f"2. m = {sd.m}, n = {sd.n}, q = {sd.q}, {swarm['events']} events, "
                    f"h = {sd.h * 1e3:g} ms: simulate()",
                    f"median {fmt_s(swarm['vec_median'])}, min {fmt_s(min(swarm['vec']))} "
                    f"({len(swarm['vec'])} runs)",
                    f"< {fmt_s(SWARM_LIMIT_S)}",
                    verdict(ok2),
                ],
                [
                    "   same design, per-agent loop",
                    f"median {fmt_s(swarm['loop_median'])}, min {fmt_s(min(swarm['loop']))}",
                    "-",
                    "info",
                ],
                [
                    "   speed-up loop / simulate(), per pair",
                    ", ".join(f"{r:.1f}x" for r in swarm["ratios"])
                    + f"; median {swarm['ratio_median']:.1f}x",
                    "-",
                    "info",
                ],
                [
                    f"   m = {sd.m} design build (one-time)",
                    f"first {fmt_s(swarm['build'])}"
                    + (" (incl. import scipy.signal)" if swarm["build_lazy_import"] else "")
                    + f", then median {fmt_s(swarm['build_median'])}",
                    "-",
                    "info",
                ],
                [
                    "3. peak memory of simulate(), 25 -> 1600 s",
                    f"{fmt_mb(peaks[25.0])} -> {fmt_mb(peaks[1600.0])} "
                    f"(x{growth:.2f} from 100 s to 1600 s)",
                    f"bounded: < x{MEMORY_GROWTH_LIMIT:g}, <= {cap + 1} rows",
                    verdict(ok3),
                ],
            ],
        )
    )

    print(
        f"\nm = {sd.m} swarm: every agent has n_i = {swarm['n_i']} of n = {sd.n}; the graph switches "
        f"every {sd.graph.switch_every:g} s (arc probability {sd.graph.arc_probability:g}); "
        f"loop and simulate() agree to {swarm['agreement']:.1e} (relative, max over events); "
        f"estimation error at the last event {swarm['final_error']:.1e} (relative)."
    )

    print("\nPeak memory of simulate() on paper.toml (tracemalloc; wall time under tracing)\n")
    print(
        table(
            [
                "duration",
                "samples",
                "events",
                "stride",
                "rows kept",
                "peak",
                "result arrays",
                "wall",
            ],
            [
                [
                    f"{r['duration']:g} s",
                    f"{r['samples']:,}",
                    f"{r['events']}",
                    f"{r['stride']}",
                    f"{r['rows']:,}",
                    fmt_mb(r["peak"]),
                    fmt_mb(r["result"]),
                    fmt_s(r["wall"]),
                ]
                for r in memory
            ],
        )
    )
    d = paper["design"]
    long = memory[-1]
    prev = memory[-2]
    per_event = (long["peak"] - prev["peak"]) / (long["events"] - prev["events"])
    print(
        f"\nHow long runs are decimated ({simulator.__name__}.record_stride): a recorded row holds "
        f"n + m n + sum n_i = {d.n} + {d.m * d.n} + {per_record - d.n - d.m * d.n} = {per_record} "
        f"numbers, so at most cap = max(100, min(MAX_RECORDS = {MAX_RECORDS:,}, "
        f"RECORD_BUDGET = {RECORD_BUDGET:,} // {per_record})) = {cap:,} rows are wanted; the "
        f"stride is ceil(samples / cap) samples, and the last sample is always kept (so at most "
        f"cap + 1 rows). Every event is also stored exactly (event_t, event_x, event_xhat), one "
        f"row per T = {d.T:g} s, which is the only part that grows with the duration once the "
        f"cap is reached: from 400 s to 1600 s the peak grew by {per_event:.0f} bytes per event "
        f"(the event arrays themselves take {8 * (1 + d.n + d.m * d.n)} bytes per event)."
    )

    print(f"\ntotal benchmark time {time.perf_counter() - started:.1f} s")
    return 0 if ok1 and ok2 and ok3 else 1


if __name__ == "__main__":
    sys.exit(main())
