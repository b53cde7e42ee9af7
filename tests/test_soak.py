"""``hobs soak``: schedules drawn from seeds, and each invariant on a run that keeps it and
on a doctored copy that breaks it."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from hobs import config
from hobs.core.design import build
from hobs.recorder.store import sealed
from hobs.soak import invariants, runner, script
from hobs.soak.schedule import Episode, Schedule, Step, draw, recovery
from tests.conftest import EXAMPLES

RESILIENT4 = EXAMPLES / "resilient4.toml"
pytestmark = pytest.mark.xdist_group("soak")  # one worker: the runs its fixture makes are shared


@pytest.fixture(scope="module")
def design():
    return build(config.load(RESILIENT4))


# -- schedules -----------------------------------------------------------------------------
def test_a_seeds_schedule_is_the_same_on_every_machine(design) -> None:
    """Drawn from ``random.Random(seed).random()`` alone: these values are the schedule."""
    lockstep = draw(design, 7, "lockstep")
    assert lockstep.duration == 74.0 and lockstep.network == {}
    assert [(s.at, s.describe(), s.by) for s in lockstep.steps] == [
        (8.09, "restart agent/1", "operator"),
        (9.81, "stop agent/1", "script"),
        (11.92, "partition 2,4 | 1,3", "script"),
        (12.22, "cont agent/1", "script"),
        (14.11, "heal the partition", "script"),
    ]
    realtime = draw(design, 7, "realtime", speed=2.0)
    assert realtime.duration == 42.0  # 2 operator steps: 2 s of wall time each, at speed 2
    assert [(s.at, s.describe(), s.by) for s in realtime.steps] == [
        (2.45, "kill plant/0", "operator"),
        (3.18, "restart plant/0", "operator"),
        (9.81, "stop agent/1", "script"),
        (11.92, "partition 2,4 | 1,3", "script"),
        (13.1, "cont agent/1", "script"),  # 1.6 s of wall time at speed 2: past the lease
        (14.11, "heal the partition", "script"),
    ]
    assert [(s.at, s.describe()) for s in draw(design, 7, "lockstep", by="script").steps] == [
        (s.at, s.describe()) for s in lockstep.steps
    ]  # the same faults, whoever does them


def test_no_schedule_takes_away_more_than_the_config_can_lose(design) -> None:
    """resilient4 survives any one agent lost, not every pair: at no moment of any drawn
    schedule are two agents away at once that ``hobs check`` says it cannot lose."""
    from hobs.core.resilience import check_loss

    for seed in range(40):
        s = draw(design, seed, "lockstep")
        for e in s.episodes:
            away = set().union(
                *(o.away for o in s.episodes if o.away and o.start <= e.start <= o.away_until)
            )
            assert not away or check_loss(design, away, certify=False).survivable, (seed, away)


def test_paper_can_lose_no_agent_so_only_beyond_draws_agent_faults() -> None:
    paper = build(config.load(EXAMPLES / "paper.toml"))
    assert draw(paper, 3, "lockstep", ("agent",)).steps == []
    beyond = draw(paper, 3, "lockstep", ("agent",), beyond=True)
    assert beyond.beyond and any(s.target.startswith("agent/") for s in beyond.steps)


def test_with_namespace_hosts_a_schedule_cuts_their_links_and_restores_them(design) -> None:
    """Given the hosts that may be cut off (``--deploy``), some schedules cut one, in either
    mode, as a script, and count its agents away until it is back; a reproduction writes it
    as ``cut_host`` with ``until``, which a config takes. Without hosts no seed draws a cut."""
    hosts = (("robot1", (1,)), ("robot2", (2,)), ("robot34", (3, 4)))
    cuts = []
    for seed in range(30):
        s = draw(design, seed, "realtime", hosts=hosts)
        cuts += [(seed, e) for e in s.episodes if e.kind == "cut"]
        for mode in ("realtime", "lockstep"):
            assert not any(e.kind == "cut" for e in draw(design, seed, mode).episodes)
    assert any(
        e.kind == "cut"
        for seed in range(30)
        for e in draw(design, seed, "lockstep", hosts=hosts).episodes
    )
    assert cuts
    seed, cut = cuts[0]
    (down, up) = cut.steps
    assert (down.action, up.action, down.target, down.by) == ("cut", "restore", up.target, "script")
    assert dict(hosts)[down.target.split("/")[1]] == tuple(sorted(cut.away))
    assert cut.away_until > up.at > down.at
    base = tomllib.loads(RESILIENT4.read_text())
    schedule = draw(design, seed, "realtime", hosts=hosts)
    data = script.config_data(base, schedule, everything=True)
    entry = {"at": down.at, "cut_host": down.target.split("/")[1], "until": up.at}
    assert entry in data["faults"]
    config.Config.model_validate(data)


def test_a_schedule_written_as_a_config_reads_back_as_its_faults(design) -> None:
    base = tomllib.loads(RESILIENT4.read_text())
    schedule = Schedule(
        1,
        "lockstep",
        40.0,
        (
            Episode(
                "partition",
                (
                    Step(5.0, "partition", "network", "script", groups=((1, 2), (3, 4))),
                    Step(7.5, "heal", "network", "script"),
                ),
                5.0,
                7.5,
            ),
            Episode("plant", (Step(9.0, "kill", "plant/0", "operator"),), 9.0, 9.0),
        ),
        {"seed": 4, "links": [{"from": 0, "to": 2, "drop": 0.1}]},
    )
    text = script.toml_text(script.config_data(base, schedule), header="a test")
    data = tomllib.loads(text)
    assert text.startswith("# a test\n")
    assert data["run"]["duration"] == 40.0
    assert data["faults"] == [{"at": 5.0, "partition": [[1, 2], [3, 4]], "until": 7.5}]
    assert data["network"]["links"] == [{"from": 0, "to": 2, "drop": 0.1}]
    everything = tomllib.loads(script.toml_text(script.config_data(base, schedule, True)))
    assert everything["faults"][-1] == {"at": 9.0, "kill_plant": True}
    config.Config.model_validate(data)  # a config hobs swarm up takes
    assert script.operator_argv(schedule.steps[-1], "s") == [
        "swarm", "kill", "plant", "--swarm", "s", "--json"
    ]  # fmt: skip


# -- a run, and copies of it that break each invariant ----------------------------------------
KILLED = Schedule(
    0,
    "lockstep",
    34.0,
    (
        Episode(
            "agent",
            (Step(6.0, "kill", "agent/2", "script"), Step(12.0, "restart", "agent/2", "script")),
            6.0,
            12.0,
            frozenset({2}),
            24.0,
        ),
    ),
)
"""Agent 2 killed at 6 s and started again at 12 s: judged converged from 12 s and the
design's recovery (31.3 s for resilient4) to the end at 34 s."""


@pytest.fixture(scope="module")
def killed(tmp_path_factory, design):
    """One lockstep run of ``KILLED`` and a second one, as the soak runs them."""
    out = tmp_path_factory.mktemp("soak")
    setup = runner.Setup(
        RESILIENT4, tomllib.loads(RESILIENT4.read_text()), design, "lockstep", 1.0, out
    )
    first = runner.run(setup, KILLED, "first")
    again = runner.run(setup, KILLED, "again")
    return first, again


def doctored(
    outcome: runner.Outcome, tmp_path, sql: str = "", params: tuple = ()
) -> runner.Outcome:
    """A copy of ``outcome``'s run with ``sql`` applied to its recording."""
    home = tmp_path / "home"
    shutil.copytree(outcome.home, home)
    copy = dataclasses.replace(outcome, home=home, run=home / "run")
    if sql:
        with contextlib.closing(sqlite3.connect(copy.run / "recording.db")) as db:
            db.execute(sql, params)
            db.commit()
    return copy


def with_warning(outcome: runner.Outcome, kind: str, message: str = "", t: float = 20.0) -> None:
    path = outcome.run / "summary.json"
    summary = json.loads(path.read_text())
    summary["warnings"].append({"kind": kind, "t": t, "message": message or kind})
    path.write_text(json.dumps(summary))


def set_estimate(outcome: runner.Outcome, j: int, agent: int, scale: float) -> None:
    """Agent ``agent``'s estimate at event ``j`` times ``scale``, with a checksum that holds."""
    db_path = outcome.run / "recording.db"
    with contextlib.closing(sqlite3.connect(db_path)) as db:
        t, x, wall = db.execute(
            "SELECT t, x, wall FROM estimates WHERE j = ? AND agent = ?", (j, agent)
        ).fetchone()
        x = (np.frombuffer(x, "<f8") * scale).astype("<f8").tobytes()
        row = sealed("estimates", (j, agent, t, x, wall))
        db.execute("DELETE FROM estimates WHERE j = ? AND agent = ?", (j, agent))
        db.execute("INSERT INTO estimates VALUES (?, ?, ?, ?, ?, ?)", row)
        db.commit()


@pytest.mark.exact
def test_a_run_that_keeps_every_invariant_breaks_none(killed, design) -> None:
    first, again = killed
    assert first.returncode == 0 and first.wall < first.bound
    assert invariants.judge(first, design, survivable=True) == ([], [])
    assert invariants.reproducible(first, again) is None
    assert KILLED.undone + recovery(design) < KILLED.duration  # converges was judged


@pytest.mark.exact
def test_ends_breaks_on_a_run_killed_at_its_bound_or_failing(killed, design) -> None:
    first, _ = killed
    cut = dataclasses.replace(first, returncode=None)
    assert invariants.ends(invariants.Judge(cut, design, True)) == invariants.Violation(
        "ends", f"still running at its bound, {first.bound:.0f} s: killed"
    )
    failed = dataclasses.replace(first, returncode=1, stderr="hobs: error: stalled\n")
    violation = invariants.ends(invariants.Judge(failed, design, True))
    assert violation is not None and violation.evidence.endswith(": hobs: error: stalled")
    assert invariants.ends(invariants.Judge(failed, design, survivable=False)) is None


@pytest.mark.exact
def test_clean_finds_a_process_and_a_file_the_run_left(killed, design, tmp_path) -> None:
    first, _ = killed
    copy = doctored(first, tmp_path)
    runtime, tmp = copy.home / "runtime", copy.home / "tmp"
    (tmp / "stray").write_text("")
    env = dict(os.environ, HOBS_RUNTIME_DIR=str(runtime))
    stray = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], env=env)
    try:
        runner._look_for_leftovers(copy, runtime, tmp, None)
        assert stray.wait(timeout=10) == -9  # ended: it was the run's own
    finally:
        stray.kill()
    assert copy.leftover_processes[0].startswith(f"pid {stray.pid}: ")
    violation = invariants.clean(invariants.Judge(copy, design, True))
    assert violation is not None and "$TMPDIR/stray" in violation.evidence
    assert invariants.clean(invariants.Judge(first, design, True)) is None


@pytest.mark.exact
def test_accounted_breaks_on_a_fault_or_an_estimate_not_recorded(killed, design, tmp_path) -> None:
    first, _ = killed
    lost = doctored(first, tmp_path / "a", "DELETE FROM faults WHERE kind = 'kill'")
    assert invariants.accounted(invariants.Judge(lost, design, True)) == invariants.Violation(
        "accounted", "kill agent/2 (t = 6) is not in faults"
    )
    missing = doctored(first, tmp_path / "b", "DELETE FROM estimates WHERE j = 20 AND agent = 1")
    assert invariants.accounted(invariants.Judge(missing, design, True)) == invariants.Violation(
        "accounted", "agent 1's estimate at t = 20 s is missing, unsaid"
    )
    with_warning(missing, "recording_gap")
    assert invariants.accounted(invariants.Judge(missing, design, True)) is None
    # realtime seed 6: a scripted command the launcher could not carry out, and said so
    with_warning(lost, "fault_not_done", "kill agent/2 at t = 6 s was not carried out: ...", 6.0)
    said = invariants.Judge(lost, design, True)
    assert invariants.accounted(said) is None
    assert said.notes == ["kill agent/2 (t = 6) was not done, and said so"]


@pytest.mark.exact
def test_accounted_breaks_on_a_token_the_launcher_saw_and_the_recording_lacks(
    killed, design, tmp_path
) -> None:
    """Every token the launcher saw come or go (the summary's ``membership_seen``) is in
    the recording's ``membership``: agent 1's arrival taken out of it breaks it; the
    summary of a version that kept no view of the launcher's is not judged so."""
    first, _ = killed
    assert any(m["role"] == "agent" for m in first.summary["membership_seen"])
    arrival = doctored(
        first, tmp_path / "a", "DELETE FROM membership WHERE role = 'agent' AND id = 1"
    )
    violation = invariants.accounted(invariants.Judge(arrival, design, True))
    assert violation == invariants.Violation(
        "accounted", "agent/1 came at t = 0 s as the launcher saw it: not in membership"
    )
    path = arrival.run / "summary.json"
    summary = json.loads(path.read_text())
    del summary["membership_seen"]
    path.write_text(json.dumps(summary))
    assert invariants.accounted(invariants.Judge(arrival, design, True)) is None


@pytest.mark.exact
def test_accounted_breaks_on_an_estimate_of_an_agent_gone(killed, design, tmp_path) -> None:
    first, _ = killed
    copy = doctored(first, tmp_path)
    with contextlib.closing(sqlite3.connect(copy.run / "recording.db")) as db:
        t, x, wall = db.execute(
            "SELECT t, x, wall FROM estimates WHERE j = 9 AND agent = 1"
        ).fetchone()
        db.execute(
            "INSERT INTO estimates VALUES (?, ?, ?, ?, ?, ?)",
            sealed("estimates", (9, 2, t, x, wall)),
        )
        db.commit()
    assert invariants.accounted(invariants.Judge(copy, design, True)) == invariants.Violation(
        "accounted", "agent 2 has an estimate at t = 9 s, gone"
    )
    # realtime seed 2 over hosts: agent 3's host cut off, its estimates came once the link
    # was back: a cut is no death
    detail = "the link of host/robot2 (veth: agent/2)"
    with contextlib.closing(sqlite3.connect(copy.run / "recording.db")) as db:
        for t, kind in ((5.5, "cut"), (11.0, "restore")):
            db.execute(
                "INSERT INTO faults VALUES (?, ?, ?, ?, ?)",
                sealed("faults", (0.0, t, kind, f"{kind} {detail}")),
            )
        db.commit()
    assert invariants.accounted(invariants.Judge(copy, design, True)) is None


@pytest.mark.exact
def test_honest_breaks_on_an_unexplained_error_or_a_stall(killed, design, tmp_path) -> None:
    first, _ = killed
    wrong = doctored(first, tmp_path / "a")
    set_estimate(wrong, 33, 3, 1.01)  # after the fault's reach (12 s + 19.3 s)
    violation = invariants.honest(invariants.Judge(wrong, design, True))
    assert violation is not None and violation.evidence.startswith("t = 33 s: relative error 0.01")
    early = doctored(first, tmp_path / "b")
    set_estimate(early, 14, 3, 1.01)  # within it: agent 2's return explains it
    assert invariants.honest(invariants.Judge(early, design, True)) is None
    rejoined = doctored(first, tmp_path / "d")
    set_estimate(rejoined, 33, 3, 1.01)
    row = sealed("faults", (0.0, 32.5, "rejoin", "start agent/3 again: it was cut off (pid 9)"))
    with contextlib.closing(sqlite3.connect(rejoined.run / "recording.db")) as db:
        db.execute("INSERT INTO faults VALUES (?, ?, ?, ?, ?)", row)
        db.commit()
    # seed 13: the launcher started a thawed agent again on its own (kind rejoin)
    assert invariants.honest(invariants.Judge(rejoined, design, True)) is None
    stalled = doctored(first, tmp_path / "c")
    with_warning(stalled, "stalled")
    assert invariants.honest(invariants.Judge(stalled, design, True)) == invariants.Violation(
        "honest", "warning stalled on a survivable schedule"
    )


@pytest.mark.exact
def test_converges_breaks_on_an_agent_above_1e_6_after_recovery(killed, design, tmp_path) -> None:
    first, _ = killed
    wrong = doctored(first, tmp_path)
    set_estimate(wrong, 32, 4, 1.0 + 1e-5)
    violation = invariants.converges(invariants.Judge(wrong, design, True))
    since = KILLED.undone + recovery(design)  # 12 s + 10.4 s listening, 6.9 s, 2 T
    assert violation is not None and violation.evidence.startswith(f"t = 32 s (from {since:.3g} s")
    assert round(since, 1) == 31.3
    beyond = invariants.Judge(first, design, survivable=False)
    assert invariants.converges(beyond) == invariants.Violation(
        "converges", "a schedule beyond what the config can lose, unsaid"
    )


@pytest.mark.exact
def test_reproducible_breaks_on_one_estimate_one_ulp_off(killed, tmp_path) -> None:
    first, again = killed
    off = doctored(again, tmp_path)
    set_estimate(off, 17, 2, 1.0 + 2.0**-52)
    violation = invariants.reproducible(first, off)
    assert violation is not None and violation.evidence.startswith("event 17 of agent 2: ")


# -- the command ---------------------------------------------------------------------------
@pytest.mark.exact
@pytest.mark.timeout(600)
def test_a_soak_of_two_seeds_breaks_nothing(tmp_path) -> None:
    """Two lockstep seeds of scripted faults on resilient4, each run twice: every invariant
    holds, one row per seed, no reproduction written."""
    done = subprocess.run(
        [sys.executable, "-m", "hobs", "soak", str(RESILIENT4), "--seed", "3", "--seed", "4",
         "--by", "script", "--faults", "agent,plant,recorder,topology", "--out",
         str(tmp_path / "soak"), "--json"],
        capture_output=True, text=True, timeout=560,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(done.stdout)
    assert [(r["seed"], r["verdict"], r["violations"]) for r in report["seeds"]] == [
        (3, "ok", []),
        (4, "ok", []),
    ]
    assert report["total"] | {"wall_s": 0} == {
        "seeds": 2, "violated": 0, "faults": 6, "wall_s": 0, "by_invariant": {}
    }  # fmt: skip
    assert not list((tmp_path / "soak").glob("seed-*.toml"))


def test_the_operators_clock_goes_on_by_the_wall_in_realtime_when_the_recording_stands_still(
    tmp_path,
) -> None:
    """The recorder (or the plant) down: its truth stands still, and an operator's step due
    later would never be sent. In realtime the run's time is the wall clock's: the last
    recorded time and the wall seconds since, times the speed."""
    run = tmp_path / "run"
    run.mkdir()
    with contextlib.closing(sqlite3.connect(run / "recording.db")) as db:
        db.execute("CREATE TABLE truth (k INTEGER PRIMARY KEY, t REAL, x BLOB, crc INTEGER)")
        db.execute("INSERT INTO truth VALUES (500, 5.0, x'', 0)")
        db.commit()
    clock = runner.RunClock(run, "s", {}, tmp_path, speed=2.0)
    assert clock.now() == 5.0
    clock.since -= 1.0  # a second of wall time with nothing new recorded
    assert clock.now() == pytest.approx(7.0, abs=0.05)
    lockstep = runner.RunClock(run, "s", {}, tmp_path, speed=None)
    assert lockstep.now() == 5.0 and lockstep.still() < runner.STUCK


def test_an_operators_plant_restart_is_sent_early_only_once_the_operator_killed_it() -> None:
    """Lockstep time stands still while the plant is down, so the runner sends the step
    that brings it back at once; but time stands still before the stream starts too, and
    seed 2 of resilient4 sent the restart then, before the kill, which later left the plant
    dead and the run stalled. Early only for a member the operator's steps left down."""
    kill, back = (
        Step(9.0, "kill", "plant/0", "operator"),
        Step(11.0, "restart", "plant/0", "operator"),
    )
    schedule = Schedule(2, "lockstep", 40.0, (Episode("plant", (kill, back), 9.0, 11.0),))

    def sent(*indices: int) -> list[runner.Sent]:
        return [runner.Sent(k, 0.0, None, 0, None, "") for k in indices]

    assert runner._taken_down(schedule, sent()) == set()
    assert runner._taken_down(schedule, sent(0)) == {"plant/0"}
    assert runner._taken_down(schedule, sent(0, 1)) == set()


@pytest.mark.exact
def test_an_operators_step_the_run_outlived_is_not_done_nor_replayed(killed, design) -> None:
    """Seed 0 of paper: the operator's last restart was due when the recording said the
    run was at its end, and the command found no swarm; the step was neither done nor a
    broken invariant (the run had ended), and another step never sent came back as a
    script at its drawn time in the replay, which then differed from the run."""
    first, _ = killed
    late = Step(30.0, "restart", "agent/3", "operator")
    never = Step(31.0, "kill", "agent/4", "operator")
    schedule = dataclasses.replace(
        KILLED, episodes=(*KILLED.episodes, Episode("agent", (late, never), 30.0, 31.0))
    )
    index = schedule.steps.index(late)
    failed = runner.Sent(index, 0.0, KILLED.duration, 2, None, "hobs: error: no swarm named")
    outcome = dataclasses.replace(first, schedule=schedule, sent=[failed])
    assert [s.describe() for s in outcome.as_done.steps] == [
        s.describe() for s in KILLED.steps
    ]  # neither the failed step nor the one never sent
    j = invariants.Judge(outcome, design, True)
    assert invariants.accounted(j) is None
    assert j.notes == ["the operator's restart agent/3 was not done: the run had ended"]
    early = dataclasses.replace(failed, t=20.0)
    j = invariants.Judge(dataclasses.replace(outcome, sent=[early]), design, True)
    assert invariants.accounted(j) == invariants.Violation(
        "accounted", "the operator's restart agent/3: hobs: error: no swarm named"
    )
