"""``hobs logs WHO [--follow]``: a member's log, from a running swarm or a finished run."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hobs.cli.common import add_command
from hobs.errors import HobsError

FOLLOW_EVERY = 0.2
"""Seconds between two looks at a followed log."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "logs",
        "Print a member's log (of the running swarm, or of a run directory).",
        "hobs logs 2 --follow",
    )
    p.add_argument(
        "who", metavar="WHO", help="an agent label, plant, topology, recorder or router/N"
    )
    p.add_argument("--swarm", metavar="NAME", help="the running swarm (default: the only one)")
    p.add_argument("--run", metavar="RUN", help="a run directory instead (runs/NAME: its latest)")
    p.add_argument("-n", "--lines", type=int, metavar="N", help="only the last N lines")
    p.add_argument(
        "-f",
        "--follow",
        action="store_true",
        help="keep printing as it grows, until the swarm ends",
    )
    p.set_defaults(func=run)


def _where(args: argparse.Namespace) -> tuple[Path, str | None]:
    """The run directory, and the running swarm's name (None: a finished run)."""
    from hobs import rundir
    from hobs.deploy import registry

    if args.run:
        run = rundir.resolve(args.run)
        if not run.is_dir():
            raise HobsError(f"--run: {args.run} is not a run directory (no such directory)")
        return run, None
    if args.swarm:
        entry = registry.lookup(args.swarm)
        if entry is None:
            raise HobsError(f"--swarm: no swarm named {args.swarm!r} is running here")
        return Path(entry["run"]), args.swarm
    running = registry.running()
    if len(running) != 1:
        names = ", ".join(e["swarm"] for e in running)
        raise HobsError(
            "no swarm is running here: give --run RUN"
            if not running
            else f"{len(running)} swarms are running ({names}): give --swarm NAME"
        )
    return Path(running[0]["run"]), running[0]["swarm"]


def run(args: argparse.Namespace) -> int:
    from hobs.deploy import registry
    from hobs.deploy.faults import member

    if args.lines is not None and args.lines < 0:
        raise HobsError("--lines: must be 0 or more")
    run_dir, swarm = _where(args)
    role, ident = member(args.who, None, "WHO").split("/")
    path = run_dir / "logs" / f"{role}-{ident}.log"
    if not path.exists():
        raise HobsError(f"WHO: {role}/{ident} has no log in {run_dir / 'logs'}")
    with open(path, "rb") as f:
        lines = f.read().decode(errors="replace").splitlines(keepends=True)
        out = sys.stdout
        shown = lines if args.lines is None else lines[max(0, len(lines) - args.lines) :]
        out.write("".join(shown))
        out.flush()
        if not args.follow or swarm is None:  # a finished run's log grows no more
            return 0
        try:
            while registry.lookup(swarm) is not None:
                chunk = f.read()
                if chunk:
                    out.write(chunk.decode(errors="replace"))
                    out.flush()
                else:
                    time.sleep(FOLLOW_EVERY)
            out.write(f.read().decode(errors="replace"))
        except KeyboardInterrupt:
            return 130
    return 0
