"""``hobs report RUN``: the summary and figures of a recorded swarm run."""

from __future__ import annotations

import argparse

from hobs.cli.common import add_command, fmt, rate, stdout
from hobs.errors import HobsError
from hobs.report.summary import dumps, misses_line, warning_lines


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "report",
        "Summary, warnings and figures of a recorded run (RUN/recording.db); it writes "
        "into RUN only with --write or --plot.",
        "hobs report runs/paper --json",
    )
    p.add_argument("run", metavar="RUN", help="the run directory")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--plot", action="store_true", help="write figure.png and agents.png into RUN")
    p.add_argument(
        "--write",
        action="store_true",
        help="rewrite RUN/summary.json from the recording, keeping what only the launcher "
        "knew (faults_injected, wall, recorder, membership_seen, its warnings)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hobs import rundir

    path = rundir.resolve(args.run)
    if not (path / "recording.db").exists():
        raise HobsError(f"{path}: no recording.db here (is it a run directory?)")
    from hobs.report.runs import refreshed_summary, write_summary

    summary, written = refreshed_summary(path, plot=args.plot)
    if args.write:
        written.insert(0, write_summary(path, summary))
    if args.json:
        print(dumps(summary))
        return 0
    stdout.print(
        f"{summary['name']} ({summary.get('mode')}): {len(summary['event_times'])} events; final relative "
        f"error {fmt(summary['final_relative_error'], 3)}; empirical rate {rate(summary['empirical_rate'])}",
        soft_wrap=True,
    )
    misses = misses_line(summary)
    if misses is not None:
        stdout.print(misses, markup=False, soft_wrap=True)
    for line in warning_lines(summary):
        stdout.print(line, markup=False, soft_wrap=True)
    for mark in summary["marks"]:
        stdout.print(f"  t = {mark['t']:.6g} s: {mark['what']}", markup=False, soft_wrap=True)
    for p in written:
        stdout.print(f"wrote {p}", markup=False, soft_wrap=True)
    return 0
