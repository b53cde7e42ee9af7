"""What security costs: the swarm with mutual TLS and the access policy (the default) side by
side with ``--insecure``, in one run (the machine is shared and noisy).

Run ``python bench/bench_security.py`` (``--quick`` for a shorter pass):

1. the lockstep iteration period, m = 3 (the paper's system, q = 200) and m = 10 (a ring of
   oscillators, q = 100): runs alternate secure / insecure, the medians are compared; the
   limit is +15 % for m = 3;
2. realtime, m = 3, q = 45: the smallest tau with no missed slot, both ways;
3. a swarm of 10 agents: time until every process is up and connected (credentials made
   and every TLS session opened), both ways; the limit is 3 s.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_swarm import oscillators, paper_variant, swarm

WAYS = {"secure": (), "insecure": ("--insecure",)}


def period_us(run: dict) -> float:
    return statistics.median(a["period_p50_us"] for a in run["agents"].values())


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="hobs-bench-security-"))
    pairs = 2 if args.quick else 4
    results: list[tuple[str, str, str, str]] = []

    def row(what: str, measured: str, limit: str = "-", ok: bool | None = None) -> None:
        status = "info" if ok is None else ("MET" if ok else "NOT MET")
        results.append((what, measured, limit, status))
        print(f"{what:58s} {measured:46s} {limit:14s} {status}", flush=True)

    # 1. lockstep iteration period
    configs = {
        3: paper_variant(work / "iter3.toml", "iter3", q=200, h=0.05, duration=4.0),
        10: oscillators(10, 100, 0.5, 0.05, 3.0, work / "iter10.toml", "iter10"),
    }
    for m, cfg in configs.items():
        periods: dict[str, list[float]] = {w: [] for w in WAYS}
        errors: dict[str, float] = {}
        for _ in range(pairs):
            for way, flags in WAYS.items():
                run = swarm(cfg, work, "--mode", "lockstep", "--no-figures", *flags)
                periods[way].append(period_us(run))
                errors[way] = run["summary"]["final_relative_error"]
        secure, insecure = (statistics.median(periods[w]) for w in WAYS)
        ratio = secure / insecure
        row(
            f"lockstep iteration period, m = {m} ({pairs} runs each)",
            f"secure {secure:.0f} us, insecure {insecure:.0f} us: {ratio:.3f} x",
            "<= 1.15 x" if m == 3 else "-",
            ratio <= 1.15 if m == 3 else None,
        )
        print(f"    periods {periods}; final relative errors {errors}", flush=True)

    # 2. realtime, the smallest tau
    duration = 4.0 if args.quick else 6.0
    for way, flags in WAYS.items():
        smallest = None
        for tau in (0.5, 0.2, 0.1, 0.05, 0.02):
            cfg = paper_variant(work / f"rt3-{tau}.toml", "rt3", tau=tau, duration=duration)
            run = swarm(cfg, work, "--no-figures", *flags)
            missed = sum(a["missing"] for a in run["agents"].values())
            error = run["summary"]["final_relative_error"]
            print(f"    {way}, tau = {tau}: {missed} missed z, final rel. error {error:.1e}")
            if missed:
                break
            smallest = tau
        row(
            f"realtime m = 3, q = 45, {way}: smallest tau with no missed slot",
            f"{smallest} s" if smallest else "none of those tried",
        )

    # 3. start-up of 10 agents
    cfg = oscillators(10, 45, 0.5, 0.01, 1.0, work / "up10.toml", "up10")
    ups: dict[str, list[float]] = {w: [] for w in WAYS}
    for _ in range(pairs):
        for way, flags in WAYS.items():
            run = swarm(cfg, work, "--no-figures", *flags)
            ups[way].append(run["summary"]["wall"]["startup_s"])
    secure, insecure = (statistics.median(ups[w]) for w in WAYS)
    row(
        "10 agents (13 processes) up and connected",
        f"secure {secure:.2f} s, insecure {insecure:.2f} s",
        "< 3 s",
        secure < 3.0,
    )

    print()
    print("| measurement | result | limit | status |")
    print("|---|---|---|---|")
    for r in results:
        print("| " + " | ".join(r) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
