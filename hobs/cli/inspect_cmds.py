"""Looking inside a running swarm: ``hobs ls``, ``keys``, ``echo``, ``get`` and ``graph``.

Each command joins the swarm as one more peer (connecting to every member, listening on
nothing), only reads, and gives up after ``--timeout`` seconds when nothing answers.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import re
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from rich.table import Table
from rich.tree import Tree

from hobs.cli.client import add_client_arguments, credential, joined, permitted, resolve
from hobs.cli.common import add_command, stdout
from hobs.errors import HobsError
from hobs.node.port import Port
from hobs.protocol import access, codec, schema
from hobs.protocol.codec import Rejected
from hobs.protocol.keys import ROLES, Keys

if TYPE_CHECKING:
    from hobs.deploy.creds import Credential

PROCESS_ROLES = ("plant", "agent", "topology", "recorder")
"""What ``hobs ls`` lists; ``--all`` adds the launcher and command-line peers."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "ls",
        "List the live processes of a swarm: role, id, pid, host, uptime, event and iteration.",
        "hobs ls --swarm paper --json",
    )
    p.add_argument("--json", action="store_true", help="print a JSON list")
    p.add_argument("--all", action="store_true", help="also the launcher and command-line peers")
    add_client_arguments(p)
    p.set_defaults(func=lambda a: asyncio.run(ls(a)))

    p = add_command(
        sub,
        "keys",
        "The key space as it is now: publications (rate, size), queryables, liveliness tokens.",
        "hobs keys 'agent/**' --window 2",
    )
    p.add_argument(
        "keyexpr",
        nargs="?",
        default="**",
        metavar="KEYEXPR",
        help="keys to look at, relative to hobs/<swarm>/ or absolute (default: everything)",
    )
    p.add_argument(
        "--window", type=float, default=1.0, metavar="S", help="sampling window (default 1 s)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_client_arguments(p)
    p.set_defaults(func=lambda a: asyncio.run(keys_cmd(a)))

    p = add_command(
        sub,
        "echo",
        "Print the messages on matching keys as they arrive, decoded (or their rates, --hz); "
        "stop after --count, or after --timeout seconds without one.",
        "hobs echo 'agent/1/z/**' --count 5",
    )
    p.add_argument("keyexpr", metavar="KEYEXPR", help="relative to hobs/<swarm>/, or absolute")
    p.add_argument("--count", type=int, metavar="N", help="stop after N messages (N reports)")
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    p.add_argument("--hz", action="store_true", help="print the rate per key every second")
    add_client_arguments(p)
    p.set_defaults(func=lambda a: asyncio.run(echo(a)))

    p = add_command(
        sub,
        "get",
        "A process's status: indices, neighbours, counts, rejects, timing, liveliness.",
        "hobs get agent/2",
    )
    p.add_argument(
        "key", metavar="KEY", help="agent/I (or I), plant, topology, recorder, or a status key"
    )
    p.add_argument("--json", action="store_true", help="print the status as JSON")
    add_client_arguments(p)
    p.set_defaults(func=lambda a: asyncio.run(get(a)))

    p = add_command(
        sub,
        "graph",
        "The neighbour graph in force now (who listens to whom), with dead agents marked.",
        "hobs graph --plot graph.png",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE", help="also draw it to a PNG")
    add_client_arguments(p)
    p.set_defaults(func=lambda a: asyncio.run(graph(a)))


# -- joining -------------------------------------------------------------------------------
class Peer:
    """A read-only view of one swarm: its live members and their statuses."""

    def __init__(self, port: Port, expected: set[str]) -> None:
        self.port, self.keys, self.expected = port, port.keys, expected
        self.alive: dict[str, bool] = {}
        self._changed = asyncio.Event()
        port.watch(self._on_member)

    def _on_member(self, role: str, ident: int, alive: bool) -> None:
        self.alive[f"{role}/{ident}"] = alive
        self._changed.set()

    async def settle(self, timeout: float) -> None:
        """Until every member the registry knows has been heard of (alive or not, within
        ``timeout``), or, without a registry, until no new token came for 0.3 s."""
        started = time.monotonic()
        while (elapsed := time.monotonic() - started) < timeout:
            if self.expected and self.expected <= set(self.alive):
                return
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), min(0.3, timeout - elapsed))
            except TimeoutError:
                # quiet for 0.3 s; a member the registry knows but not heard of within 1 s is
                # gone (its token would have come with the others')
                if self.alive and (not self.expected or elapsed > 1.0):
                    return
        if not self.alive:
            raise HobsError(f"swarm {self.keys.swarm!r}: no process answered within {timeout:g} s")

    def live(self) -> list[str]:
        return sorted((n for n, up in self.alive.items() if up), key=_member_order)

    async def statuses(self, timeout: float) -> dict[str, dict[str, Any]]:
        """Every live member's status, as the plain fields it has on the wire."""
        found = await self.port.statuses(timeout=timeout)
        return {name: schema.pack(status) for name, status in found.items()}


def _member_order(name: str) -> tuple[int, int]:
    role, _, ident = name.partition("/")
    order = {r: i for i, r in enumerate(("plant", "agent", "topology", "recorder", "launcher"))}
    return order.get(role, 9), int(ident) if (ident.isascii() and ident.isdigit()) else 0


async def _session(args: argparse.Namespace):
    """``(swarm, endpoints, members expected, credential)`` of the swarm to look at."""
    swarm, endpoints, entry = resolve(args.swarm, args.connect)
    if args.timeout <= 0:
        raise HobsError("--timeout: must be positive")
    expected = set((entry or {}).get("pids", {}))
    return (
        swarm,
        endpoints,
        expected,
        credential(args.identity, swarm, endpoints, entry, "observer"),
    )


def absolute(keys: Keys, keyexpr: str) -> str:
    """``KEYEXPR`` relative to ``hobs/<swarm>/`` (or already absolute), checked."""
    expr = (
        keyexpr
        if keyexpr.startswith(keys.prefix + "/") or keyexpr == keys.prefix
        else (f"{keys.prefix}/{keyexpr.lstrip('/')}")
    )
    import zenoh

    try:
        zenoh.KeyExpr(expr)
    except Exception as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        reason = re.sub(r" at /\S+.*$", "", text.split("`: ", 1)[-1])
        raise HobsError(f"KEYEXPR: {keyexpr!r} is not a valid key expression ({reason})") from None
    if keyexpr.startswith("hobs/") and not expr.startswith(keys.prefix):
        raise HobsError(f"KEYEXPR: {keyexpr!r} is not in swarm {keys.swarm!r}")
    return expr


# -- hobs ls -------------------------------------------------------------------------------
async def ls(args: argparse.Namespace) -> int:
    swarm, endpoints, expected, me = await _session(args)
    async with joined(swarm, endpoints, credential=me) as port:
        peer = Peer(port, expected)
        await peer.settle(args.timeout)
        statuses = await peer.statuses(min(args.timeout, 1.0))
        live = peer.live()
    roles = ROLES if args.all else PROCESS_ROLES
    rows = []
    for name in live:
        role, _, ident = name.partition("/")
        if role not in roles:
            continue
        status = statuses.get(name, {})
        row: dict[str, Any] = {
            "role": role,
            "id": int(ident),
            "pid": status.get("pid"),
            "host": status.get("host"),
            "uptime_s": round(float(status["uptime_s"]), 3) if "uptime_s" in status else None,
        }
        if role == "agent":
            row["event"] = status.get("event")
            row["iteration"] = status.get("iteration")
        rows.append(row)
    gone = sorted((n for n in expected if not peer.alive.get(n)), key=_member_order)
    if args.json:
        print(json.dumps(rows))
        return 0
    table = Table(title=f"swarm {swarm}: {len(rows)} live processes", title_justify="left")
    for col in ("role", "id", "pid", "host", "uptime", "event", "iteration"):
        table.add_column(col, justify="left" if col in ("role", "host") else "right")
    for r in rows:
        table.add_row(
            r["role"],
            str(r["id"]),
            _cell(r["pid"]),
            _cell(r["host"]),
            "-" if r["uptime_s"] is None else f"{r['uptime_s']:.1f} s",
            _cell(r.get("event")),
            _cell(r.get("iteration")),
        )
    stdout.print(table)
    if gone:
        stdout.print(f"not alive: {', '.join(gone)}")
    return 0


def _cell(value: Any) -> str:
    return "-" if value is None else str(value)


# -- hobs keys -----------------------------------------------------------------------------
async def keys_cmd(args: argparse.Namespace) -> int:
    if args.window <= 0:
        raise HobsError("--window: must be positive")
    swarm, endpoints, expected, me = await _session(args)
    async with joined(swarm, endpoints, credential=me) as port:
        keys = port.keys
        expr = absolute(keys, args.keyexpr)
        peer = Peer(port, expected)
        seen: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0])  # messages, bytes, keys
        concrete: dict[str, set[str]] = defaultdict(set)

        def on_payload(key: str, payload: bytes) -> None:
            pattern = keys.pattern(key)
            entry = seen[pattern]
            entry[0] += 1
            entry[1] += len(payload)
            concrete[pattern].add(key)

        for part in permitted(me, "subscribe", expr):
            port.subscribe_payload(part, on_payload)
        await peer.settle(args.timeout)
        started = time.monotonic()
        await asyncio.sleep(args.window)
        elapsed = time.monotonic() - started
        statuses = await peer.statuses(min(args.timeout, 1.0))
        tokens = [keys.alive(*n.split("/")) for n in peer.live()]
    import zenoh

    def matches(key: str) -> bool:
        try:
            return zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key))
        except Exception:
            return False

    publications = [
        {
            "key": pattern,
            "messages": n,
            "rate_hz": round(n / elapsed, 2),
            "bytes_mean": round(size / n, 1),
            "distinct_keys": len(concrete[pattern]),
        }
        for pattern, (n, size, _) in sorted(seen.items())
    ]
    queryables = sorted(
        {(q, name) for name, s in statuses.items() for q in s.get("queryables", [])}
    )
    result = {
        "swarm": swarm,
        "window_s": round(elapsed, 3),
        "publications": publications,
        "queryables": [{"key": q, "by": name} for q, name in queryables if matches(q)],
        "tokens": [t for t in tokens if matches(t)],
        "hidden": hidden(me, expr),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    stdout.print(_key_tree(keys, result))
    return 0


def _key_tree(keys: Keys, result: dict[str, Any]) -> Tree:
    """The key space as a tree below ``hobs/<swarm>``, each leaf with what it is."""
    labels: dict[str, list[str]] = defaultdict(list)
    for p in result["publications"]:
        many = f", {p['distinct_keys']} keys" if p["distinct_keys"] > 1 else ""
        labels[p["key"]].append(f"[green]{p['rate_hz']:g} Hz[/], {p['bytes_mean']:.0f} B{many}")
    for q in result["queryables"]:
        labels[q["key"]].append(f"[cyan]queryable[/] ({q['by']})")
    for t in result["tokens"]:
        labels[t].append("[magenta]liveliness token[/]")
    root = Tree(f"[bold]{keys.prefix}[/]  (sampled {result['window_s']:g} s)")
    nodes: dict[str, Tree] = {}
    for key in sorted(labels, key=lambda k: [_chunk_order(c) for c in k.split("/")]):
        rel = key[len(keys.prefix) + 1 :] if key.startswith(keys.prefix + "/") else key
        parts = rel.split("/")
        parent, path = root, ""
        for part in parts[:-1]:
            path = f"{path}/{part}"
            if path not in nodes:
                nodes[path] = parent.add(part)
            parent = nodes[path]
        parent.add(f"{parts[-1]}  " + "; ".join(labels[key]))
    return root


def hidden(me: Credential | None, expr: str) -> list[str]:
    """The keys inside ``expr`` this command's identity may not read: they are missing from
    what it shows (the access policy, ``hobs creds policy``)."""
    if me is None:
        return []
    return access.narrow(me.swarm, me.agents, me.subject, "subscribe", expr)[1]


def _chunk_order(chunk: str) -> tuple[int, int, str]:
    """Numbers in numeric order, after the names."""
    return (1, int(chunk), "") if (chunk.isascii() and chunk.isdigit()) else (0, 0, chunk)


# -- hobs echo -----------------------------------------------------------------------------
async def echo(args: argparse.Namespace) -> int:
    if args.count is not None and args.count <= 0:
        raise HobsError("--count: must be positive")
    swarm, endpoints, _expected, me = await _session(args)
    async with joined(swarm, endpoints, credential=me) as port:
        keys = port.keys
        expr = absolute(keys, args.keyexpr)
        queue: asyncio.Queue = asyncio.Queue()
        for part in permitted(me, "subscribe", expr):
            port.subscribe_payload(part, lambda k, p: queue.put_nowait((time.monotonic(), (k, p))))
        if args.hz:
            return await _echo_hz(args, keys, queue)
        shown = 0
        while args.count is None or shown < args.count:
            try:
                _, (key, payload) = await asyncio.wait_for(queue.get(), args.timeout)
            except TimeoutError:
                return _silence(args, expr, shown)
            print(_describe(key, payload, args.json))
            sys.stdout.flush()
            shown += 1
    return 0


def _silence(args: argparse.Namespace, expr: str, shown: int) -> int:
    if shown == 0:
        print(f"hobs: no message on {expr} within {args.timeout:g} s", file=sys.stderr)
        return 1
    return 0


async def _echo_hz(args: argparse.Namespace, keys: Keys, queue: asyncio.Queue) -> int:
    arrivals: dict[str, list[float]] = defaultdict(list)
    reports = 0
    last_message = time.monotonic()
    period = 1.0
    while args.count is None or reports < args.count:
        end = time.monotonic() + period
        while (left := end - time.monotonic()) > 0:
            try:
                when, (key, _) = await asyncio.wait_for(queue.get(), left)
            except TimeoutError:
                break
            arrivals[keys.pattern(key)].append(when)
            last_message = when
        if not arrivals and time.monotonic() - last_message > args.timeout:
            return _silence(args, keys.prefix, reports)
        rows = []
        for pattern, times in sorted(arrivals.items()):
            gaps = np.diff(times) if len(times) > 1 else np.array([])
            rate = len(times) / period
            rows.append(
                {
                    "key": pattern,
                    "rate_hz": round(rate, 2),
                    "messages": len(times),
                    "min_gap_s": float(gaps.min()) if gaps.size else None,
                    "max_gap_s": float(gaps.max()) if gaps.size else None,
                }
            )
        for row in rows:
            if args.json:
                print(json.dumps(row))
            else:
                gap = (
                    f"  gaps {row['min_gap_s'] * 1e3:.2f} .. {row['max_gap_s'] * 1e3:.2f} ms"
                    if row["min_gap_s"] is not None
                    else ""
                )
                n = row["messages"]
                print(f"{row['key']}: {row['rate_hz']:g} Hz ({n} message{'s' * (n != 1)}){gap}")
        sys.stdout.flush()
        arrivals.clear()
        if rows:
            reports += 1
    return 0


def _describe(key: str, payload: bytes, as_json: bool) -> str:
    """One line for one message: decoded fields, arrays as arrays."""
    try:
        body = codec.inspect(payload)
    except codec.Rejected:
        body = None
    if as_json:
        out = {"key": key, "bytes": len(payload)}
        out.update(_jsonable(body) if body is not None else {"undecodable": payload[:64].hex()})
        return json.dumps(out)
    if body is None:
        return f"{key}  <{len(payload)} bytes, not a hobs message>"
    fields = " ".join(f"{k}={_show(v)}" for k, v in body.items() if k not in ("v", "swarm"))
    return f"{key}  {fields}"


def _show(value: Any) -> str:
    if isinstance(value, np.ndarray):
        text = np.array2string(
            value, precision=6, separator=", ", max_line_width=10**6, threshold=24, edgeitems=3
        )
        return re.sub(r"\s*\n\s*", " ", text)
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    if isinstance(value, dict):
        return "  ".join(f"{k} {_show(v)}" for k, v in value.items()) or "-"
    if isinstance(value, list):
        if value and all(isinstance(v, float) for v in value):
            return _show(np.array(value))
        return ", ".join(_show(v) for v in value) or "-"
    return str(value)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


# -- hobs get ------------------------------------------------------------------------------
def status_key(keys: Keys, text: str) -> str:
    """``agent/2``, ``2``, ``plant``, ``status/agent/2`` or the full key -> the status key."""
    rel = text
    if rel.startswith(keys.prefix + "/"):
        rel = rel[len(keys.prefix) + 1 :]
    elif rel.startswith("hobs/"):
        raise HobsError(f"KEY: {text!r} is not in swarm {keys.swarm!r}")
    rel = rel.removeprefix("status/")
    if rel.isascii() and rel.isdigit():
        rel = f"agent/{rel}"
    if rel in ("plant", "topology", "recorder", "launcher"):
        rel = f"{rel}/0"
    m = re.fullmatch(r"([a-z]+)/(\d+)", rel)
    if m is None or m.group(1) not in ROLES:
        raise HobsError(
            f"KEY: {text!r} names no process (give agent/I, I, plant, topology or recorder)"
        )
    return keys.status(m.group(1), int(m.group(2)))


async def get(args: argparse.Namespace) -> int:
    swarm, endpoints, expected, me = await _session(args)
    key = status_key(Keys(swarm), args.key)
    name = "/".join(key.split("/")[-2:])
    agents = sorted(int(n.split("/")[1]) for n in expected if n.startswith("agent/"))
    if name.startswith("agent/") and agents and name not in expected:
        raise HobsError(
            f"KEY: {args.key!r} is not an agent of swarm {swarm!r} (agents are "
            f"{agents[0]}..{agents[-1]})"
        )
    async with joined(swarm, endpoints, credential=me) as port:
        replies = []
        deadline = time.monotonic() + args.timeout
        while not replies and time.monotonic() < deadline:  # the links may still be coming up
            left = min(0.5, max(0.05, deadline - time.monotonic()))
            replies = await port.query_payloads(key, timeout=left)
    if not replies:
        raise HobsError(f"{name} of swarm {swarm!r} did not answer within {args.timeout:g} s")
    try:
        status = schema.pack(port.wire.read_status(*replies[0]))
    except Rejected as exc:
        raise HobsError(
            f"{name} of swarm {swarm!r} answered with a malformed status: {exc}"
        ) from None
    if args.json:
        print(json.dumps(_jsonable(status)))
        return 0
    stdout.print(_status_table(name, status))
    return 0


def _status_table(name: str, status: dict[str, Any]) -> Table:
    table = Table(
        title=f"{name} (pid {status.get('pid')}, {status.get('host')})", show_header=False
    )
    table.add_column("field", style="bold")
    table.add_column("value")

    def add(field: str, value: Any) -> None:
        table.add_row(field, value if isinstance(value, str) else _show(value))

    order = [
        ("mode", "mode"),
        ("uptime", "uptime_s"),
        ("event", "event"),
        ("iteration", "iteration"),
        ("sample", "sample"),
        ("neighbours in use", "neighbors"),
        ("graph version", "graph_version"),
        ("late z", "late"),
        ("missing z", "missing"),
        ("rejected", "rejected"),
        ("counts", "counts"),
        ("iteration period", "iteration_period_s"),
        ("slot lateness", "slot_lateness_s"),
        ("alive", "alive"),
        ("listening to", "listening"),
        ("network faults", "network_faults"),
        ("estimate", "estimate"),
    ]
    shown = set()
    for label, field in order:
        if field not in status:
            continue
        shown.add(field)
        value = status[field]
        if field == "uptime_s":
            value = f"{value:.1f} s"
        elif field in ("iteration_period_s", "slot_lateness_s") and isinstance(value, dict):
            value = "  ".join(f"{k} {v * 1e6:.0f} us" for k, v in value.items()) or "-"
        elif field == "alive" and isinstance(value, dict):
            value = "  ".join(
                f"{n} {'up' if up else 'DOWN'}"
                for n, up in sorted(value.items(), key=lambda kv: _member_order(kv[0]))
            )
        elif field == "rejected" and not value:
            value = "none"
        add(label, value)
    skip = {"role", "id", "pid", "host", "swarm", "started", "last_z", "queryables", "clock"}
    for field, value in status.items():
        if field not in shown and field not in skip:
            add(field, value)
    return table


# -- hobs graph ----------------------------------------------------------------------------
async def graph(args: argparse.Namespace) -> int:
    if args.plot is not None and (Path(args.plot).is_dir() or args.plot.endswith("/")):
        raise HobsError(f"--plot: {args.plot} is a directory; give the PNG file to write")
    swarm, endpoints, expected, me = await _session(args)
    async with joined(swarm, endpoints, credential=me) as port:
        peer = Peer(port, expected)
        await peer.settle(args.timeout)
        replies = await port.query_payloads(port.keys.graph, timeout=min(args.timeout, 1.0))
        statuses = await peer.statuses(min(args.timeout, 1.0))
        alive = dict(peer.alive)
    if not replies:
        raise HobsError(f"swarm {swarm!r}: the topology controller did not answer")
    try:
        update = port.wire.read_graph(replies[0][1])
        versions = sorted(update.versions, key=lambda v: v.at)
        if not versions:
            raise Rejected("malformed", "no graph version")
    except Rejected:
        raise HobsError(f"swarm {swarm!r}: the topology controller's graph is malformed") from None
    now = float(statuses.get("plant/0", {}).get("t", 0.0))
    current = [v for v in versions if v.at <= now] or versions[:1]
    version = current[-1]
    neighbors = version.neighbors
    m = len(neighbors)
    dead = [i for i in range(1, m + 1) if not alive.get(f"agent/{i}")]
    result = {
        "swarm": swarm,
        "t": now,
        "version": version.version,
        "at": version.at,
        "reason": version.reason,
        "neighbors": {str(i): neighbors[i - 1] for i in range(1, m + 1)},
        "absent": version.absent,
        "dead": dead,
        "horizon": update.horizon,
        "next": [
            {"version": v.version, "at": v.at, "reason": v.reason} for v in versions if v.at > now
        ],
    }
    if args.plot:
        from hobs.report.plots import graph_figure

        try:
            graph_figure(neighbors, dead, args.plot, f"{swarm}: graph version {version.version}")
        except OSError as exc:
            raise HobsError(f"--plot: cannot write {args.plot}: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps(result))
        return 0
    stdout.print(
        f"swarm {swarm} at t = {now:.3f} s: graph version {version.version} from "
        f"t = {version.at:g} s ({version.reason})"
    )
    table = Table()
    for col in ("agent", "state", "listens to (N_i)", "heard by"):
        table.add_column(col)
    for i in range(1, m + 1):
        heard_by = [j for j in range(1, m + 1) if j != i and i in neighbors[j - 1]]
        table.add_row(
            str(i),
            "[red]dead[/]" if i in dead else "[green]alive[/]",
            ", ".join(str(s) for s in neighbors[i - 1] if s != i) or "-",
            ", ".join(map(str, heard_by)) or "-",
        )
    stdout.print(table)
    for v in result["next"]:
        stdout.print(f"next: version {v['version']} from t = {v['at']:g} s ({v['reason']})")
    if args.plot:
        stdout.print(f"wrote {args.plot}")
    return 0
