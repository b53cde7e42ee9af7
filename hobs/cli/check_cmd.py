"""``hobs check CONFIG``: which agents the swarm can lose, before running it."""

from __future__ import annotations

import argparse

from hobs.cli.common import add_command, fmt, load_design, stdout
from hobs.report.summary import dumps


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "check",
        "Which agents the swarm can lose: for each loss, are the others still jointly "
        "observable and strongly connected, and how fast do they converge?",
        "hobs check examples/resilient4.toml --pairs",
    )
    p.add_argument("config", metavar="CONFIG", help="the TOML config file")
    p.add_argument("--pairs", action="store_true", help="also every pair of agents")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hobs.core import resilience

    design = load_design(args.config)
    sizes = (1, 2) if args.pairs and design.m > 2 else (1,)
    losses = {size: resilience.check(design, size) for size in sizes}
    report = {
        "name": design.name,
        "m": design.m,
        "losses": [
            {
                "lost": list(l.lost),
                "survivable": l.survivable,
                "jointly_observable": l.jointly_observable,
                "hidden_directions": list(l.hidden),
                "strongly_connected": l.strongly_connected,
                "disconnection": l.disconnection,
                "contraction": l.contraction,
                "certified_rate": l.certified_rate,
                "reason": l.reason() or None,
            }
            for size in sizes
            for l in losses[size]
        ],
        "any_one_agent_can_be_lost": all(l.survivable for l in losses[1]),
        "critical_agents": [l.lost[0] for l in losses[1] if not l.survivable],
    }
    if 2 in losses:
        report["any_two_agents_can_be_lost"] = all(l.survivable for l in losses[2])
        report["critical_pairs"] = [list(l.lost) for l in losses[2] if not l.survivable]
    if args.json:
        print(dumps(report))
        return 0
    from rich.table import Table

    for size in sizes:
        table = Table(
            title=f"{design.name}: losing {'one agent' if size == 1 else 'two agents'}",
            title_justify="left",
        )
        for col in ("lost", "survives", "contraction", "certified rate", "why not"):
            table.add_column(
                col, justify="right" if col in ("contraction", "certified rate") else "left"
            )
        for l in losses[size]:
            table.add_row(
                ", ".join(map(str, l.lost)),
                "[green]yes[/]" if l.survivable else "[red]no[/]",
                fmt(l.contraction, 3),
                resilience.rate_text(l.certified_rate),
                l.reason(),
            )
        stdout.print(table)
    critical = report["critical_agents"]
    if not critical:
        stdout.print(
            "Any one agent can be lost: the others stay jointly observable and strongly connected."
        )
    else:
        stdout.print(
            f"Critical agent{'s' if len(critical) > 1 else ''}: {', '.join(map(str, critical))} "
            "(the swarm cannot estimate the whole state without "
            f"{'any of them' if len(critical) > 1 else 'it'})."
        )
    if 2 in losses:
        pairs = report["critical_pairs"]
        stdout.print(
            "Any two agents can be lost."
            if not pairs
            else f"Critical pairs: {'; '.join(', '.join(map(str, p)) for p in pairs)}."
        )
    return 0
