"""One process of the bare exchange: the floor a lockstep iteration is measured against.

``python bench/bare_exchange.py ME SPEC.json`` where SPEC holds ``ports``, ``neighbors``
(of each process, 0-based), ``rounds``, ``swarm``, ``secure`` and the credentials' directory.
With ``hub`` (a port) the processes are clients of one Zenoh router listening there, which
``python bench/bare_exchange.py router SPEC.json`` runs until its standard input closes.
Each round a process waits for one message from every neighbour and then sends one, as an
agent does in a lockstep iteration; the keys are the swarm's z keys (one per event and
iteration), the session config is the swarm's (TLS, the access policy), the payload a z of
``n`` float64. No hobs code runs in the loop: only the config comes from hobs. Prints one JSON
line: the median and 99th percentile period, and the process's CPU (user + system, every
thread) per round over the measured rounds, and its peak resident memory.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from hobs.node.session import Identity, Security, config, endpoint
from hobs.protocol import access

WARMUP = 100


def cpu() -> float:
    t = os.times()  # user + system of every thread of this process
    return t.user + t.system


def peak_rss_kb() -> int:
    """``VmHWM``, as an agent reports it: the peak of this address space. Not ``ru_maxrss``,
    which Linux carries over ``execve`` from the parent that forked this process (a bench
    process of 130 MB made every bare process look 130 MB)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    return 0


def report(marks: list[float], cpu_marks: list[float], rounds: int) -> int:
    """Print the one JSON line: median and 99th percentile period, CPU per round, and the
    process's peak resident memory (what Python and a Zenoh session take, with no numpy
    and no hobs)."""
    gaps = sorted(b - a for a, b in zip(marks[WARMUP:], marks[WARMUP + 1 :], strict=False))
    print(
        json.dumps(
            {
                "median": statistics.median(gaps),
                "p99": gaps[int(0.99 * len(gaps))],
                "cpu_per_round": (cpu_marks[1] - cpu_marks[0]) / (rounds - WARMUP),
                "peak_rss_kb": peak_rss_kb(),
            }
        )
    )
    return 0


def main() -> int:
    spec = json.loads(Path(sys.argv[2]).read_text())
    swarm, secure, m, hub = spec["swarm"], spec["secure"], len(spec["ports"]), spec.get("hub")
    routers = 1 if hub else 0

    def security(subject: str) -> Security | None:
        if not secure:
            return None
        place = Path(spec["creds"]) / subject
        ident = Identity(place / "cert.pem", place / "key.pem", place / "ca.pem")
        return Security(ident, access.policy(swarm, m, routers=routers))

    if sys.argv[1] == "router":
        listen = [endpoint(hub, secure=secure)]
        with zenoh.open(config(listen, [], security=security("router.0"), mode="router")):
            sys.stdin.read()
        return 0
    me = int(sys.argv[1])
    ports, neighbors, rounds = spec["ports"], spec["neighbors"][me], spec["rounds"]
    if hub:
        listen, connect, mode = [], [endpoint(hub, secure=secure)], "client"
    else:
        listen = [endpoint(ports[me], secure=secure)]
        connect, mode = [endpoint(p, secure=secure) for p in ports[:me]], "peer"
    conf = config(listen, connect, security=security(f"agent.{me + 1}"), mode=mode)
    payload = bytes(8 * spec.get("n", 6) + 24)
    prefix = f"hobs/{swarm}/agent"
    style = spec.get("style", "channels")
    if style != "channels":
        return variant(style, conf, spec, me, neighbors, rounds)
    with zenoh.open(conf) as session:
        subs = [
            session.declare_subscriber(f"{prefix}/{s + 1}/z/*/*", zenoh.handlers.FifoChannel(4096))
            for s in neighbors
        ]
        handlers = [sub.handler for sub in subs]
        time.sleep(spec.get("settle", 2.0))
        marks, cpu_marks = [], []
        block, express = zenoh.CongestionControl.BLOCK, spec.get("express", False)
        session.put(f"{prefix}/{me + 1}/z/1/0", payload, congestion_control=block, express=express)
        for k in range(1, rounds + 1):
            for h in handlers:
                h.recv()
            marks.append(time.perf_counter())
            if k == WARMUP or k == rounds:
                cpu_marks.append(cpu())
            session.put(
                f"{prefix}/{me + 1}/z/1/{k}",
                payload,
                congestion_control=block,
                express=express,
            )
        time.sleep(0.5)
        for sub in subs:
            sub.undeclare()
    return report(marks, cpu_marks, rounds)


def variant(style: str, conf, spec: dict, me: int, neighbors: list[int], rounds: int) -> int:
    """``callbacks``: one Zenoh callback (its own thread) per neighbour, the round completed
    and the next message sent on whichever thread brings the last one (as an agent does);
    ``inbox``: every neighbour puts to this process's own key, one channel, one thread."""
    import threading

    payload = bytes(8 * spec.get("n", 6) + 24)
    swarm = spec["swarm"]
    prefix = f"hobs/{swarm}/agent"
    block = zenoh.CongestionControl.BLOCK
    marks: list[float] = []
    cpu_marks: list[float] = []
    finished = threading.Event()
    with zenoh.open(conf) as session:
        if style == "inbox":
            pubs = [f"hobs/{swarm}/to/{s + 1}/z/{me + 1}" for s in neighbors]
            sub = session.declare_subscriber(
                f"hobs/{swarm}/to/{me + 1}/z/*/**", zenoh.handlers.FifoChannel(4096)
            )
            time.sleep(spec.get("settle", 2.0))
            for key in pubs:
                session.put(f"{key}/1/0", payload, congestion_control=block)
            for k in range(1, rounds + 1):
                for _ in neighbors:
                    sub.handler.recv()
                marks.append(time.perf_counter())
                if k == WARMUP or k == rounds:
                    cpu_marks.append(cpu())
                for key in pubs:
                    session.put(f"{key}/1/{k}", payload, congestion_control=block)
            time.sleep(0.5)
            sub.undeclare()
        else:
            lock = threading.Lock()
            got: dict[int, int] = {}

            def on(sample: zenoh.Sample) -> None:
                k = int(str(sample.key_expr).rsplit("/", 1)[1]) + 1
                sample.payload.to_bytes()
                with lock:
                    got[k] = got.get(k, 0) + 1
                    if got[k] < len(neighbors):
                        return
                    del got[k]
                    marks.append(time.perf_counter())
                    if k == WARMUP or k == rounds:
                        cpu_marks.append(cpu())
                    if k == rounds:
                        finished.set()
                        return
                    session.put(f"{prefix}/{me + 1}/z/1/{k}", payload, congestion_control=block)

            subs = [session.declare_subscriber(f"{prefix}/{s + 1}/z/*/*", on) for s in neighbors]
            time.sleep(spec.get("settle", 2.0))
            session.put(f"{prefix}/{me + 1}/z/1/0", payload, congestion_control=block)
            finished.wait(300)
            time.sleep(0.5)
            for s in subs:
                s.undeclare()
    return report(marks, cpu_marks, rounds)


if __name__ == "__main__":
    sys.exit(main())
