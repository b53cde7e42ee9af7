"""``hobs swarm up CONFIG``: the whole swarm as processes on this machine, with a live view."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from hobs.cli.client import joined, wait_for
from hobs.cli.common import add_command, analyze_and_warn, fmt, load_design, stderr, stdout
from hobs.deploy import registry
from hobs.errors import HobsError
from hobs.protocol.keys import check_swarm

if TYPE_CHECKING:
    from hobs.deploy.swarm import Swarm

READY_TIMEOUT = 30.0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub,
        "swarm",
        "Launch and manage a local swarm of processes.",
        "hobs swarm up examples/paper.toml",
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    up = add_command(
        actions,
        "up",
        "Start plant, agents, topology controller and recorder; watch; stop.",
        "hobs swarm up examples/paper.toml --mode lockstep --out runs/paper",
    )
    up.add_argument("config", metavar="CONFIG", help="the TOML config file")
    up.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="realtime",
        help="realtime (default): simulated time = wall time x speed; lockstep: as fast as possible",
    )
    up.add_argument(
        "--speed", type=float, default=1.0, metavar="X", help="realtime speed-up (default 1)"
    )
    up.add_argument(
        "--duration", type=float, metavar="S", help="simulated seconds (default: run.duration)"
    )
    up.add_argument("--out", metavar="RUN", help="run directory (default: runs/NAME)")
    up.add_argument("--swarm", metavar="NAME", help="swarm name (default: the config's name)")
    up.add_argument("--quiet", action="store_true", help="no live view, only the final summary")
    up.set_defaults(func=run_up)


def run_up(args: argparse.Namespace) -> int:
    if args.speed <= 0:
        raise HobsError("--speed: must be positive")
    if args.duration is not None and args.duration <= 0:
        raise HobsError("--duration: must be positive")
    design = load_design(args.config, args.duration)
    swarm_name = args.swarm or design.name
    try:
        check_swarm(swarm_name)
    except ValueError as exc:
        raise HobsError(f"--swarm: {exc}") from None
    if registry.lookup(swarm_name) is not None:
        raise HobsError(f"a swarm named {swarm_name!r} is already running here; give --swarm NAME")
    constants = analyze_and_warn(design)
    out = Path(args.out) if args.out else Path("runs") / swarm_name
    return asyncio.run(up(args, design, constants, swarm_name, out))


async def up(args: argparse.Namespace, design, constants, name: str, out: Path) -> int:
    from rich.live import Live

    from hobs.deploy.monitor import Monitor, refresh
    from hobs.deploy.swarm import Swarm
    from hobs.protocol.messages import Wire
    from hobs.report.runs import report_run

    loop = asyncio.get_running_loop()
    interrupted = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, interrupted.set)
    swarm = Swarm(Path(args.config), design, name, args.mode, args.speed, out)
    swarm.prepare()
    started = time.monotonic()
    await swarm.start()
    wire = Wire(name, design.n, [a.s_i for a in design.agents], design.q, design.events)
    code = 0
    try:
        async with joined(name, swarm.endpoints) as (link, keys):
            live_view = stdout.is_terminal and not args.quiet
            monitor = Monitor(link, keys, design, wire)
            if live_view:
                monitor.attach()
            wanted = set(swarm.members)
            ready = asyncio.ensure_future(wait_for(link, keys, wanted, READY_TIMEOUT))
            while not ready.done() and not interrupted.is_set() and not swarm.failed_early():
                swarm.exited.clear()
                await _first(ready, interrupted, swarm.exited)
                if not swarm.running() and not swarm.failed_early():
                    break  # a short lockstep run can be over before we saw every token
            if (
                interrupted.is_set()
                or swarm.failed_early()
                or (ready.done() and not wanted <= ready.result() and swarm.running())
            ):
                ready.cancel()
                if interrupted.is_set():
                    return 130
                _report_startup_failure(swarm, ready.result() if ready.done() else set())
                return 1
            ready.cancel()
            up_after = time.monotonic() - started
            if not args.quiet:
                stderr.print(
                    f"swarm {name!r}: {len(wanted)} processes up in {up_after:.2f} s "
                    f"({args.mode}{'' if args.mode == 'lockstep' else f', speed {args.speed:g}'}); "
                    f"run directory {out}"
                )
            stop_view = asyncio.Event()
            poller = asyncio.ensure_future(
                refresh(monitor, 0.25, stop_view) if live_view else stop_view.wait()
            )
            finished = asyncio.ensure_future(swarm.wait_finished())
            title = f"swarm {name} ({args.mode})"
            if live_view:
                with Live(monitor.render(title), console=stdout, refresh_per_second=4) as live:
                    while not finished.done() and not interrupted.is_set():
                        await _first(
                            finished, interrupted, asyncio.ensure_future(asyncio.sleep(0.25))
                        )
                        live.update(monitor.render(title))
            else:
                await _first(finished, interrupted)
            stop_view.set()
            with contextlib.suppress(Exception):
                await poller
            if interrupted.is_set():
                code = 130
            timing = {"startup_s": up_after, "run_wall_s": time.monotonic() - started - up_after}
    finally:
        await swarm.stop()
        swarm.write_manifest()
    if code == 130:
        stderr.print("interrupted: every process stopped")
    summary, written = report_run(out, design, constants, plot=True, extra={"wall": timing})
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    _show(summary, out, written, timing)
    return code


async def _first(*aws: asyncio.Future | asyncio.Event) -> None:
    futures = [asyncio.ensure_future(a.wait()) if isinstance(a, asyncio.Event) else a for a in aws]
    await asyncio.wait(futures, return_when=asyncio.FIRST_COMPLETED)
    for f, a in zip(futures, aws, strict=True):
        if f is not a:
            f.cancel()


def _report_startup_failure(swarm: Swarm, seen: set[str]) -> None:
    missing = sorted(set(swarm.members) - seen)
    print(
        f"hobs: error: the swarm did not come up: no sign of {', '.join(missing)}", file=sys.stderr
    )
    for member in swarm.failed_early():
        print(
            f"--- {member.name} exited with status {member.exit_code}; {member.log}:",
            file=sys.stderr,
        )
        print(swarm.tail(member), file=sys.stderr)


def _show(summary: dict, out: Path, written: list[Path], timing: dict) -> None:
    stdout.print(
        f"{summary['name']}: {len(summary['event_times'])} events recorded; final relative error "
        f"{fmt(summary['final_relative_error'], 3)}, empirical rate {fmt(summary['empirical_rate'], 3)}/s "
        f"(simulator's local observers {fmt(summary['observer_rate'], 3)}/s); run took "
        f"{timing['run_wall_s']:.2f} s after a {timing['startup_s']:.2f} s start-up"
    )
    for path in [out / "recording.db", out / "summary.json", *written, out / "logs"]:
        stdout.print(f"wrote {path}")
