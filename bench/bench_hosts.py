"""The swarm across hosts against one host: network namespaces on one bridge (needs root).

Run ``python bench/bench_hosts.py`` (``--quick`` for a shorter pass). Side by side in one
run, alternating: the lockstep iteration period for m = 3 (the paper's system, q = 200)
with every member on 127.0.0.1, and with the plant (with the topology controller and the
recorder) and each agent in a namespace of its own on one bridge (veth pairs: every
message crosses a virtual Ethernet link and the bridge); and the start-up of both.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench_swarm import paper_variant, swarm

from hobs.deploy import netns

PLACEMENT = {
    "plant": {"plant": True, "topology": True, "recorder": True},
    "a1": {"agents": [1]},
    "a2": {"agents": [2]},
    "a3": {"agents": [3]},
}


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    why = netns.available()
    if why is not None:
        print(f"cannot run: {why}")
        return 1
    work = Path(tempfile.mkdtemp(prefix="hobs-bench-hosts-"))
    cfg = paper_variant(work / "iter3.toml", "iter3", q=200, h=0.05, duration=4.0)
    pairs = 2 if args.quick else 4
    periods: dict[str, list[float]] = {"loopback": [], "namespaces": []}
    ups: dict[str, list[float]] = {"loopback": [], "namespaces": []}
    with netns.Lab() as lab:
        lab.bridge(list(PLACEMENT))
        deploy = lab.deploy_file(work / "deploy.toml", PLACEMENT)
        for _ in range(pairs):
            for way, flags in (("loopback", ()), ("namespaces", ("--deploy", str(deploy)))):
                run = swarm(cfg, work, "--mode", "lockstep", "--no-figures", *flags)
                periods[way].append(
                    statistics.median(a["period_p50_us"] for a in run["agents"].values())
                )
                ups[way].append(run["summary"]["wall"]["startup_s"])
    print("| measurement | loopback | namespaces | ratio |")
    print("|---|---|---|---|")
    lo, ns = (statistics.median(periods[w]) for w in ("loopback", "namespaces"))
    print(
        f"| lockstep iteration period, m = 3 ({pairs} runs each) | {lo:.0f} us | {ns:.0f} us "
        f"| {ns / lo:.2f} x |"
    )
    lo, ns = (statistics.median(ups[w]) for w in ("loopback", "namespaces"))
    print(f"| 6 processes up and connected | {lo:.2f} s | {ns:.2f} s | {ns / lo:.2f} x |")
    print(f"raw: periods {periods}, start-ups {ups}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
