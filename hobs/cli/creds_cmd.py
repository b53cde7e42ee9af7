"""``hobs creds init|policy``: a swarm's certificates, and the access policy made from the
key space (``hobs.protocol.access``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hobs.cli.common import add_command, stdout
from hobs.errors import HobsError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "creds",
        "A swarm's credentials (mutual TLS) and its access policy.",
        "hobs creds policy runs/paper",
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    init = add_command(
        actions,
        "init",
        "Make a CA and one identity per member, operator and observer in RUN/creds.",
        "hobs creds init runs/paper",
    )
    init.add_argument("run", metavar="RUN_OR_DIR", help="a run directory (or any directory)")
    init.add_argument(
        "--config", metavar="CONFIG", help="the swarm's config (default: the run's own)"
    )
    init.add_argument("--swarm", metavar="NAME", help="swarm name (default: the config's name)")
    init.add_argument(
        "--host",
        action="append",
        default=[],
        metavar="ADDRESS",
        help="an address or host name the members listen on, besides 127.0.0.1 (repeatable)",
    )
    init.add_argument("--force", action="store_true", help="replace credentials already there")
    init.set_defaults(func=run_init)
    policy = add_command(
        actions,
        "policy",
        "The access policy every member enforces: a table, or Zenoh's access_control JSON.",
        "hobs creds policy runs/paper --json",
    )
    policy.add_argument("run", metavar="RUN", help="a run directory with credentials")
    policy.add_argument(
        "--json", action="store_true", help="print the access_control section of Zenoh's config"
    )
    policy.set_defaults(func=run_policy)


def run_init(args: argparse.Namespace) -> int:
    from hobs.cli.common import load_design, swarm_name
    from hobs.deploy import creds, designs

    run = Path(args.run)
    if args.config:
        design = load_design(args.config)
    elif (run / designs.CONFIG).is_file():
        design = designs.read(run)
    else:
        raise HobsError(f"--config: {run} is not a run directory: give the swarm's CONFIG")
    swarm = swarm_name(args.swarm, design.name)
    if run.is_dir():  # a running swarm's credentials are never replaced under it
        from hobs import rundir

        rundir.take(run, "hobs creds init", flag="RUN_OR_DIR")
    try:
        root = creds.init(run, swarm, design.m, (*creds.HOSTS, *args.host), force=args.force)
    except OSError as exc:
        raise HobsError(f"RUN_OR_DIR: cannot write {run}: {exc.strerror}") from None
    from hobs.protocol import access

    who = access.subjects(design.m)
    stdout.print(
        f"made a CA and {len(who)} identities for swarm {swarm!r} in {root} "
        f"(common names hobs.{swarm}.<who>): {', '.join(who)}"
    )
    return 0


def run_policy(args: argparse.Namespace) -> int:
    from hobs.deploy import creds
    from hobs.protocol import access

    swarm, m, routers = creds.about(Path(args.run))
    if args.json:
        print(json.dumps(access.policy(swarm, m, routers=routers), indent=1))
        return 0
    from rich.table import Table

    table = Table(
        title=f"access policy of swarm {swarm!r}: keys below hobs/{swarm}/; anything else denied",
        title_justify="left",
    )
    table.add_column("key", no_wrap=True)
    for column in ("served as", "written by", "read (queried) by"):
        table.add_column(column)
    for key, *rest in access.table_rows():
        table.add_row(
            key.strip("`").removeprefix("hobs/<swarm>/"), *(c.replace("`", "") for c in rest)
        )
    stdout.print(table)
    return 0
