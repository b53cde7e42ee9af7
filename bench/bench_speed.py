"""The hot path and the idle path against what Zenoh itself costs (the speed issue).

``python bench/bench_speed.py [--part NAME ...] [--quick]``; every ratio is measured side by
side in the same run, since the machine is shared and noisy:

- ``floor``: the bare exchange among m processes (``bench/bare_exchange.py``: no hobs code in
  the loop) in the swarm's pattern (m = 3 all to all, m = 10 and 30 a bidirectional ring),
  over the swarm's transport (TLS and its access policy), and its CPU per round;
- ``lockstep``: the lockstep iteration period of a swarm for the same m and pattern, right
  after its floor, and an agent's CPU per iteration (user + system, every thread);
- ``realtime``: m = 10, q = 45 at tau = 0.5, 0.2, 0.1 s (and smaller, until a slot is missed),
  m = 3 and m = 30 likewise: misses, final relative error and empirical rate of each run;
- ``load``: realtime m = 10, q = 45, tau = 0.5 s with a CPU hog busy on one core;
- ``scale``: realtime m = 30, q = 20, tau = 0.5 s, h = 0.01 on the ring, against the
  simulator's error; start-up time and resident memory per agent of each swarm;
- ``idle``: an agent's CPU per simulated second with no iteration due, for m = 3, 10, 30;
- ``handlers``: the bare exchange for m = 3 three ways, twice each, alternating: blocking
  receives on one channel per neighbour (the floor), one Zenoh callback thread per
  neighbour completing the round on whichever brings the last z (an agent's way), and one
  inbox key per process that every neighbour puts to (one channel, one thread);
- ``inline``: the Python of one lockstep iteration in one quiet process, no Zenoh: agent 2
  of ``paper.toml`` (two neighbours) decoding their two z, its node's step and encoding
  its next z, against a stand-in port that only counts the puts.

From ``HUB_FROM`` agents on a swarm is laid out as a hub (every member a client of one Zenoh
router) unless told otherwise; there every part runs both layouts, each against the floor of
its own layout (the bare exchange through one router, or peer to peer). The hobs sources are
compiled to bytecode first (``compileall``), as a normal install leaves them: a process
started with ``PYTHONDONTWRITEBYTECODE`` would otherwise compile them at every start.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
PYTHON = sys.executable
BARE = ROOT / "bench" / "bare_exchange.py"


def ring(m: int) -> list[list[int]]:
    """Each process's neighbours (0-based): all others for m <= 3, else i - 1 and i + 1."""
    if m <= 3:
        return [[s for s in range(m) if s != i] for i in range(m)]
    return [[(i - 1) % m, (i + 1) % m] for i in range(m)]


def floor(
    m: int,
    rounds: int,
    work: Path,
    secure: bool = True,
    express: bool = False,
    hub: bool = False,
    style: str = "channels",
) -> dict:
    """The bare exchange among m processes: median period and CPU per round over processes.
    With ``hub``, the processes are clients of one Zenoh router (a process of its own)."""
    from hobs.deploy import creds
    from hobs.node.session import free_ports

    swarm = f"f{uuid.uuid4().hex[:8]}"
    place = work / swarm
    if secure:
        creds.init(place, swarm, m, routers=1 if hub else 0)
    ports = free_ports(m + 1)
    spec = {
        "ports": ports[:m],
        "hub": ports[m] if hub else None,
        "neighbors": ring(m),
        "rounds": rounds,
        "swarm": swarm,
        "secure": secure,
        "creds": str(creds.directory(place)),
        "settle": 1.5 + 0.1 * m,
        "express": express,
        "style": style,
    }
    (work / f"{swarm}.json").write_text(json.dumps(spec))
    router = None
    if hub:
        router = subprocess.Popen(
            [PYTHON, str(BARE), "router", str(work / f"{swarm}.json")], stdin=subprocess.PIPE
        )
        time.sleep(1.0)
    procs = [
        subprocess.Popen(
            [PYTHON, str(BARE), str(i), str(work / f"{swarm}.json")],
            stdout=subprocess.PIPE,
            text=True,
            env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
        )
        for i in range(m)
    ]
    try:
        outs = [json.loads(p.communicate(timeout=300)[0]) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        if router is not None:
            router.communicate(timeout=30)
    return {
        "period": statistics.median(o["median"] for o in outs),
        "p99": statistics.median(o["p99"] for o in outs),
        "cpu_per_round": statistics.median(o["cpu_per_round"] for o in outs),
        "peak_rss_mb": statistics.median(o["peak_rss_kb"] for o in outs) / 1024,
        "peak_rss_max_mb": max(o["peak_rss_kb"] for o in outs) / 1024,
    }


def oscillators(
    m: int, q: int, tau: float, h: float, duration: float, path: Path, name: str
) -> Path:
    """m agents; for m > 3 on a bidirectional ring (for m = 3 all to all); the plant is 5
    oscillators (2 for m < 5), each agent sees one coordinate."""
    blocks = 5 if m >= 5 else 2
    n = 2 * blocks
    A = [[0.0] * n for _ in range(n)]
    for b in range(blocks):
        w = 1.0 + 0.37 * b
        A[2 * b][2 * b] = A[2 * b + 1][2 * b + 1] = 0.02
        A[2 * b][2 * b + 1], A[2 * b + 1][2 * b] = w, -w
    lines = [
        f'name = "{name}"',
        "[system]",
        f"A = {A}",
        f"x0 = {[1.0 - 0.1 * i for i in range(n)]}",
    ]
    for i in range(m):
        c = [0] * n
        c[i % n] = 1
        if m < n:  # each agent sees more than one coordinate, so that together they see all
            c[(i + m) % n] = 1
        lines += ["[[agents]]", f"C = [{c}]"]
    neighbors = [sorted({i + 1, *(s + 1 for s in ns)}) for i, ns in enumerate(ring(m))]
    lines += [
        "[observer]",
        "T = 1.0",
        f"tau = {tau}",
        f"q = {q}",
        "omega = 1.5",
        f"h = {h}",
        "[graph]",
        f"neighbors = {neighbors}",
        "[run]",
        f"duration = {duration}",
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def swarm(config: Path, work: Path, *args: str, timeout: float = 600) -> dict:
    """One ``hobs swarm up --json`` run: its summary, each agent's final figures, and the
    agents' memory a few seconds into the run (``memory``)."""
    name = f"b{uuid.uuid4().hex[:8]}"
    out = work / name
    env = {**os.environ, "HOBS_RUNTIME_DIR": str(work / "registry")}
    cmd = [PYTHON, "-m", "hobs", "swarm", "up", str(config), "--swarm", name, "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--json", "--no-figures", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    memory: dict[str, float] = {}
    sampler = threading.Thread(
        target=_sample_memory, args=(work / "registry" / f"{name}.json", proc, memory), daemon=True
    )
    sampler.start()
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    sampler.join(timeout=5)
    if proc.returncode != 0:
        raise RuntimeError(f"swarm failed ({proc.returncode}):\n{stderr[-3000:]}")
    summary = json.loads(stdout)
    agents = {}
    for path in sorted((out / "logs").glob("agent-*.status.json")):
        with contextlib.suppress(ValueError, OSError):
            agents[path.stem.split(".")[0]] = json.loads(path.read_text())
    return {"summary": summary, "agents": agents, "out": out, "memory": memory}


def _sample_memory(entry: Path, proc: subprocess.Popen, into: dict[str, float]) -> None:
    """Three seconds after the swarm is up, its agents' resident memory from
    ``/proc/PID/smaps_rollup`` in MB: the largest RSS, and the mean PSS (shared pages
    divided among the processes sharing them) and USS (pages of its own only)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        with contextlib.suppress(OSError, ValueError):
            pids = [v for k, v in json.loads(entry.read_text())["pids"].items() if k[:5] == "agent"]
            if pids and all(pids):
                break
        time.sleep(0.1)
    else:
        return
    time.sleep(3.0)
    rows = []
    for pid in pids:
        with contextlib.suppress(OSError):
            fields = {}
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
                key, value, *_ = line.split()
                fields[key.rstrip(":")] = int(value) / 1024
            rows.append(fields)
    if rows:
        into["rss"] = max(r["Rss"] for r in rows)
        into["pss"] = statistics.mean(r["Pss"] for r in rows)
        into["uss"] = statistics.mean(r["Private_Clean"] + r["Private_Dirty"] for r in rows)


def simulated_error(config: Path) -> float:
    from hobs import api

    return float(api.simulate(config).summary["final_relative_error"])


def realtime(config: Path, work: Path, *args: str) -> dict:
    """A realtime run and what it is judged by: missed z (a neighbour's z not in by its
    slot's deadline), final relative error against the simulator's, empirical rate, start-up
    time, the agents' peak memory, and the share of the cores the hypervisor took away
    during the run (``steal``: this machine is a shared virtual one)."""
    before = stolen()
    run = swarm(config, work, *args)
    steal = stolen()
    summary, agents = run["summary"], run["agents"].values()
    return {
        "steal": (steal[0] - before[0]) / max(steal[1] - before[1], 1),
        "missed": sum(a["missing"] for a in agents),
        "late": sum(a["late"] for a in agents),
        "samples_missing": sum(a["counts"].get("samples_missing", 0) for a in agents),
        "error": summary["final_relative_error"],
        "simulated": simulated_error(config),
        "rate": summary["empirical_rate"],
        "startup": summary["wall"]["startup_s"],
        "rss_kb": max(a["peak_rss_kb"] for a in agents),
        "memory": run["memory"],
    }


def imported_rss_mb() -> float:
    """The resident memory of a Python that has imported what every agent needs, and no
    more: the floor of an agent's RSS before it opens a session."""
    code = (
        "import numpy, zenoh, msgpack, asyncio; from pathlib import Path; "
        "print(next(l.split()[1] for l in Path('/proc/self/status').read_text().splitlines()"
        " if l.startswith('VmRSS')))"
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    out = subprocess.run([PYTHON, "-c", code], capture_output=True, text=True, env=env, check=True)
    return int(out.stdout) / 1024


def inline_cost(q: int = 400, repeats: int = 15) -> tuple[float, float]:
    """Median microseconds of an iteration's Python in this quiet process: decoding the two
    neighbours' z of agent 2 of ``paper.toml`` (``Wire.reader``, as its port does), and
    its shell and node taking them, stepping and encoding the next z (the put is a
    stand-in)."""
    import numpy as np

    import hobs.config
    from hobs.agent.process import AgentSettings, AgentShell
    from hobs.core.design import build
    from hobs.protocol.keys import Keys
    from hobs.protocol.messages import GraphUpdate, GraphVersion, Wire, Z

    text = (ROOT / "hobs" / "examples" / "paper.toml").read_text().replace("q = 45", f"q = {q}")
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(text)
    design = build(hobs.config.load(Path(f.name)))
    os.unlink(f.name)

    class StandIn:
        keys, mode, last_beat = Keys("bench"), "lockstep", None
        wire, lock, puts = Wire.of("bench", design), threading.RLock(), 0

        def publish_payload(self, key: str, payload: bytes, **_: object) -> None:
            self.puts += 1

        def publish(self, key: str, msg: object, **_: object) -> bytes:
            self.puts += 1
            return b""

        def on_loop(self, fn: object, *args: object) -> None:
            pass

        def subscribe(self, *args: object, **kwargs: object) -> None:
            pass

        def fail(self, why: str) -> None:
            raise RuntimeError(why)

    def once() -> tuple[float, float]:
        port = StandIn()
        shell = AgentShell(port, design, AgentSettings(agent=2))  # type: ignore[arg-type]
        graph = GraphVersion(1, 0.0, [[1, 2], [1, 2, 3], [2, 3]], [], "bench")
        shell.node.on_graph(GraphUpdate([graph], horizon=1e9))
        shell.node.start([1, 2, 3])
        shell.node.on_samples(0, np.zeros((design.event_samples, 1)))
        wire, read = port.wire, port.wire.reader(Z)
        sent = [
            [(port.keys.z(s, 1, k), wire.z(s, 1, k, 0.5, np.full(design.n, s / 7))) for s in (1, 3)]
            for k in range(q - 1)
        ]
        t0 = time.perf_counter()
        got = [[read(key, payload) for key, payload in pair] for pair in sent]
        t1 = time.perf_counter()
        for pair in got:
            for msg in pair:
                shell.on_z(msg)
        t2 = time.perf_counter()
        assert shell.node.counts["iterations"] == q - 1 and port.puts == q
        return (t1 - t0) / (q - 1) * 1e6, (t2 - t1) / (q - 1) * 1e6

    runs = [once() for _ in range(repeats)]
    return statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)


def describe(run: dict) -> str:
    def num(x: float | None, spec: str) -> str:
        return "none" if x is None else format(x, spec)

    return (
        f"{run['missed']} missed z, {run['late']} late; rel. error {num(run['error'], '.1e')} "
        f"(sim. {num(run['simulated'], '.1e')}), rate {num(run['rate'], '.2f')}/s; "
        f"steal {100 * run['steal']:.1f}%"
    )


def stolen() -> tuple[int, int]:
    """Clock ticks of every core so far: stolen by the hypervisor, and in all."""
    ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return ticks[7], sum(ticks)


def layouts(m: int) -> list[str]:
    """The layouts measured for m agents: the one a swarm gets by default, first."""
    from hobs.deploy.swarm import HUB_FROM

    return ["hub", "mesh"] if m >= HUB_FROM else ["mesh"]


def idle_cpu(m: int, work: Path, links: str = "mesh", seconds: float = 4.0) -> float:
    """An agent's CPU per simulated second while no iteration is due: the first event of a
    run with T = 20 s, tau = 0.5 s (samples at h = 0.01 still come and are observed),
    measured from outside over ``seconds`` of wall time, the median over agents."""
    cfg = oscillators(m, 20, 0.5, 0.01, 20.0, work / f"idle{m}.toml", f"idle{m}")
    text = cfg.read_text().replace("T = 1.0", "T = 20.0")
    cfg.write_text(text)
    name = f"b{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "HOBS_RUNTIME_DIR": str(work / "registry")}
    cmd = [
        PYTHON,
        "-m",
        "hobs",
        "swarm",
        "up",
        str(cfg),
        "--swarm",
        name,
        "--quiet",
        "--links",
        links,
    ]
    proc = subprocess.Popen(
        [*cmd, "--out", str(work / name), "--no-figures"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        pids = []
        for _ in range(200):
            time.sleep(0.1)
            with contextlib.suppress(ValueError, OSError):
                info = json.loads((work / "registry" / f"{name}.json").read_text())
                pids = [v for k, v in info.get("pids", {}).items() if k.startswith("agent/")]
                if len(pids) == m:
                    break
        time.sleep(3.0)
        before = {p: ticks(p) for p in pids}
        time.sleep(seconds)
        after = {p: ticks(p) for p in pids}
    finally:
        proc.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=30)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    hz = os.sysconf("SC_CLK_TCK")
    per = [(after[p] - before[p]) / hz / seconds for p in pids if p in after]
    return statistics.median(per)


def ticks(pid: int) -> int:
    """User + system clock ticks of a process, all its threads."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


class Hog:
    """A process that keeps one core busy until stopped."""

    def __enter__(self) -> Hog:
        self.proc = subprocess.Popen([PYTHON, "-c", "while True: pass"])
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait()


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parts = ("floor", "lockstep", "realtime", "load", "scale", "idle", "handlers", "inline")
    parser.add_argument("--part", action="append", choices=parts, help="(default: all)")
    parser.add_argument("--quick", action="store_true", help="fewer rounds, shorter runs")
    parser.add_argument("--m", type=int, action="append", help="only these m (default 3 10 30)")
    args = parser.parse_args()
    subprocess.run([PYTHON, "-m", "compileall", "-q", str(ROOT / "hobs")], check=True)
    chosen = args.part or list(parts)
    sizes = args.m or [3, 10, 30]
    work = Path(tempfile.mkdtemp(prefix="hobs-speed-"))
    rounds = 600 if args.quick else 2000
    rows: list[tuple[str, str, str, str]] = []

    def row(what: str, measured: str, limit: str = "-", ok: bool | str | None = None) -> None:
        status = (
            "info" if ok is None else ok if isinstance(ok, str) else ("MET" if ok else "NOT MET")
        )
        rows.append((what, measured, limit, status))
        print(f"{what:58s} {measured:52s} {limit:14s} {status}", flush=True)

    if "floor" in chosen or "lockstep" in chosen:
        for m in sizes:
            for links in layouts(m):
                bare = floor(m, rounds, work, hub=links == "hub")
                how = f"{'all to all' if m <= 3 else 'ring'}, {links}, TLS + policy"
                row(
                    f"bare exchange, m = {m} ({how})",
                    f"{bare['period'] * 1e6:.0f} us a round (p99 {bare['p99'] * 1e6:.0f}), "
                    f"cpu {bare['cpu_per_round'] * 1e6:.0f} us",
                )
                if "lockstep" not in chosen:
                    continue
                q = 200 if args.quick else 400
                cfg = oscillators(m, q, 0.5, 0.05, 3.0, work / f"lock{m}.toml", f"lock{m}")
                run = swarm(cfg, work, "--mode", "lockstep", "--links", links)
                period = statistics.median(
                    a["iteration_period_s"]["p50"] for a in run["agents"].values()
                )
                cpu = statistics.median(a["cpu_per_iteration_s"] for a in run["agents"].values())
                row(
                    f"lockstep iteration period, m = {m}, {links}",
                    f"{period * 1e6:.0f} us = {period / bare['period']:.2f} x floor",
                    "<= 1.5 x",
                    period <= 1.5 * bare["period"],
                )
                row(
                    f"agent cpu per iteration, m = {m}, {links}",
                    f"{cpu * 1e6:.0f} us = {cpu / bare['cpu_per_round']:.2f} x bare",
                    "<= 1.5 x",
                    cpu <= 1.5 * bare["cpu_per_round"],
                )

    if "realtime" in chosen:
        duration = 10.0 if args.quick else 20.0  # the simulator: m = 10 at 3e-13 by t = 20
        for m in sizes:
            q = 20 if m >= 30 else 45
            smallest = None
            for tau in (0.5, 0.2, 0.1, 0.05, 0.02):
                name = f"rt{m}"
                cfg = oscillators(m, q, tau, 0.01, duration, work / f"rt{m}-{tau}.toml", name)
                run = realtime(cfg, work)
                ok = run["missed"] == 0 and run["error"] is not None
                limit, met = ("0 missed", ok) if (m == 10 and tau == 0.1) else ("-", None)
                row(f"realtime m = {m}, q = {q}, tau = {tau} s", describe(run), limit, met)
                if not ok:
                    break
                smallest = tau
            row(
                f"realtime m = {m}, q = {q}: smallest tau with no missed slot",
                f"{smallest} s" if smallest is not None else f"none down to {tau} s",
            )

    if "load" in chosen:
        cfg = oscillators(10, 45, 0.5, 0.01, 20.0, work / "load10.toml", "load10")
        with Hog():
            run = realtime(cfg, work)
        row(
            "realtime m = 10, q = 45, tau = 0.5 s, a CPU hog on one core",
            describe(run),
            "< 1e-9 rel.",
            (run["error"] or 1.0) < 1e-9,
        )

    if "scale" in chosen:
        cfg = oscillators(30, 20, 0.5, 0.01, 20.0, work / "scale30.toml", "scale30")
        for links, spawn in [(links, "fork") for links in layouts(30)] + [("hub", "exec")]:
            run = realtime(cfg, work, "--links", links, "--spawn", spawn)
            how = f"{links}, {spawn}"
            row(
                f"realtime m = 30, q = 20, tau = 0.5 s, h = 0.01 (ring), {how}",
                describe(run),
                "0 missed, <= 10 x sim.",
                f"error {'MET' if (run['error'] or 1.0) <= 10 * run['simulated'] else 'NOT MET'}"
                f", misses {'MET' if run['missed'] == 0 else 'NOT MET'}",
            )
            up = run["startup"]
            row(f"30 agents up and connected, {how}", f"{up:.2f} s", "< 3 s", up < 3)
            mem = run["memory"]
            row(
                f"memory per agent, m = 30, {how}: RSS max / PSS / USS mean",
                f"{mem.get('rss', 0):.0f} / {mem.get('pss', 0):.1f} / {mem.get('uss', 0):.1f} MB"
                f" (peak RSS {run['rss_kb'] / 1024:.0f} MB)",
                "<= 40 MB",
                f"PSS {'MET' if mem.get('pss', 1e9) <= 40 else 'NOT MET'}, "
                f"RSS {'MET' if mem.get('rss', 1e9) <= 40 else 'NOT MET'}",
            )

        bare = floor(30, 300, work, hub=True)
        row(
            "memory of a bare exchange process, m = 30, hub: peak RSS median (max)",
            f"{bare['peak_rss_mb']:.0f} MB ({bare['peak_rss_max_mb']:.0f}; Python and a Zenoh"
            " session: no numpy, no hobs)",
        )
        row(
            "memory of Python with numpy, zenoh, msgpack, asyncio imported: RSS",
            f"{imported_rss_mb():.0f} MB (no session)",
        )

    if "idle" in chosen:
        for m in sizes:
            for links in layouts(m):
                cpu = idle_cpu(m, work, links)
                row(
                    f"agent cpu per simulated second, idle, m = {m}, {links}", f"{cpu * 1e3:.1f} ms"
                )

    if "handlers" in chosen:
        for style in ("channels", "callbacks", "inbox", "channels", "callbacks", "inbox"):
            bare = floor(3, rounds, work, secure=False, style=style)  # inbox keys: no policy
            row(
                f"bare exchange, m = 3, {style} (plain TCP)",
                f"{bare['period'] * 1e6:.0f} us a round, cpu {bare['cpu_per_round'] * 1e6:.0f} us",
            )

    if "inline" in chosen:
        decode, step = inline_cost()
        row(
            "one iteration's Python, quiet, no Zenoh: decode 2 z / node + encode",
            f"{decode + step:.1f} us = {decode:.1f} + {step:.1f} us",
        )

    print()
    print("| measured | value | limit | status |")
    print("|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
