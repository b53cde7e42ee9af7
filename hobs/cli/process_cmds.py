"""``hobs plant``, ``hobs agent`` and ``hobs record``: one swarm process each."""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING

from hobs.cli.common import add_command
from hobs.deploy import member
from hobs.recorder.live import DEFAULT_HOST, DEFAULT_PORT

if TYPE_CHECKING:
    from hobs.protocol.control import RecorderStatus


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "plant",
        "Run the plant: the true system, streaming y_i to the agents.",
        "hobs plant examples/paper.toml --mode lockstep",
    )
    member.add_process_arguments(p)
    p.add_argument(
        "--expect-recorder", action="store_true", help="also wait for the recorder before streaming"
    )
    p.add_argument(
        "--hold-at",
        type=_times,
        default=[],
        metavar="T,T,...",
        help="lockstep: stop the stream at these simulated times until the launcher "
        "releases it (its scripted faults)",
    )
    p.set_defaults(func=run_plant)

    p = add_command(
        sub,
        "agent",
        "Run one agent: local observer, parameter estimator, hybrid update.",
        "hobs agent examples/paper.toml --id 2",
    )
    member.add_process_arguments(p)
    p.add_argument("--id", type=int, required=True, metavar="I", help="the agent's label, 1..m")
    p.add_argument("--resume", metavar="FILE", help=argparse.SUPPRESS)
    p.set_defaults(func=run_agent)

    p = add_command(
        sub,
        "record",
        "Record truth, estimates, graph and membership to RUN/recording.db.",
        "hobs record examples/paper.toml --out runs/paper/mine",
    )
    member.add_process_arguments(p)
    p.add_argument("--out", required=True, metavar="RUN", help="the run directory")
    p.add_argument(
        "--foxglove",
        nargs="?",
        const=str(DEFAULT_PORT),
        metavar="[HOST:]PORT",
        help=f"also serve what is recorded live to Foxglove over WebSocket (default "
        f"{DEFAULT_HOST}:{DEFAULT_PORT}; needs foxglove-sdk)",
    )
    p.set_defaults(func=run_record)

    p = add_command(
        sub,
        "router",
        "Run a Zenoh router for the swarm: it joins subnets its peers cannot reach directly.",
        "hobs router examples/paper.toml --id 0 --listen tls/10.77.1.253:7447",
    )
    member.add_process_arguments(p)
    p.add_argument("--id", type=int, default=0, metavar="N", help="the router's number (0, 1, ...)")
    p.set_defaults(func=run_router)


def run_plant(args: argparse.Namespace) -> int:
    from hobs.plant.process import PlantSettings, run

    def body(port, design):
        return run(
            port, design, PlantSettings(args.speed, args.expect_recorder, tuple(args.hold_at))
        )

    return member.start("plant", 0, args, body)


def run_router(args: argparse.Namespace) -> int:
    from hobs.router.process import run

    if args.id < 0:
        from hobs.errors import HobsError

        raise HobsError("--id: a router's number is 0 or more")
    return member.start("router", args.id, args, run)


def _times(text: str) -> list[float]:
    try:
        times = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a list of times") from None
    if not all(math.isfinite(t) and t >= 0 for t in times):
        raise argparse.ArgumentTypeError(f"{text!r}: times must be finite and >= 0")
    return times


def run_agent(args: argparse.Namespace) -> int:
    from hobs.agent.process import AgentSettings, run

    def body(port, design):
        settings = AgentSettings(
            args.id,
            speed=args.speed,
            supervised=args.parent is not None,
            run_dir=Path(args.run) if args.run else None,
            resume=Path(args.resume) if args.resume else None,
        )
        return run(port, design, settings)

    return member.start("agent", args.id, args, body)


def run_topology(args: argparse.Namespace) -> int:
    from hobs.topology.process import run

    return member.start("topology", 0, args, lambda port, design: run(port, design, args.run_dir))


def previous_account(run: Path) -> RecorderStatus | None:
    """The final status the recorder before this one left in ``run`` (this one is started
    again: cut off, or restarted), or None: the first, or one killed before it left one."""
    from hobs.deploy.member import final_status_file
    from hobs.node.runtime import read_final_status
    from hobs.protocol.codec import Rejected
    from hobs.protocol.control import RecorderStatus

    try:
        found = read_final_status(final_status_file(run, "recorder", 0))
    except (OSError, ValueError, KeyError, TypeError, Rejected):
        return None
    return found if isinstance(found, RecorderStatus) and found.closed else None


def run_record(args: argparse.Namespace) -> int:
    """Exit status 74 (``EXIT_CANNOT_WRITE``) when the recording cannot be written. With
    ``--foxglove`` the live view listens before the recorder joins the swarm, so that a port
    in use is one line and nothing else."""
    from hobs.node.runtime import EXIT_CANNOT_WRITE
    from hobs.recorder.process import CannotWrite, RecorderSettings, run

    text = Path(args.config).read_text()
    before = previous_account(Path(args.run)) if args.run else None
    live = None
    if args.foxglove is not None:
        from hobs.recorder.live import FoxgloveSink, address
        from hobs.report.channels import topics

        agents = [a.id for a in member.load(args).agents]
        live = FoxgloveSink(*address(args.foxglove), topics(agents))
    try:
        return member.start(
            "recorder",
            0,
            args,
            lambda port, design: run(
                port,
                design,
                RecorderSettings(Path(args.out), text, args.speed, args.parent is not None, before),
                live,
            ),
        )
    except CannotWrite as exc:
        logging.getLogger("hobs").error("%s", exc)
        return EXIT_CANNOT_WRITE
    finally:
        if live is not None:
            live.close()
