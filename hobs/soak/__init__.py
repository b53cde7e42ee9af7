"""``hobs soak``: random combined faults, run on a real swarm, judged by invariants, seed
by seed.

As Jepsen and FoundationDB test distributed systems by histories rather than cases: each
seed draws a fault schedule (``schedule``), the schedule is run on a swarm of real
processes, its scripted steps in the config and its operator's as commands sent while the
run goes on (``runner``), and the run is judged from its directory, its recording and what
it left (``invariants``). A seed that breaks an invariant is written as a config whose
``[[faults]]`` reproduce it with plain ``hobs swarm up`` (``DIR/seed-<S>.toml``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from hobs.soak import invariants, script
from hobs.soak.invariants import Violation
from hobs.soak.runner import Outcome, Setup, run
from hobs.soak.schedule import Schedule, draw


@dataclass
class Verdict:
    """One seed: its schedule, its run (and, in lockstep, the runs that check it is
    reproducible), and what broke."""

    seed: int
    schedule: Schedule
    outcome: Outcome
    violations: list[Violation] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    replays: list[Outcome] = field(default_factory=list)
    reproduction: Path | None = None

    @property
    def ok(self) -> bool:
        return not self.violations

    @property
    def wall(self) -> float:
        return self.outcome.wall + sum(r.wall for r in self.replays)

    def row(self) -> dict[str, object]:
        """The seed as one JSON object (``--json``)."""
        return {
            "seed": self.seed,
            "mode": self.schedule.mode,
            "faults": [s.describe() + f" @ {s.at:g} ({s.by})" for s in self.schedule.steps],
            "network": self.schedule.network,
            "beyond": self.schedule.beyond,
            "wall_s": round(self.wall, 2),
            "verdict": "ok" if self.ok else "violated",
            "violations": [
                {"invariant": v.invariant, "evidence": v.evidence} for v in self.violations
            ],
            "notes": self.notes,
            "run": str(self.outcome.run),
            "reproduction": None if self.reproduction is None else str(self.reproduction),
        }


def soak_seed(
    setup: Setup,
    seed: int,
    kinds: tuple[str, ...],
    *,
    routers: int = 0,
    hosts: tuple[tuple[str, tuple[int, ...]], ...] = (),
    beyond: bool = False,
    by: str = "both",
    on_progress: Callable[[str, float], None] | None = None,
) -> Verdict:
    """Draw ``seed``'s schedule, run it, judge it; in lockstep run it again as a script
    and compare (``reproducible``); write the reproduction of a seed that broke."""
    schedule = draw(
        setup.design,
        seed,
        setup.mode,
        kinds,
        routers=routers,
        hosts=hosts,
        beyond=beyond,
        speed=setup.speed,
        by=by,
    )
    name = f"seed-{seed}"

    def progress(what: str) -> Callable[[float], None] | None:
        if on_progress is None:
            return None
        return lambda t: on_progress(what, t)

    outcome = run(setup, schedule, name, on_progress=progress("run"))
    verdict = Verdict(seed, schedule, outcome)
    verdict.violations, verdict.notes = invariants.judge(
        outcome, setup.design, survivable=not beyond
    )
    as_done = outcome.as_done
    if setup.mode == "lockstep" and not any(v.invariant == "ends" for v in verdict.violations):
        first = outcome
        if any(s.by != "script" for s in schedule.steps):
            first = run(
                setup, as_done, f"{name}-replay", everything=True, on_progress=progress("replay")
            )
            verdict.replays.append(first)
        again = run(setup, as_done, f"{name}-again", everything=True, on_progress=progress("again"))
        verdict.replays.append(again)
        if (v := invariants.reproducible(first, again)) is not None:
            verdict.violations.append(v)
    if verdict.violations:
        verdict.reproduction = setup.out / f"{name}.toml"
        data = script.config_data(setup.base, as_done, everything=True)
        header = (
            f"hobs soak: seed {seed} of {setup.config}, {setup.mode}"
            + (f" at speed {setup.speed:g}" if setup.mode == "realtime" else "")
            + "\n"
            + "\n".join(f"{v.invariant}: {v.evidence}" for v in verdict.violations)
            + f"\nreproduce: hobs swarm up {verdict.reproduction} --mode {setup.mode}"
        )
        verdict.reproduction.write_text(script.toml_text(data, header=header))
    return verdict


__all__ = ["Setup", "Verdict", "soak_seed"]
