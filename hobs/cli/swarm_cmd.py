"""``hobs swarm up CONFIG``: the whole swarm as processes on this machine, with a live view;
``hobs swarm kill|restart|pause|resume WHO``: faults on a running swarm; ``hobs swarm list``
and ``hobs swarm down NAME``."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hobs import rundir
from hobs.cli.client import (
    add_client_arguments,
    credential,
    joined,
    member_endpoint,
    refusal,
    require,
    resolve,
    wait_for,
)
from hobs.cli.common import add_command, analyze_and_warn, fmt, load_design, rate, stderr, stdout
from hobs.deploy import registry
from hobs.errors import HobsError
from hobs.protocol.keys import check_swarm
from hobs.recorder.live import DEFAULT_HOST, DEFAULT_PORT

if TYPE_CHECKING:
    from hobs.core.design import Design
    from hobs.core.theory import Constants
    from hobs.deploy.deployment import Deployment
    from hobs.deploy.faults import Fault
    from hobs.deploy.launcher import Outcome
    from hobs.deploy.monitor import Monitor
    from hobs.deploy.swarm import Plan

VIEW_REFRESH = 0.25
"""Seconds between two redraws of the live view."""
FAULT_FLAGS = ("kill", "restart", "stop", "cont")
NETWORK_FLAGS = ("drop", "delay", "jitter", "duplicate", "reorder")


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
        "hobs swarm up examples/resilient4.toml --kill 2@8 --restart 2@15",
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
    up.add_argument(
        "--out",
        metavar="RUN",
        help="run directory (default: a new runs/NAME/<time>, linked from runs/NAME/latest)",
    )
    up.add_argument("--force", action="store_true", help="replace the previous run in --out RUN")
    up.add_argument("--swarm", metavar="NAME", help="swarm name (default: the config's name)")
    up.add_argument("--quiet", action="store_true", help="no live view, only the final summary")
    up.add_argument(
        "--json",
        action="store_true",
        help="no live view; print the run's summary (as in summary.json) as one JSON object",
    )
    up.add_argument(
        "--deploy",
        metavar="DEPLOY",
        help="a deployment file: which host runs which member (see the README's Several hosts)",
    )
    up.add_argument(
        "--links",
        choices=("auto", "mesh", "hub"),
        default="auto",
        help="how members reach each other on this machine: mesh, every process linked to "
        "every other; hub, every process a client of one Zenoh router (router/0), which "
        "costs a hop but no per-peer idle work (auto: hub from 16 agents on)",
    )
    up.add_argument(
        "--spawn",
        choices=("fork", "exec"),
        default="fork",
        help="how members start on this machine: fork, each forked from one process that has "
        "imported what they run (30 agents up in 2 s instead of 5, their common pages shared); "
        "exec, each a new Python (without --deploy; default fork)",
    )
    up.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP, no credentials, no access policy: anyone who reaches a port may "
        "read and write everything (default: mutual TLS and the access policy, see "
        "'hobs creds')",
    )
    up.add_argument(
        "--no-figures",
        action="store_true",
        help="skip figure.png and agents.png (about 2 s); 'hobs report RUN --plot' draws them",
    )
    up.add_argument(
        "--foxglove",
        nargs="?",
        const=str(DEFAULT_PORT),
        metavar="[HOST:]PORT",
        help=f"serve the run live to Foxglove over WebSocket (the recorder does; default "
        f"{DEFAULT_HOST}:{DEFAULT_PORT}; no credentials: anyone who reaches that address "
        f"reads it; needs foxglove-sdk)",
    )
    faults = up.add_argument_group(
        "scripted faults (WHO is an agent label, plant, topology, recorder or router/N; "
        "T in simulated seconds; repeatable; added to the config's [[faults]])"
    )
    for flag, what in (
        ("kill", "SIGKILL"),
        ("restart", "kill if alive, then start again"),
        ("stop", "SIGSTOP: freeze"),
        ("cont", "SIGCONT: thaw"),
    ):
        faults.add_argument(f"--{flag}", action="append", default=[], metavar="WHO@T", help=what)
    network = up.add_argument_group("network faults (override the config's [network] table)")
    network.add_argument(
        "--drop", type=float, metavar="P", help="drop probability of every y and z"
    )
    network.add_argument("--delay", type=float, metavar="S", help="added delay, seconds")
    network.add_argument(
        "--jitter", type=float, metavar="S", help="uniform +- jitter on the delay, seconds"
    )
    network.add_argument(
        "--duplicate", type=float, metavar="P", help="probability of a second copy"
    )
    network.add_argument(
        "--reorder", type=float, metavar="P", help="probability of being overtaken"
    )
    up.set_defaults(func=run_up)

    watch = add_command(
        actions,
        "watch",
        "A live view of a running swarm: per agent liveness, error, iterations/s, late and missing.",
        "hobs swarm watch --swarm resilient4",
    )
    watch.add_argument(
        "--config", metavar="CONFIG", help="the swarm's config (default: from the local registry)"
    )
    watch.add_argument("--once", action="store_true", help="print the view once and exit")
    watch.add_argument(
        "--json",
        action="store_true",
        help="one JSON object per refresh (with --once: one), instead of the table",
    )
    add_client_arguments(watch)
    watch.set_defaults(func=lambda a: asyncio.run(run_watch(a)))

    for action, what in (
        ("kill", "SIGKILL a member of a running swarm (as kill -9 PID would)."),
        ("restart", "Restart a member: it rejoins and converges again."),
        ("pause", "Freeze a member (SIGSTOP): only the lease notices."),
        ("resume", "Thaw a frozen member (SIGCONT)."),
        ("stop", "The same as pause (SIGSTOP; kept for scripts: 'swarm down' ends a swarm)."),
        ("cont", "The same as resume (SIGCONT; kept for scripts)."),
    ):
        cmd = add_command(actions, action, what, f"hobs swarm {action} 2")
        cmd.add_argument(
            "who", metavar="WHO", help="an agent label, plant, topology, recorder or router/N"
        )
        cmd.add_argument(
            "--json",
            action="store_true",
            help="print the launcher's answer as one JSON object (exit 2 if refused)",
        )
        add_client_arguments(cmd)
        cmd.set_defaults(func=run_control, launcher_action=SIGNAL_OF.get(action, action))

    listing = add_command(
        actions, "list", "The swarms running on this machine.", "hobs swarm list --json"
    )
    listing.add_argument("--json", action="store_true", help="one JSON object per swarm")
    listing.set_defaults(func=run_list)
    down = add_command(
        actions,
        "down",
        "End a running swarm (as Ctrl-C on its 'swarm up' would: every member stops).",
        "hobs swarm down paper",
    )
    down.add_argument("name", metavar="NAME", help="the swarm (see 'hobs swarm list')")
    down.add_argument(
        "--timeout", type=float, default=10.0, metavar="S", help="seconds to wait (default 10)"
    )
    down.set_defaults(func=run_down)


SIGNAL_OF = {"pause": "stop", "resume": "cont"}
"""The launcher's name of each action (``LauncherRequest``)."""


def run_list(args: argparse.Namespace) -> int:
    from rich.table import Table

    entries = registry.running()
    if args.json:
        for e in entries:
            keys = ("swarm", "pid", "mode", "speed", "agents", "duration", "run", "secure")
            print(
                json.dumps({k: e.get(k) for k in keys} | {"uptime_s": time.time() - e["started"]})
            )
        return 0
    if not entries:
        print("no swarm is running here")
        return 0
    table = Table("swarm", "mode", "agents", "launcher pid", "uptime", "run directory")
    for e in entries:
        mode = e["mode"] + ("" if e["mode"] == "lockstep" else f" x{e['speed']:g}")
        up = f"{time.time() - e['started']:.0f} s"
        table.add_row(e["swarm"], mode, str(e["agents"]), str(e["pid"]), up, e["run"])
    stdout.print(table)
    return 0


def run_down(args: argparse.Namespace) -> int:
    import os

    entry = registry.lookup(args.name)
    if entry is None:
        names = ", ".join(e["swarm"] for e in registry.running()) or "none is"
        raise HobsError(f"NAME: no swarm named {args.name!r} is running here ({names} running)")
    pid = int(entry["pid"])
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline:
        if registry.lookup(args.name) is None:
            print(f"swarm {args.name!r} is down (its run directory: {entry['run']})")
            return 0
        time.sleep(0.05)
    raise HobsError(
        f"swarm {args.name!r}: its launcher (pid {pid}) is still running after {args.timeout:g} s"
    )


def run_up(args: argparse.Namespace) -> int:
    from hobs import config as config_module
    from hobs.cli.common import check_network_flag, check_positive
    from hobs.deploy import faults as fault_module

    check_positive("--speed", args.speed)
    check_positive("--duration", args.duration, " of seconds")
    for flag in NETWORK_FLAGS:
        check_network_flag(flag, getattr(args, flag))
    design = load_design(args.config, args.duration)
    cfg = config_module.load(args.config)
    scripted = fault_module.from_config(cfg)
    for flag in FAULT_FLAGS:
        scripted += [fault_module.from_cli(flag, text, design.m) for text in getattr(args, flag)]
    network = cfg.network.model_dump(by_alias=True)
    network.update({f: getattr(args, f) for f in NETWORK_FLAGS if getattr(args, f) is not None})
    deployed, links = _layout(args, design.m, scripted)
    name = design.name if args.swarm is None else args.swarm
    try:
        check_swarm(name)
    except ValueError as exc:
        raise HobsError(f"--swarm: {exc}") from None
    registry.claim(name)  # held until this process ends: a second swarm up of NAME is refused
    if args.out:  # before anything is made or started
        rundir.refuse_previous(args.out, args.force, user=_user(name), swarm=name)
    if args.foxglove is not None:
        from hobs.recorder import live

        live.require_sdk()
        args.foxglove = live.address(args.foxglove)
        if not args.deploy:  # elsewhere the recorder says so, if it cannot listen there
            live.check_free(*args.foxglove)
    constants = analyze_and_warn(design)
    return asyncio.run(up(args, design, constants, name, scripted, network, deployed, links))


def _layout(
    args: argparse.Namespace, m: int, scripted: list[Fault]
) -> tuple[Deployment | None, str]:
    """``(deployment, links)``: the hosts ``--deploy`` names and how members are linked,
    checked before anything is made, with the scripted faults on routers the layout has."""
    from hobs.deploy import deployment
    from hobs.deploy import faults as fault_module
    from hobs.deploy.swarm import router_count

    deployed = None
    if args.deploy:
        try:
            deployed = deployment.load(args.deploy, m)
        except HobsError as exc:
            raise HobsError(f"--deploy {args.deploy}: {exc}") from None
        if args.links == "hub":  # what the arguments say before what the machine has
            raise HobsError(
                "--links hub: a deployment file places its routers itself (router = true on a host)"
            )
    links = links_of(args.links, m, deployed is not None)
    fault_module.check_routers(scripted, router_count(deployed, links))  # the config first
    fault_module.check_hosts(scripted, deployed, args.mode)
    if deployed is not None:
        try:
            deployment.check_here(deployed, args.deploy)
        except HobsError as exc:
            raise HobsError(f"--deploy {args.deploy}: {exc}") from None
    return deployed, links


async def up(
    args: argparse.Namespace,
    design: Design,
    constants: Constants,
    name: str,
    scripted: list[Fault],
    network: dict[str, Any],
    deployed: Deployment | None,
    links: str,
) -> int:
    """Lay out the run, launch it (``hobs.deploy.launcher``) with the live view, and print
    its summary."""
    from hobs.deploy import launcher
    from hobs.deploy.forkserver import ForkServer
    from hobs.deploy.monitor import Monitor
    from hobs.deploy.swarm import Plan, ProcessSpawner, Swarm
    from hobs.protocol.messages import Wire

    loop = asyncio.get_running_loop()
    interrupted = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        loop.add_signal_handler(sig, interrupted.set)
    user = _user(name)
    out = (
        rundir.claim(args.out, args.force, user=user, swarm=name)
        if args.out
        else rundir.new(name, user=user, swarm=name)
    )
    plan = Plan(Path(args.config), design, name, args.mode, args.speed, out, network, scripted)
    plan.secure = not args.insecure
    plan.deployment = deployed
    plan.links = links
    plan.foxglove = args.foxglove
    fork = args.spawn == "fork" and deployed is None
    forks = ForkServer(out / "logs" / "forkserver.log") if fork else None
    try:
        plan.prepare()
    except OSError as exc:
        if forks is not None:
            forks.close()
        raise HobsError(f"--out: cannot write the run directory {out}: {exc.strerror}") from None
    except BaseException:
        if forks is not None:
            forks.close()
        raise
    launcher_credential = None
    if plan.secure:
        from hobs.deploy import creds

        launcher_credential = creds.identity(creds.directory(out) / "launcher.0", name)
    live_view = stdout.is_terminal and not args.quiet and not args.json
    is_up = asyncio.Event()

    def on_up(seconds: float) -> None:
        is_up.set()
        if not args.quiet:
            speed = "" if args.mode == "lockstep" else f", speed {args.speed:g}"
            hub = ", a hub: every member a client of router/0" if plan.links == "hub" else ""
            stderr.print(
                f"swarm {name!r}: {len(plan.members)} processes up in {seconds:.2f} s "
                f"({args.mode}{speed}{hub}){_open(plan)}; run directory {out}",
                markup=False,
                soft_wrap=True,  # one line, whatever the width: the path is copied from it
            )
        if plan.foxglove is not None:
            stderr.print(_foxglove_line(plan), markup=False, soft_wrap=True)

    async with joined(
        name,
        plan.endpoints,
        listen=[plan.launcher_endpoint],
        wire=Wire.of(name, design),
        role="launcher",
        ident=0,
        credential=launcher_credential,
    ) as port:
        swarm = Swarm(plan, port, ProcessSpawner(forks))
        monitor = Monitor(port, design) if live_view else None
        task = asyncio.ensure_future(
            launcher.run(port, swarm, interrupted=interrupted, monitor=monitor, on_up=on_up)
        )
        try:
            if monitor is not None:
                await _live(task, is_up, monitor, f"swarm {name} ({args.mode}){_open(plan)}")
            outcome = await task
        finally:
            if not task.done():  # the view failed: the launcher still stops every member
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
    if outcome.code == 130:
        stderr.print("interrupted: every process stopped")
    return _finish(
        plan, design, constants, out, outcome, figures=not args.no_figures, as_json=args.json
    )


OPEN = " OPEN (--insecure: plain TCP, no authentication, no access control)"
"""What the start line and the live view say of a swarm anyone who reaches it may use."""


def _open(plan: Plan) -> str:
    return "" if plan.secure else OPEN


def _user(name: str) -> str:
    """Who holds a swarm's run directory, as its refusal names it."""
    return f"the running swarm {name!r}"


def links_of(asked: str, m: int, deployed: bool) -> str:
    """The layout ``--links`` asks for, ``auto`` made concrete (``Plan.links``)."""
    from hobs.deploy.swarm import HUB_FROM

    if asked != "auto":
        return asked
    return "hub" if m >= HUB_FROM and not deployed else "mesh"


def _foxglove_line(plan: Plan) -> str:
    """Where to point Foxglove; with ``--deploy``, on which host the recorder serves it."""
    from hobs.recorder.live import url

    assert plan.foxglove is not None
    line = f"foxglove live view on {url(*plan.foxglove)}"
    recorder = plan.members["recorder/0"]
    if recorder.prefix or recorder.remote is not None:
        line += f" (served by the recorder on host {recorder.host})"
    return line


async def _live(task: asyncio.Future, is_up: asyncio.Event, monitor: Monitor, title: str) -> None:
    """The live view from the monitor's data, from the swarm being up until the launcher
    is done."""
    from rich.live import Live

    waiting = asyncio.ensure_future(is_up.wait())
    await asyncio.wait([task, waiting], return_when=asyncio.FIRST_COMPLETED)
    waiting.cancel()
    if task.done():
        return
    with Live(monitor.render(title), console=stdout, refresh_per_second=4) as live:
        while not task.done():
            await asyncio.wait([task], timeout=VIEW_REFRESH)
            live.update(monitor.render(title))


def _finish(
    plan: Plan,
    design: Design,
    constants: Constants,
    out: Path,
    outcome: Outcome,
    figures: bool = True,
    as_json: bool = False,
) -> int:
    """The summary of the run, with what makes its numbers mean less than they seem."""
    from hobs.files import write_atomic
    from hobs.report.runs import report_run

    code = outcome.code
    if outcome.ended == "startup_failed":
        _report_startup_failure(plan, outcome.missing)
        return code
    if outcome.ended == "run_dir_gone":  # nothing is left to summarize or write into
        (gone,) = [w for w in outcome.warnings if w["kind"] == "run_dir_gone"]
        print(f"hobs: error: {gone['message']}", file=sys.stderr)
        return code
    if outcome.error is not None:
        print(f"hobs: error: {outcome.error}", file=sys.stderr)
    extra: dict[str, Any] = {
        "wall": outcome.wall,
        "links": plan.links,
        "faults_injected": outcome.faults_done,
        "membership_seen": [dataclasses.asdict(m) for m in outcome.membership_seen],
        "warnings": outcome.warnings,
    }
    if outcome.recorder is not None:
        extra["recorder"] = dataclasses.asdict(outcome.recorder)
    try:
        try:
            summary, written = report_run(out, design, constants, plot=figures, extra=extra)
        except OSError as exc:  # the figures, on a full disk: the numbers still count
            summary, written = report_run(out, design, constants, extra=extra)
            print(
                f"hobs: error: the figures were not written: {exc.strerror or exc}", file=sys.stderr
            )
            code = code or 1
    except (HobsError, OSError) as exc:
        why = (
            f"{exc.args[0]} was never written (the run ended before the recorder wrote anything)"
            if isinstance(exc, FileNotFoundError) and exc.args
            else str(exc)
        )
        print(f"hobs: error: no summary of the run: {why}", file=sys.stderr)
        for warning in outcome.warnings:
            print(f"warning: {warning['message']}", file=sys.stderr)
        return code or 1
    try:
        write_atomic(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    except OSError as exc:
        print(
            f"hobs: error: could not write {out / 'summary.json'}: {exc.strerror}", file=sys.stderr
        )
        code = code or 1
    else:
        written = [out / "summary.json", *written]
    if as_json:
        from hobs.report.summary import dumps

        print(dumps(summary))
    else:
        _show(summary, out, written, outcome.wall)
    return code


def _report_startup_failure(plan: Plan, missing: list[str]) -> None:
    print(
        f"hobs: error: the swarm did not come up: no sign of {', '.join(missing)}", file=sys.stderr
    )
    for member in plan.failed_early():
        print(
            f"--- {member.name} exited with status {member.exit_code}; {member.log}:",
            file=sys.stderr,
        )
        print(plan.tail(member), file=sys.stderr)


def _show(summary: dict, out: Path, written: list[Path], timing: dict) -> None:
    from hobs.report.summary import misses_line, warning_lines

    stdout.print(
        f"{summary['name']}: {len(summary['event_times'])} events recorded; final relative error "
        f"{fmt(summary['final_relative_error'], 3)}, empirical rate {rate(summary['empirical_rate'])} "
        f"(simulator's local observers {fmt(summary['observer_rate'], 3)}/s); run took "
        f"{timing.get('run_wall_s', 0.0):.2f} s after a {timing.get('startup_s', 0.0):.2f} s start-up"
    )
    for fault in summary.get("faults_injected", []):
        stdout.print(f"  {fault}")
    misses = misses_line(summary)
    if misses is not None:
        stdout.print(misses, markup=False, soft_wrap=True)
    for line in warning_lines(summary):
        stdout.print(line, markup=False, soft_wrap=True)
    stdout.print(  # a path is never cut by a line break: it is copied from here
        f"wrote {out / 'recording.db'}{_incomplete(summary.get('recorder'))}",
        markup=False,
        soft_wrap=True,
    )
    for path in [*written, out / "logs"]:
        stdout.print(f"wrote {path}", markup=False, soft_wrap=True)


def _incomplete(recorder: object) -> str:
    """`` (incomplete: N rows not written)`` when the recorder's final account says so."""
    if not isinstance(recorder, dict) or recorder.get("closed") is not True:
        return ""
    missing = sum(v for k in ("unwritten", "lost") if isinstance(v := recorder.get(k), int))
    return f" (incomplete: {missing} rows not written)" if missing else ""


async def run_watch(args: argparse.Namespace) -> int:
    """The view of ``swarm up``, from another terminal, until the run ends or Ctrl-C."""
    from rich.live import Live

    from hobs.deploy import designs
    from hobs.deploy.monitor import Monitor
    from hobs.deploy.swarm import wait_event
    from hobs.protocol.messages import Wire

    swarm, endpoints, entry = resolve(args.swarm, args.connect)
    if args.config:
        design = load_design(args.config)
    elif entry and entry.get("run"):
        try:
            design = designs.read(Path(entry["run"]), entry.get("duration"))
        except (OSError, HobsError) as exc:
            raise HobsError(
                f"--config: the swarm's design is unreadable ({exc}); give CONFIG"
            ) from None
    else:
        raise HobsError("--config: give the swarm's config for a swarm started elsewhere")
    loop = asyncio.get_running_loop()
    interrupted = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, interrupted.set)
    me = credential(args.identity, swarm, endpoints, entry, "operator")
    wire = Wire.of(swarm, design)
    async with joined(swarm, endpoints, wire=wire, credential=me) as port:
        monitor = Monitor(port, design, refusal(me, "subscribe", port.keys.truth) is None)
        if entry and entry.get("run"):
            from hobs.recorder.store import recent_faults

            monitor.events += [
                f"{kind} at t = {t:.4g} s: {detail}"
                for t, kind, detail in recent_faults(entry["run"])
            ]
        monitor.attach()
        seen = await wait_for(port, {"plant/0"}, args.timeout)
        if not seen:
            raise HobsError(f"swarm {swarm!r}: no process answered within {args.timeout:g} s")
        title = f"swarm {swarm}" + ("" if not entry or entry.get("secure", True) else OPEN)
        await monitor.poll()
        monitor.settled = True  # from now on, an agent without a token is dead
        if args.once:  # long enough for an estimate of every live agent, and a rate
            deadline = time.monotonic() + args.timeout
            while time.monotonic() < deadline and not monitor.ended:
                await wait_event(interrupted, VIEW_REFRESH)
                await monitor.poll(timeout=0.3)
                live = [a.id for a in design.agents if monitor.alive.get(f"agent/{a.id}")]
                if interrupted.is_set() or all(
                    monitor.error(a) is not None and f"agent/{a}" in monitor.rates for a in live
                ):
                    break
            if args.json:
                print(json.dumps(monitor.snapshot()), flush=True)
            else:
                stdout.print(monitor.render(title))
            return 0
        quiet_since: float | None = None
        view = (
            contextlib.nullcontext()
            if args.json
            else Live(monitor.render(title), console=stdout, refresh_per_second=4)
        )
        with view as live:
            while not interrupted.is_set():
                await wait_event(interrupted, VIEW_REFRESH)
                await monitor.poll(timeout=0.3)
                if args.json:
                    print(json.dumps(monitor.snapshot()), flush=True)
                else:
                    live.update(monitor.render(title))
                gone = not any(monitor.alive.get(f"agent/{a.id}") for a in design.agents)
                if monitor.ended or gone:  # over, or nobody left: stop after 2 s of that
                    quiet_since = quiet_since or time.monotonic()
                    if time.monotonic() - quiet_since > 2.0:
                        break
                else:
                    quiet_since = None
    return 130 if interrupted.is_set() else 0  # Ctrl-C exits as for echo, keys and logs


def run_control(args: argparse.Namespace) -> int:
    return asyncio.run(control(args))


async def control(args: argparse.Namespace) -> int:
    """``hobs swarm kill|restart|stop|cont WHO``: a ``LauncherRequest`` to the launcher."""
    from hobs.deploy.faults import member
    from hobs.protocol.control import LauncherReply, LauncherRequest

    swarm, endpoints, entry = resolve(args.swarm, args.connect)
    agents = entry.get("agents") if entry else None
    who = member(args.who, agents if isinstance(agents, int) else None, "who")
    no_launcher = (
        f"swarm {swarm!r} has no launcher answering (was it started with 'hobs swarm up'?)"
    )
    me = credential(args.identity, swarm, endpoints, entry, "operator")
    require(me, "query", f"hobs/{swarm}/control/launcher")
    launcher = member_endpoint(entry, "launcher", endpoints)
    async with joined(swarm, launcher, listen=False, credential=me) as port:
        if "launcher/0" not in await wait_for(port, {"launcher/0"}, args.timeout):
            raise HobsError(no_launcher)
        replies = await port.query(
            port.keys.launcher,
            LauncherReply,
            LauncherRequest(args.launcher_action, who),
            timeout=args.timeout,
        )
    if not replies:
        raise HobsError(no_launcher)
    reply = replies[0]
    if args.json:
        answer = {"ok": reply.ok, "action": args.launcher_action, "who": who}
        print(json.dumps(answer | {"message": reply.message}))
        return 0 if reply.ok else 2
    if not reply.ok:
        print(f"hobs: error: {reply.message}", file=sys.stderr)
        return 2
    print(reply.message)
    return 0
