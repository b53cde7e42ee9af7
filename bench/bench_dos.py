"""Denial of service against a running swarm: what a reader's queries and a flood of
half-open connections cost it (issue 21, items 11 and 12).

``python bench/bench_dos.py [--part NAME ...] [--before DIR] [--pairs N]``; with ``--before
DIR`` (a checkout of the code before the fixes: ``git worktree add DIR COMMIT``, or ``git
archive COMMIT | tar -x -C DIR``) every swarm part runs that code and this tree's
alternately (``--after DIR``: another tree than this one), in one run, since the machine
is shared and noisy:

- ``status``: what one status costs to build and encode (agent 2 of ``paper.toml`` in the
  middle of a run, on the in-memory bus), and the fields every process has alone;
- ``arrival``: what a query costs the process it reaches, 300 a second for 10 s (plain
  TCP): a zenoh-python queryable that does nothing, hobs refusing it (the asker's rate
  used up), hobs answering it (its rate as it is: 50 a second answered, the rest refused);
- ``needs``: how many status queries a second the legitimate askers send one member, each
  run with its queries counted by second: ``hobs swarm up`` itself (its live view, and
  settling a lockstep run around a restart and a stop), ``hobs swarm watch``, ``hobs ls``
  and ``hobs get``; and what the members refused meanwhile (nothing, at ``QUERY_RATE``);
- ``flood``: a realtime swarm (``paper.toml``, 30 s, mutual TLS and the access policy)
  while a session with the observer's identity asks ``status/*/*`` (every status) 300 times a second for
  22 s, against the same run without it: agents restarted, their pauses, missed z, events
  without every estimate, the final error, and what the agents refused;
- ``accept``: 150 TCP connections that never start TLS on agent 1's port of a running
  secure swarm (with ``--insecure``: that never start Zenoh's own handshake), held 40 s and
  then closed: how long ``hobs get 1`` takes (with ``--timeout 10``), started every 2 s
  from the flood's start until 20 s after its end (the command's own time, its close
  included; the interpreter's start is not).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
PYTHON = sys.executable
PAPER = ROOT / "hobs" / "examples" / "paper.toml"
Row = Callable[[str, str], None]

COUNTED = textwrap.dedent("""
    import collections, json, os, sys, threading, time
    import hobs.node.bridge as bridge
    seen = collections.Counter()
    lock = threading.Lock()
    real = bridge.Link.get

    async def get(self, key, payload=None, timeout=1.0):
        with lock:
            seen[(int(time.monotonic()), key.split("/", 2)[-1])] += 1
        return await real(self, key, payload, timeout)

    bridge.Link.get = get
    from hobs.cli import main
    try:
        code = main(sys.argv[2:])
    finally:
        with open(sys.argv[1], "w") as f:
            json.dump([[s, k, n] for (s, k), n in seen.items()], f)
    sys.stdout.flush()
    os._exit(code)
""")
"""``python -c COUNTED OUT ARGS...``: ``hobs ARGS``, writing every query it made, by second
and key (below ``hobs/<swarm>/``), to OUT."""

PROBE = textwrap.dedent("""
    import contextlib, io, json, os, sys, time
    import zenoh, hobs.cli.inspect_cmds, hobs.node.bridge
    from hobs.cli import main
    started = time.monotonic()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        code = main(sys.argv[1:])
    took = time.monotonic() - started
    print(json.dumps({"code": code, "s": took, "err": err.getvalue().strip()[-160:]}), flush=True)
    os._exit(0)
""")
"""``python -c PROBE ARGS...``: ``hobs ARGS``, timed from just before it runs (imports done)."""

FLOODER = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    import zenoh
    from hobs.deploy import creds
    from hobs.node import session
    spec = json.loads(sys.argv[1])
    who = creds.identity(Path(spec["identity"]))
    conf = session.config([], spec["endpoints"], security=who.security())
    sent, answered = 0, [0]

    def on_reply(reply):
        answered[0] += reply.ok is not None

    with zenoh.open(conf) as s:
        time.sleep(1.0)
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < spec["seconds"]:
            for _ in range(int(elapsed * spec["rate"]) - sent):
                s.get(spec["key"], on_reply, timeout=1.0)
                sent += 1
            time.sleep(0.001)
        time.sleep(1.2)
    print(json.dumps({"sent": sent, "answered": answered[0]}), flush=True)
""")
"""``python -c FLOODER SPEC``: a plain Zenoh session with a swarm identity that asks
``key`` ``rate`` times a second for ``seconds`` without waiting for the answers (it does not
name its session, as hobs's own sessions do)."""


QUERIED = textwrap.dedent("""
    import asyncio, json, os, sys
    import zenoh
    from hobs.node import session
    kind, port = sys.argv[1], int(sys.argv[2])
    conf = session.config([session.endpoint(port)], [])
    key = "hobs/x/status/router/1"

    def cpu():
        t = os.times()
        return t.user + t.system

    def measure():
        print("ready", flush=True)
        sys.stdin.readline()
        start = cpu()
        sys.stdin.readline()
        print(json.dumps({"cpu": cpu() - start}), flush=True)

    if kind == "bare":
        with zenoh.open(conf) as s:
            q = s.declare_queryable(key, zenoh.handlers.Callback(lambda q: None))
            measure()
            q.undeclare()
    else:
        from hobs.node.bridge import Link
        from hobs.node.port import Port
        from hobs.protocol.control import RouterStatus
        from hobs.protocol.messages import ControlWire

        async def main():
            async with Link(conf) as link:
                port = Port(link, ControlWire("x"), "router", 1)
                if kind == "refused":
                    port.queries.clock = lambda: 0.0
                    for _ in range(port.queries.burst):
                        port.queries.admit(None)
                port.serve_status(lambda common: RouterStatus(**common))
                await asyncio.get_running_loop().run_in_executor(None, measure)

        asyncio.run(main())
""")
"""``python -c QUERIED KIND PORT``: a process answering ``status/router/1`` queries (``bare``:
a zenoh-python queryable that does nothing; ``refused``: hobs, the asker's rate used up;
``admitted``: hobs, its rate as it is), printing the CPU it spent between two lines of
stdin."""


def env_for(tree: Path, registry: Path) -> dict[str, str]:
    """The environment that runs ``tree``'s hobs (members inherit it)."""
    return {
        **os.environ,
        "PYTHONPATH": str(tree),
        "HOBS_RUNTIME_DIR": str(registry),
        "PYTHONUNBUFFERED": "1",
    }


AFTER = [ROOT]
"""The code measured as "after": this tree, unless ``--after DIR`` says otherwise."""


def trees(before: Path | None) -> list[tuple[str, Path]]:
    return ([("before", before)] if before else []) + [("after", AFTER[0])]


@contextlib.contextmanager
def swarm_up(
    tree: Path, work: Path, *args: str
) -> Iterator[tuple[subprocess.Popen, dict, dict[str, str], Path]]:
    """``hobs swarm up paper.toml --json ARGS`` of ``tree`` in the background, once every
    member's pid is known: ``(process, registry entry, environment, run directory)``;
    stopped and reaped afterwards, whatever happens."""
    name = f"d{uuid.uuid4().hex[:8]}"
    out = work / name
    env = env_for(tree, work / "registry")
    cmd = [PYTHON, "-m", "hobs", "swarm", "up", str(PAPER), "--swarm", name, "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--json", "--no-figures", *args],
        cwd=tree,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    entry_path = work / "registry" / f"{name}.json"
    try:
        deadline = time.monotonic() + 120
        entry: dict = {}
        while time.monotonic() < deadline and proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                entry = json.loads(entry_path.read_text())
                if entry.get("pids") and all(entry["pids"].values()):
                    break
            time.sleep(0.1)
        else:
            raise RuntimeError(f"the swarm did not come up: {proc.stderr.read()[-2000:]}")
        yield proc, entry, env, out
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def summary_of(proc: subprocess.Popen, timeout: float = 300) -> dict:
    """The summary a ``swarm up --json`` prints when its run ends."""
    stdout, stderr = proc.communicate(timeout=timeout)
    if not stdout.strip():
        raise RuntimeError(f"swarm failed ({proc.returncode}):\n{stderr[-2000:]}")
    return json.loads(stdout)


def final_statuses(out: Path, role: str = "agent") -> dict[str, dict]:
    """The last status each member of ``role`` left (``RUN/logs/*.status.json``)."""
    found = {}
    for path in sorted((out / "logs").glob(f"{role}-*.status.json")):
        with contextlib.suppress(ValueError, OSError):
            found[path.name.split(".")[0]] = json.loads(path.read_text())
    return found


# -- status -----------------------------------------------------------------------------
def part_status(row: Row) -> None:
    import asyncio

    from tests.conftest import example
    from tests.memswarm import MemorySwarm, until

    async def measure() -> tuple[float, float, float, int]:
        swarm = MemorySwarm(example("paper", run={"duration": 8.0}))
        swarm.start()
        try:
            await until(lambda: (1, 5) in swarm.estimates, 120)
            port = swarm.ports["agent/2"]
            provider = port._status_provider
            assert provider is not None
            builds, encodes, commons, size = [], [], [], 0
            for _ in range(400):  # the loop is held: nothing else runs meanwhile
                t0 = time.perf_counter()
                common = port.common_status()
                t1 = time.perf_counter()
                status = provider(common)
                t2 = time.perf_counter()
                size = len(port.encode(status))
                t3 = time.perf_counter()
                commons.append(t1 - t0)
                builds.append(t2 - t0)
                encodes.append(t3 - t2)
            return (
                statistics.median(builds),
                statistics.median(encodes),
                statistics.median(commons),
                size,
            )
        finally:
            await swarm.close()

    build, encode, common, size = asyncio.run(measure())
    row(
        "status of agent 2 (paper.toml, mid-run): build + encode, median of 400",
        f"{(build + encode) * 1e6:.0f} us = {build * 1e6:.0f} + {encode * 1e6:.0f} us "
        f"(of the build, the common fields {common * 1e6:.0f} us); {size} bytes",
    )


def part_arrival(row: Row, rate: float = 300.0, seconds: float = 10.0) -> None:
    """What a query costs the process it reaches, by CPU over ``seconds`` of ``rate``
    queries a second from another process (plain TCP, no policy)."""
    import zenoh

    from hobs.node import session

    for kind in ("bare", "refused", "admitted"):
        port = session.free_ports(1)[0]
        member = subprocess.Popen(
            [PYTHON, "-c", QUERIED, kind, str(port)],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert member.stdout.readline().strip() == "ready"
            with zenoh.open(session.config([], [session.endpoint(port)])) as asker:
                time.sleep(1.5)
                member.stdin.write("go\n")
                member.stdin.flush()
                start, sent = time.monotonic(), 0
                while (elapsed := time.monotonic() - start) < seconds:
                    for _ in range(int(elapsed * rate) - sent):
                        asker.get("hobs/x/status/router/1", lambda reply: None, timeout=1.0)
                        sent += 1
                    time.sleep(0.001)
                member.stdin.write("stop\n")
                member.stdin.flush()
                cpu = json.loads(member.stdout.readline())["cpu"]
        finally:
            member.stdin.close()
            try:
                member.wait(timeout=20)
            except subprocess.TimeoutExpired:
                member.kill()
                member.wait()
        row(
            f"a query reaching a process, {kind} ({rate:.0f} a second for {seconds:.0f} s)",
            f"{cpu / sent * 1e6:.0f} us of its CPU each ({sent} queries)",
        )


# -- needs ------------------------------------------------------------------------------
def busiest(path: Path, member: str) -> tuple[int, int]:
    """``(status queries in the busiest second, seconds with any)`` that reached ``member``
    (``role/id``) from one counted command."""
    role, _ = member.split("/")
    reach = {"**", "status/**", "status/*/*", f"status/{role}/*", f"status/{member}"}
    per_second: dict[int, int] = {}
    for second, key, n in json.loads(path.read_text()):
        if key in reach:
            per_second[second] = per_second.get(second, 0) + n
    return max(per_second.values(), default=0), len(per_second)


def refused_by_members(out: Path) -> int:
    return sum(
        s.get("queries", {}).get("refused", 0)
        for role in ("agent", "plant", "topology", "recorder")
        for s in final_statuses(out, role).values()
    )


def part_needs(work: Path, row: Row) -> None:
    env = env_for(ROOT, work / "registry")
    name = f"n{uuid.uuid4().hex[:8]}"
    counted = work / f"{name}.queries.json"
    run = ["--swarm", name, "--out", str(work / name), "--mode", "lockstep", "--duration", "20"]
    faults = ["--restart", "2@5", "--stop", "3@9", "--cont", "3@10"]
    subprocess.run(
        [PYTHON, "-c", COUNTED, str(counted), "swarm", "up", str(PAPER), *run, *faults],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=600,
    )
    peak, seconds = busiest(counted, "agent/1")
    row(
        "hobs swarm up, lockstep, live view, restart 2@5, stop 3@9, cont 3@10",
        f"busiest second {peak} status queries to agent 1 (of {seconds} s asking); "
        f"the members refused {refused_by_members(work / name)}",
    )
    with swarm_up(ROOT, work, "--duration", "30") as (proc, entry, env, out):
        swarm = entry["swarm"]
        for label, args, seconds_ in (
            ("hobs swarm watch, 8 s", ["swarm", "watch", "--swarm", swarm, "--json"], 8.0),
            ("hobs ls", ["ls", "--swarm", swarm], None),
            ("hobs get 1", ["get", "1", "--swarm", swarm], None),
        ):
            path = work / f"{swarm}-{label.split()[1]}.queries.json"
            p = subprocess.Popen(
                [PYTHON, "-c", COUNTED, str(path), *args],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            try:
                if seconds_ is not None:
                    time.sleep(seconds_)
                    p.send_signal(signal.SIGINT)
                p.wait(timeout=60)
            finally:
                if p.poll() is None:
                    p.kill()
                    p.wait()
            peak, seconds = busiest(path, "agent/1")
            row(label, f"busiest second {peak} status queries to agent 1 (of {seconds} s)")
        summary_of(proc)
        row("  (the realtime run's members refused)", f"{refused_by_members(out)} queries")


# -- flood ------------------------------------------------------------------------------
def flood_run(tree: Path, work: Path, flood: bool) -> dict:
    """One realtime run of ``tree``, with or without the observer's flood of status
    queries (300 a second for 22 s from 2 s after every member is up)."""
    flooder = None
    with swarm_up(tree, work, "--duration", "30") as (proc, entry, _env, out):
        if flood:
            time.sleep(2.0)
            spec = {
                "identity": str(out / "creds" / "observer"),
                "endpoints": entry["endpoints"],
                "key": f"hobs/{entry['swarm']}/status/*/*",
                "rate": 300.0,
                "seconds": 22.0,
            }
            flooder = subprocess.Popen(
                [PYTHON, "-c", FLOODER, json.dumps(spec)],
                cwd=ROOT,
                env=env_for(ROOT, work / "registry"),
                stdout=subprocess.PIPE,
                text=True,
            )
        try:
            summary = summary_of(proc)
        finally:
            if flooder is not None:
                try:
                    flooder.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    flooder.kill()
                    flooder.wait()
    members = json.loads((out / "processes.json").read_text())
    agents = final_statuses(out)
    m = summary["m"]
    reporting = summary.get("agents_reporting", [])
    events = round(summary["duration"] / summary["T"])
    return {
        "restarts": sum(v["starts"] - 1 for k, v in members.items() if k.startswith("agent/")),
        "pauses": sum(a["pauses"] for a in agents.values()),
        "missing_z": sum(a["missing"] for a in agents.values()),
        "estimates_missing": sum(m - n for n in reporting) + m * max(0, events - len(reporting)),
        "error": summary["final_relative_error"],
        "refused": sum(a.get("queries", {}).get("refused", 0) for a in agents.values()),
        "builds": sum(a.get("queries", {}).get("status_builds", 0) for a in agents.values()),
        "cpu_s": sum(a["cpu_s"] for a in agents.values()),
        "flood": json.loads(flooder.stdout.read()) if flooder is not None else None,
        "warnings": sorted({w["kind"] for w in summary.get("warnings", [])}),
    }


def part_flood(work: Path, row: Row, before: Path | None, pairs: int) -> None:
    runs: dict[tuple[str, bool], list[dict]] = {}
    for _ in range(pairs):
        for label, tree in trees(before):
            for flood in (False, True):
                result = flood_run(tree, work, flood)
                runs.setdefault((label, flood), []).append(result)
                print(f"    {label}, {'flood' if flood else 'control'}: {result}", flush=True)
    for (label, flood), results in runs.items():
        shown = "; ".join(
            f"{r['restarts']} agents restarted, {r['pauses']} pauses, {r['missing_z']} missed z, "
            f"{r['estimates_missing']} estimates missing, error {r['error']:.1e}"
            + (
                f", refused {r['refused']} of {r['flood']['sent']}"
                if flood and label == "after"
                else ""
            )
            for r in results
        )
        row(f"realtime m = 3, {label}, {'observer flood 300/s' if flood else 'no flood'}", shown)


# -- accept -----------------------------------------------------------------------------
def probe(tree: Path, env: dict[str, str], swarm: str) -> dict:
    done = subprocess.run(
        [PYTHON, "-c", PROBE, "get", "1", "--swarm", swarm, "--json", "--timeout", "10"],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    try:
        return json.loads(done.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"code": done.returncode, "s": float("nan"), "err": done.stderr[-160:]}


def accept_run(tree: Path, work: Path, insecure: bool, n: int = 150) -> list[tuple[float, dict]]:
    """``hobs get 1`` started every 2 s (each in its own process, overlapping) while ``n``
    idle connections sit on agent 1's port, held 40 s and then closed, and for 20 s
    after: ``(seconds since the flood began, result)``, the first one before it."""
    args = ["--duration", "120", *(["--insecure"] if insecure else [])]
    results: list[tuple[float, dict]] = []
    with swarm_up(tree, work, *args) as (_proc, entry, env, _out):
        time.sleep(3.0)
        results.append((-1.0, probe(tree, env, entry["swarm"])))
        port = int(entry["members"]["agent/1"].rsplit(":", 1)[1])
        idle: list[socket.socket] = []
        probes: list[threading.Thread] = []
        try:
            for _ in range(n):
                idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
            began = time.monotonic()
            for k in range(31):
                time.sleep(max(0.0, began + 2.0 * k - time.monotonic()))
                if idle and k * 2.0 >= 40.0:
                    for s in idle:
                        s.close()
                    idle.clear()

                def one(at: float = 2.0 * k) -> None:
                    results.append((at, probe(tree, env, entry["swarm"])))

                probes.append(threading.Thread(target=one))
                probes[-1].start()
        finally:
            for thread in probes:
                thread.join()
            for s in idle:
                s.close()
    return sorted(results, key=lambda r: r[0])


def part_accept(work: Path, row: Row, before: Path | None, pairs: int) -> None:
    for insecure in (False, True):
        for _ in range(pairs):
            for label, tree in trees(before):
                results = accept_run(tree, work, insecure)
                control = results[0][1]
                during = results[1:]
                failed = [t for t, r in during if r["code"] != 0]
                slowest = max((r["s"] for _, r in during if r["code"] == 0), default=float("nan"))
                print(f"    {label}, {'insecure' if insecure else 'secure'}:", flush=True)
                for t, r in results:
                    print(f"      t = {t:5.1f} s: {r}", flush=True)
                window = f", started at {min(failed):.0f}-{max(failed):.0f} s" if failed else ""
                row(
                    f"150 idle connections on agent 1, {'insecure' if insecure else 'secure'}, "
                    f"{label}: hobs get 1",
                    f"{len(failed)} of {len(during)} did not answer within 10 s{window}; the "
                    f"slowest that did {slowest:.1f} s; without the flood {control['s']:.1f} s",
                )


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parts = ("status", "arrival", "needs", "flood", "accept")
    parser.add_argument("--part", action="append", choices=parts, help="(default: all)")
    parser.add_argument("--before", type=Path, help="the code before the fixes, to compare")
    parser.add_argument("--after", type=Path, help="the code after them (default: this tree)")
    parser.add_argument("--pairs", type=int, default=2, help="before/after pairs (default 2)")
    args = parser.parse_args()
    if args.after is not None:
        AFTER[0] = args.after.resolve()
    work = Path(tempfile.mkdtemp(prefix="hobs-dos-"))
    rows: list[tuple[str, str]] = []

    def row(what: str, measured: str) -> None:
        rows.append((what, measured))
        print(f"{what}: {measured}", flush=True)

    for part in args.part or parts:
        if part == "status":
            part_status(row)
        elif part == "arrival":
            part_arrival(row)
        elif part == "needs":
            part_needs(work, row)
        elif part == "flood":
            part_flood(work, row, args.before, args.pairs)
        else:
            part_accept(work, row, args.before, args.pairs)
    print("\n| measured | value |\n|---|---|")
    for what, measured in rows:
        print(f"| {what} | {measured} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
