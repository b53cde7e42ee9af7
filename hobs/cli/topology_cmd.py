"""``hobs topology CONFIG`` runs the controller; ``hobs topology set|remove|add`` changes the graph."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from hobs.cli.client import (
    add_client_arguments,
    credential,
    joined,
    member_endpoint,
    require,
    resolve,
    wait_for,
)
from hobs.cli.common import Formatter
from hobs.deploy import member
from hobs.errors import HobsError
from hobs.protocol.control import Command
from hobs.topology import client

USAGE = """\
hobs topology CONFIG [--mode ...]                   run the topology controller
hobs topology set I --neighbors J,K,... [--at T] [--force]
hobs topology remove I [--at T] [--force]
hobs topology add I [--at T] [--force]
"""

EXAMPLES = """\
examples:
  hobs topology set 2 --neighbors 1,2 --at 12     N_2 = {1, 2} from t = 12 s
  hobs topology remove 3                          agent 3 leaves at the next window
  hobs topology add 3 --swarm paper               and comes back

A change takes effect after the graph already published (about 2 T ahead of the plant's
clock); without --at, at the first iteration window that opens after that. A change that
leaves some graph not strongly connected is refused with the reason, unless --force.
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "topology",
        help="Run the topology controller, or change the graph at run time.",
        usage=USAGE,
        epilog=EXAMPLES,
        formatter_class=Formatter,
        add_help=False,
    )
    # argparse gives a leading option to the main parser, not to a REMAINDER: -h is ours
    p.add_argument("-h", "--help", action="store_true", dest="topology_help")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=run)


def _change_parser(op: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"hobs topology {op}", epilog=EXAMPLES, formatter_class=Formatter
    )
    p.add_argument("agent", type=int, metavar="I", help="the agent")
    if op == "set":
        p.add_argument(
            "--neighbors",
            required=True,
            metavar="J,K,...",
            help="the new N_I (I itself is always included)",
        )
    p.add_argument("--at", type=float, metavar="T", help="simulated time the change takes effect")
    p.add_argument(
        "--force",
        action="store_true",
        help="apply even if the graph is no longer strongly connected",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the controller's answer as one JSON object (exit 2 if refused)",
    )
    add_client_arguments(p)
    return p


def _controller_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hobs topology", usage=USAGE, epilog=EXAMPLES, formatter_class=Formatter
    )
    member.add_process_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    rest = args.rest
    if args.topology_help or not rest or rest[0] in ("-h", "--help"):
        _controller_parser().print_help()
        return 0 if args.topology_help or rest else 2
    if rest[0] in ("set", "remove", "add"):
        change = _change_parser(rest[0]).parse_args(rest[1:])
        return asyncio.run(send(rest[0], change))
    proc_args = _controller_parser().parse_args(rest)
    from hobs.cli.process_cmds import run_topology

    return run_topology(proc_args)


def parse_neighbors(text: str) -> list[int]:
    try:
        labels = [int(part) for part in text.replace(" ", "").split(",") if part]
    except ValueError:
        raise HobsError(
            f"--neighbors: {text!r} is not a comma-separated list of agent labels"
        ) from None
    if not labels:
        raise HobsError("--neighbors: give at least one agent")
    return labels


async def send(op: str, args: argparse.Namespace) -> int:
    neighbors = parse_neighbors(args.neighbors) if op == "set" else None
    swarm, endpoints, entry = resolve(args.swarm, args.connect)
    me = credential(args.identity, swarm, endpoints, entry, "operator")
    require(me, "query", f"hobs/{swarm}/topology/command")
    topology = member_endpoint(entry, "topology/0", endpoints)
    async with joined(swarm, topology, listen=False, credential=me) as port:
        if "topology/0" not in await wait_for(port, {"topology/0"}, args.timeout):
            raise HobsError(f"swarm {swarm!r} has no topology controller answering")
        command = Command(op, args.agent, neighbors, args.at, args.force)
        reply = await client.send(port, command, args.timeout)
    if reply is None:
        raise HobsError("the topology controller did not answer")
    if args.json:
        answer = {"ok": reply.ok, "op": op, "agent": args.agent, "neighbors": neighbors}
        print(json.dumps(answer | {"at": reply.at, "message": reply.message}))
        return 0 if reply.ok else 2
    if not reply.ok:
        print(f"hobs: error: refused: {reply.message}", file=sys.stderr)
        return 2
    print(f"accepted: {reply.message}")
    return 0
