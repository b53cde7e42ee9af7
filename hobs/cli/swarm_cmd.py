"""``hobs swarm up CONFIG``: the whole swarm as processes on this machine, with a live view;
``hobs swarm kill|restart|stop|cont WHO``: faults on a running swarm."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hobs.cli.client import add_client_arguments, joined, member_endpoint, resolve, wait_for
from hobs.cli.common import add_command, analyze_and_warn, fmt, load_design, stderr, stdout
from hobs.deploy import registry
from hobs.errors import HobsError
from hobs.protocol.keys import check_swarm

if TYPE_CHECKING:
    from hobs.deploy.swarm import Swarm

READY_TIMEOUT = 30.0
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
    up.add_argument("--out", metavar="RUN", help="run directory (default: runs/NAME)")
    up.add_argument("--swarm", metavar="NAME", help="swarm name (default: the config's name)")
    up.add_argument("--quiet", action="store_true", help="no live view, only the final summary")
    faults = up.add_argument_group(
        "scripted faults (WHO is an agent label, plant, topology or recorder; "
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
    add_client_arguments(watch)
    watch.set_defaults(func=lambda a: asyncio.run(run_watch(a)))

    for action, what in (
        ("kill", "SIGKILL a member of a running swarm (as kill -9 PID would)."),
        ("restart", "Restart a member: it rejoins and converges again."),
        ("stop", "Freeze a member (SIGSTOP): only the lease notices."),
        ("cont", "Thaw a frozen member (SIGCONT)."),
    ):
        cmd = add_command(actions, action, what, f"hobs swarm {action} 2")
        cmd.add_argument("who", metavar="WHO", help="an agent label, plant, topology or recorder")
        add_client_arguments(cmd)
        cmd.set_defaults(func=run_control)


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
    name = design.name if args.swarm is None else args.swarm
    try:
        check_swarm(name)
    except ValueError as exc:
        raise HobsError(f"--swarm: {exc}") from None
    if registry.lookup(name) is not None:
        raise HobsError(f"a swarm named {name!r} is already running here; give --swarm NAME")
    constants = analyze_and_warn(design)
    out = Path(args.out) if args.out else Path("runs") / name
    return asyncio.run(up(args, design, constants, name, out, scripted, network))


async def up(
    args: argparse.Namespace,
    design,
    constants,
    name: str,
    out: Path,
    scripted: list,
    network: dict[str, Any],
) -> int:
    from hobs.deploy.swarm import FaultClock, Swarm

    loop = asyncio.get_running_loop()
    interrupted = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        loop.add_signal_handler(sig, interrupted.set)
    swarm = Swarm(Path(args.config), design, name, args.mode, args.speed, out, network)
    swarm.scripted = list(scripted)
    try:
        swarm.prepare()
    except OSError as exc:
        raise HobsError(f"--out: cannot write the run directory {out}: {exc.strerror}") from None
    swarm.clock = FaultClock(args.mode, args.speed)
    started = time.monotonic()
    outcome: dict[str, Any] = {"code": 0, "ended": None, "timing": {}, "recorder": None}
    try:
        await swarm.start()
        await _run(args, swarm, name, out, scripted, interrupted, started, outcome)
    finally:
        await swarm.stop()  # also when joining failed; a no-op after the stop in _run
        try:
            swarm.write_manifest()
        except OSError as exc:
            swarm.warn("not_written", f"could not write {out / 'processes.json'}: {exc.strerror}")
    if outcome["code"] == 130:
        stderr.print("interrupted: every process stopped")
    return _finish(swarm, design, constants, out, outcome)


async def _run(
    args: argparse.Namespace,
    swarm: Swarm,
    name: str,
    out: Path,
    scripted: list,
    interrupted: asyncio.Event,
    started: float,
    outcome: dict[str, Any],
) -> None:
    """Join the swarm, wait for every member, run until the end, an interrupt or a failure,
    then stop the members before leaving the session (closing it can block on a frozen one)."""
    from rich.live import Live

    from hobs.deploy.monitor import Monitor, refresh
    from hobs.protocol.messages import Wire

    design, clock = swarm.design, swarm.clock
    wire = Wire(name, design.n, [a.s_i for a in design.agents], design.q, design.events)
    async with joined(name, swarm.endpoints, listen=[swarm.launcher_endpoint]) as (link, keys):
        swarm.link = link
        try:
            live_view = stdout.is_terminal and not args.quiet
            monitor = Monitor(link, keys, design, wire)
            if live_view:
                monitor.attach()
            link.subscribe(keys.clock, lambda s: _on_clock(wire, clock, monitor, s))
            link.queryable(keys.launcher, lambda q: _on_control(swarm, design.m, q))
            link.queryable(
                keys.status("launcher"), lambda q: _launcher_status(swarm, link, started, q)
            )
            link.token(keys.alive("launcher"))
            wanted, seen = set(swarm.members), set()
            ready = asyncio.ensure_future(wait_for(link, keys, wanted, READY_TIMEOUT, seen))

            def up() -> bool:  # a short lockstep run can be over before we saw every token
                done = {m.name for m in swarm.members.values() if m.exit_code == 0}
                return wanted <= seen | done

            while not ready.done() and not interrupted.is_set() and not swarm.failed_early():
                swarm.exited.clear()
                await _first(
                    ready, interrupted, swarm.exited, asyncio.ensure_future(asyncio.sleep(0.1))
                )
                if up() or (not swarm.running() and not swarm.failed_early()):
                    break
            ready.cancel()
            if interrupted.is_set():
                outcome["code"] = 130
                return
            if swarm.failed_early() or (not up() and swarm.running()):
                _report_startup_failure(swarm, seen)
                outcome["code"] = 1
                outcome["startup_failed"] = True
                return
            monitor.settled = True
            up_after = time.monotonic() - started
            if not args.quiet:
                stderr.print(
                    f"swarm {name!r}: {len(wanted)} processes up in {up_after:.2f} s "
                    f"({args.mode}{'' if args.mode == 'lockstep' else f', speed {args.speed:g}'}); "
                    f"run directory {out}"
                )
            faults = asyncio.ensure_future(swarm.run_faults(scripted))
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
            faults.cancel()
            with contextlib.suppress(Exception, asyncio.CancelledError):
                await poller
                await faults
            if interrupted.is_set():
                outcome["code"] = 130
                finished.cancel()
            else:
                outcome["ended"] = finished.result()
            outcome["timing"] = {
                "startup_s": up_after,
                "run_wall_s": time.monotonic() - started - up_after,
            }
            outcome["recorder"] = await _recorder_status(link, keys)
        finally:
            swarm.link = None
            await swarm.stop()


async def _recorder_status(link: Any, keys: Any) -> dict[str, Any] | None:
    """The recorder's last word on what it wrote (None if it does not answer)."""
    from hobs.deploy.monitor import statuses

    with contextlib.suppress(Exception):
        return (await statuses(link, keys, 0.5, key=keys.status("recorder"))).get("recorder/0")
    return None


def _finish(swarm: Swarm, design, constants, out: Path, outcome: dict[str, Any]) -> int:
    """The summary of the run, with what makes its numbers mean less than they seem."""
    from hobs.files import write_atomic
    from hobs.report.runs import report_run

    code, ended = outcome["code"], outcome["ended"]
    if outcome.get("startup_failed"):
        return code
    if ended == "cannot_write":
        recorder = swarm.members["recorder/0"]
        why = _last_line_with(recorder.log, "cannot write") or (
            f"cannot write {out / 'recording.db'} (the recorder exited with status 74)"
        )
        t = swarm.clock.t if swarm.clock is not None else 0.0
        swarm.warn(
            "recorder_failed",
            f"the recorder stopped: {why}; the run was stopped at t = {t:.6g} s",
            t,
        )
        print(f"hobs: error: {why}; the run was stopped at t = {t:.6g} s", file=sys.stderr)
        code = 1
    elif ended == "stalled":
        code = 1
    extra = {
        "wall": outcome["timing"],
        "faults_injected": swarm.faults_done,
        "warnings": swarm.warnings,
    }
    if outcome["recorder"] is not None:
        extra["recorder"] = outcome["recorder"]
    try:
        try:
            summary, written = report_run(out, design, constants, plot=True, extra=extra)
        except OSError as exc:  # the figures, on a full disk: the numbers still count
            summary, written = report_run(out, design, constants, extra=extra)
            print(
                f"hobs: error: the figures were not written: {exc.strerror or exc}", file=sys.stderr
            )
            code = code or 1
    except (HobsError, OSError) as exc:
        print(f"hobs: error: no summary of the run: {exc}", file=sys.stderr)
        for warning in swarm.warnings:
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
    _show(summary, out, written, outcome["timing"])
    return code


def _last_line_with(path: Path, text: str) -> str | None:
    """The end of the last line of the log at ``path`` that contains ``text``, from it on."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if text in line:
            return line[line.index(text) :]
    return None


def _on_clock(wire, clock, monitor, sample) -> None:
    from hobs.protocol.codec import Rejected

    with contextlib.suppress(Rejected):
        c = wire.read_clock(sample.payload.to_bytes())
        clock.on_clock(c.t, c.wall0, c.k)


def _launcher_status(swarm: Swarm, link: Any, started: float, query) -> None:
    import os
    import socket

    import msgpack

    status = {
        "role": "launcher",
        "id": 0,
        "swarm": swarm.swarm,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "uptime_s": time.monotonic() - started,
        "mode": swarm.mode,
        "t": swarm.clock.t if swarm.clock is not None else 0.0,
        "members": {m.name: {"pid": m.pid, "running": m.running} for m in swarm.members.values()},
        "faults_done": list(swarm.faults_done),
        "released": list(swarm.released),
        "queryables": list(link.queryables),
    }
    query.reply(swarm.keys.status("launcher"), msgpack.packb(status, use_bin_type=True))


def _on_control(swarm: Swarm, m: int, query) -> None:
    """``control/launcher``: ``{"op": "kill" | "restart" | "stop" | "cont", "who": ...}``."""
    import msgpack

    from hobs.deploy.faults import Fault, member

    def reply(ok: bool, message: str) -> None:
        query.reply(
            swarm.keys.launcher, msgpack.packb({"ok": ok, "message": message}, use_bin_type=True)
        )

    try:
        body = msgpack.unpackb(
            query.payload.to_bytes() if query.payload is not None else b"", raw=False
        )
        op = body["op"]
        if op not in FAULT_FLAGS:
            raise ValueError(f"unknown operation {op!r}")
        target = member(str(body["who"]), m, "who")
    except Exception as exc:  # any malformed request gets an answer, never a crash
        reply(False, f"bad request: {exc}")
        return

    async def carry_out() -> None:
        result = await swarm.act(Fault(swarm.sim_time, op, target))
        reply(not result.startswith(("no member", f"{target} is not")), result)

    swarm.link.spawn(carry_out())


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
    from hobs.report.summary import warning_lines

    stdout.print(
        f"{summary['name']}: {len(summary['event_times'])} events recorded; final relative error "
        f"{fmt(summary['final_relative_error'], 3)}, empirical rate {fmt(summary['empirical_rate'], 3)}/s "
        f"(simulator's local observers {fmt(summary['observer_rate'], 3)}/s); run took "
        f"{timing.get('run_wall_s', 0.0):.2f} s after a {timing.get('startup_s', 0.0):.2f} s start-up"
    )
    for fault in summary.get("faults_injected", []):
        stdout.print(f"  {fault}")
    for line in warning_lines(summary):
        stdout.print(line, markup=False, soft_wrap=True)
    for path in [out / "recording.db", *written, out / "logs"]:
        stdout.print(f"wrote {path}")


async def run_watch(args: argparse.Namespace) -> int:
    """The view of ``swarm up``, from another terminal, until the run ends or Ctrl-C."""
    from rich.live import Live

    from hobs.deploy.monitor import Monitor
    from hobs.deploy.runtime import cached_design
    from hobs.protocol.messages import Wire

    swarm, endpoints, entry = resolve(args.swarm, args.connect)
    if args.config:
        design = load_design(args.config)
    elif entry and entry.get("design"):
        try:
            design = cached_design(entry["design"])
        except (OSError, HobsError) as exc:
            raise HobsError(
                f"--config: the swarm's design is unreadable ({exc}); give CONFIG"
            ) from None
    else:
        raise HobsError("--config: give the swarm's config for a swarm started elsewhere")
    wire = Wire(swarm, design.n, [a.s_i for a in design.agents], design.q, design.events)
    loop = asyncio.get_running_loop()
    interrupted = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, interrupted.set)
    async with joined(swarm, endpoints, listen=False) as (link, keys):
        monitor = Monitor(link, keys, design, wire)
        if entry and entry.get("run"):
            from hobs.recorder.store import recent_faults

            monitor.events += [
                f"{kind} at t = {t:.4g} s: {detail}"
                for t, kind, detail in recent_faults(entry["run"])
            ]
        monitor.attach()
        seen = await wait_for(link, keys, {"plant/0"}, args.timeout)
        if not seen:
            raise HobsError(f"swarm {swarm!r}: no process answered within {args.timeout:g} s")
        title = f"swarm {swarm}"
        await monitor.poll()
        monitor.settled = True  # from now on, an agent without a token is dead
        if args.once:  # long enough for an estimate of every live agent, and a rate
            deadline = time.monotonic() + args.timeout
            while time.monotonic() < deadline and not monitor.ended:
                await asyncio.sleep(0.25)
                await monitor.poll(timeout=0.3)
                live = [a.id for a in design.agents if monitor.alive.get(f"agent/{a.id}")]
                if all(
                    monitor.error(a) is not None and f"agent/{a}" in monitor.rates for a in live
                ):
                    break
            stdout.print(monitor.render(title))
            return 0
        quiet_since: float | None = None
        with Live(monitor.render(title), console=stdout, refresh_per_second=4) as live:
            while not interrupted.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(interrupted.wait(), 0.25)
                await monitor.poll(timeout=0.3)
                live.update(monitor.render(title))
                gone = not any(monitor.alive.get(f"agent/{a.id}") for a in design.agents)
                if monitor.ended or gone:  # over, or nobody left: stop after 2 s of that
                    quiet_since = quiet_since or time.monotonic()
                    if time.monotonic() - quiet_since > 2.0:
                        break
                else:
                    quiet_since = None
    return 0


def run_control(args: argparse.Namespace) -> int:
    return asyncio.run(control(args))


async def control(args: argparse.Namespace) -> int:
    import msgpack

    swarm, endpoints, entry = resolve(args.swarm, args.connect)
    async with joined(swarm, member_endpoint(entry, "launcher", endpoints), listen=False) as (
        link,
        keys,
    ):
        if "launcher/0" not in await wait_for(link, keys, {"launcher/0"}, args.timeout):
            raise HobsError(
                f"swarm {swarm!r} has no launcher answering (was it started with 'hobs swarm up'?)"
            )
        payload = msgpack.packb({"op": args.action, "who": args.who}, use_bin_type=True)
        replies = await link.get(keys.launcher, payload, timeout=args.timeout)
    if not replies:
        raise HobsError(
            f"swarm {swarm!r} has no launcher answering (was it started with 'hobs swarm up'?)"
        )
    reply = msgpack.unpackb(replies[0].payload.to_bytes(), raw=False)
    if not reply.get("ok"):
        print(f"hobs: error: {reply.get('message')}", file=sys.stderr)
        return 2
    print(reply["message"])
    return 0
