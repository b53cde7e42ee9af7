"""``hobs soak CONFIG``: random combined faults on real swarms, judged by invariants, seed
by seed (``hobs.soak``)."""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

from hobs.cli.common import add_command, load_design, stdout
from hobs.errors import HobsError


def add_parser(sub: argparse._SubParsersAction) -> None:
    from hobs.soak.schedule import KINDS

    p = add_command(
        sub,
        "soak",
        "Draw fault schedules from seeds (kills, pauses, partitions, restarts of every role, "
        "topology commands, network faults, host cuts; scripted and typed by an operator), run a swarm "
        "on each and check it against invariants: ends, clean, accounted, honest, converges, "
        "reproducible.",
        "hobs soak examples/resilient4.toml --seeds 10 --mode lockstep",
    )
    p.add_argument("config", metavar="CONFIG", help="the TOML config file")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--seeds", type=int, metavar="N", help="seeds 0..N-1 (default 5)")
    which.add_argument(
        "--seed", type=int, metavar="S", action="append", help="this seed (repeatable)"
    )
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument(
        "--speed", type=float, default=2.0, metavar="X", help="realtime speed-up (default 2)"
    )
    p.add_argument(
        "--deploy",
        metavar="DEPLOY",
        help="a deployment file (its routers are faulted too, and its agents' hosts cut off)",
    )
    p.add_argument("--links", choices=("mesh", "hub"), help="as for 'hobs swarm up'")
    p.add_argument(
        "--faults",
        metavar="KINDS",
        help=f"the kinds to draw, comma-separated, of {', '.join(KINDS)} (default: all there are)",
    )
    p.add_argument(
        "--by",
        choices=("both", "script", "operator"),
        default="both",
        help="who does the steps: drawn (both, the default), all [[faults]] entries (script), "
        "all commands typed while the run goes on (operator; partitions and host cuts are always scripted)",
    )
    p.add_argument(
        "--beyond",
        action="store_true",
        help="draw losses beyond what 'hobs check' says the config survives: the run must say so",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default="runs/soak",
        help="where runs and failing seeds go (default runs/soak)",
    )
    p.add_argument(
        "--json", action="store_true", help="print the seeds and the total as one JSON object"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hobs.deploy.faults import others_on
    from hobs.soak import soak_seed
    from hobs.soak.runner import Setup
    from hobs.soak.schedule import KINDS

    if args.seeds is not None and args.seeds <= 0:
        raise HobsError("--seeds: must be positive")
    if args.speed <= 0:
        raise HobsError("--speed: must be positive")
    seeds = args.seed if args.seed else list(range(args.seeds or 5))
    kinds = KINDS if not args.faults else tuple(k.strip() for k in args.faults.split(","))
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise HobsError(f"--faults: {unknown[0]!r} is not a kind of fault ({', '.join(KINDS)})")
    design = load_design(args.config)
    routers, hosts = 0, ()
    if args.deploy:
        from hobs.deploy import deployment

        deployed = deployment.load(args.deploy, design.m)
        routers = deployed.routers
        hosts = tuple(
            (h.name, tuple(h.agents))
            for h in deployed.hosts
            if h.start == "netns" and h.agents and not (h.plant or h.recorder)
            if args.mode == "realtime" or not others_on(h)
        )
    elif args.links == "hub":
        routers = 1
    if "router" in kinds and not routers and args.faults:
        raise HobsError("--faults router: the swarm has no router (give --links hub or --deploy)")
    if "cut" in kinds and not hosts and args.faults:
        raise HobsError(
            "--faults cut: no host to cut (give --deploy with agents on start = 'netns' hosts "
            "other than the plant's and the recorder's)"
        )
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HobsError(f"--out: cannot write {out}: {exc.strerror}") from None
    base = tomllib.loads(Path(args.config).read_text())
    setup = Setup(
        Path(args.config).resolve(),
        base,
        design,
        args.mode,
        args.speed,
        out.resolve(),
        Path(args.deploy).resolve() if args.deploy else None,
        args.links,
    )
    verdicts = []
    if args.json:
        for seed in seeds:
            verdicts.append(
                soak_seed(
                    setup, seed, kinds, routers=routers, hosts=hosts, beyond=args.beyond, by=args.by
                )
            )
    else:
        from rich.progress import BarColumn, Progress, TextColumn

        columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[t]}"))
        with Progress(*columns, console=stdout, transient=True) as progress:
            for seed in seeds:
                task = progress.add_task(f"seed {seed}", total=None, t="")

                def moved(what: str, t: float, task=task, seed=seed) -> None:
                    progress.update(task, description=f"seed {seed} {what}", t=f"t = {t:.1f} s")

                verdict = soak_seed(
                    setup,
                    seed,
                    kinds,
                    routers=routers,
                    hosts=hosts,
                    beyond=args.beyond,
                    by=args.by,
                    on_progress=moved,
                )
                progress.remove_task(task)
                verdicts.append(verdict)
                _print_row(verdict)
    failed = [v for v in verdicts if not v.ok]
    total = {
        "seeds": len(verdicts),
        "violated": len(failed),
        "faults": sum(len(v.schedule.steps) for v in verdicts),
        "wall_s": round(sum(v.wall for v in verdicts), 1),
        "by_invariant": _by_invariant(verdicts),
    }
    if args.json:
        print(json.dumps({"seeds": [v.row() for v in verdicts], "total": total}, indent=1))
    else:
        stdout.print(
            f"{total['seeds']} seeds, {total['faults']} faults, {total['wall_s']:.0f} s: "
            + (
                "no invariant broken"
                if not failed
                else f"{len(failed)} broke "
                + ", ".join(f"{k} {n}" for k, n in total["by_invariant"].items())
            ),
            markup=False,
            soft_wrap=True,
        )
        for v in failed:
            stdout.print(
                f"reproduce seed {v.seed}: hobs swarm up {v.reproduction} --mode {args.mode}",
                markup=False,
                soft_wrap=True,
            )
    return 1 if failed else 0


def _print_row(v) -> None:
    verdict = "ok" if v.ok else "VIOLATED"
    steps = v.schedule.steps
    by_op = sum(s.by == "operator" for s in steps)
    line = (
        f"seed {v.seed:>4}  {len(steps):>2} faults ({by_op} by operator)"
        + (" + network" if v.schedule.network else "")
        + f"  {v.wall:6.1f} s  {verdict}"
    )
    stdout.print(line, markup=False, soft_wrap=True)
    for x in v.violations:
        stdout.print(f"    {x.invariant}: {x.evidence}", markup=False, soft_wrap=True)
    for note in v.notes:
        stdout.print(f"    note: {note}", markup=False, soft_wrap=True)


def _by_invariant(verdicts) -> dict[str, int]:
    from hobs.soak.invariants import NAMES

    counts = {name: 0 for name in NAMES}
    for v in verdicts:
        for x in {x.invariant for x in v.violations}:
            counts[x] += 1
    return {k: n for k, n in counts.items() if n}
