"""``hobs simulate CONFIG``: the exact reference simulation, its summary and figures."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from hobs.cli.common import (
    add_command,
    analyze_and_warn,
    check_positive,
    fmt,
    load_design,
    output_dir,
    rate,
    stdout,
)
from hobs.core.design import Design
from hobs.report.summary import dumps, warning_lines


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "simulate",
        "Simulate the hybrid observer exactly, in one process.",
        "hobs simulate examples/paper.toml --plot",
    )
    p.add_argument("config", metavar="CONFIG", help="the TOML config file")
    p.add_argument(
        "--duration", type=float, metavar="S", help="simulated seconds (default: run.duration)"
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        help="write the run here: recording.db (as a swarm's), trajectory.npz, summary.json",
    )
    p.add_argument("--force", action="store_true", help="replace the previous run in --out DIR")
    p.add_argument("--json", action="store_true", help="print the run summary as one JSON object")
    p.add_argument(
        "--plot",
        action="store_true",
        help="write the paper's figures as PNGs (to --out, or a new runs/NAME/<time>)",
    )
    p.add_argument("--agent", type=int, default=1, help="the agent the figures follow (default 1)")
    p.add_argument(
        "--component",
        type=int,
        default=None,
        help="the state component of panel (a) (default 3, the paper's; n if n < 3)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_positive("--duration", args.duration, " of seconds")
    design = load_design(args.config, args.duration)
    if not 1 <= args.agent <= design.m:
        raise_bad("--agent", f"{args.agent} is not an agent (agents are 1..{design.m})")
    if args.component is None:
        args.component = min(3, design.n)
    elif not 1 <= args.component <= design.n:
        raise_bad("--component", f"{args.component} is not a state component (1..{design.n})")
    from hobs import config as config_module
    from hobs.deploy import faults
    from hobs.report.runs import figures, run_summary
    from hobs.sim.simulator import simulate

    constants = analyze_and_warn(design)
    started = time.perf_counter()
    traj = simulate(design)
    wall = time.perf_counter() - started
    unsimulated = faults.not_simulated(faults.from_config(config_module.load(args.config)))
    summary = run_summary(design, constants, traj, source="simulator", warnings=unsimulated)
    written: list[Path] = []
    if args.out or args.plot:
        from hobs.deploy import designs
        from hobs.sim import recording

        out = output_dir(args.out, design, args.force)
        text = Path(args.config).read_text()
        designs.write(design, text, out)  # the swarm's run layout, and its recording
        written.append(recording.write(design, traj, text, out))
        traj.save(out / "trajectory.npz")  # with what no recording holds: w, xhat between events
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        written += [out / "trajectory.npz", out / "summary.json"]
        if args.plot:
            written += figures(design, constants, traj, summary, out, args.agent, args.component)
    if args.json:
        print(dumps(summary))
    else:
        show(design, summary, wall, written)
    return 0


def raise_bad(field: str, reason: str) -> None:
    from hobs.errors import ConfigError

    raise ConfigError(field, reason)


def show(design: Design, summary: dict[str, Any], wall: float, written: list[Path]) -> None:
    from rich.table import Table

    table = Table(
        title=f"{design.name}: {summary['duration']:g} s simulated in {wall:.3f} s",
        title_justify="left",
    )
    table.add_column("t_j (s)", justify="right")
    table.add_column("max_i |x_i - x|", justify="right")
    table.add_column("relative", justify="right")
    times = summary["event_times"]
    step = max(1, len(times) // 12)
    for k in list(range(0, len(times), step)) + (
        [len(times) - 1] if (len(times) - 1) % step else []
    ):
        table.add_row(
            f"{times[k]:g}", fmt(summary["error"][k], 3), fmt(summary["relative_error"][k], 3)
        )
    stdout.print(table)
    stdout.print(
        f"final relative error {fmt(summary['final_relative_error'], 3)}; empirical rate "
        f"{rate(summary['empirical_rate'])} (local observers {fmt(summary['observer_rate'], 3)}/s, "
        f"certified {fmt(summary['certified_rate'], 3)}/s, Theorem 1 lambda {fmt(summary['lambda'], 3)}/s)"
    )
    for line in warning_lines(summary):
        stdout.print(line, markup=False, soft_wrap=True)
    for path in written:
        stdout.print(f"wrote {path}")
