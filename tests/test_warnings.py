"""The summary's ``warnings``: every condition under which its numbers do not mean what they
seem (lost agents, a broken graph, a short recording, a failing recorder), and ``hobs
report`` showing them without rewriting the launcher's ``summary.json``.

The runs are synthetic: a ``RUN/`` directory written with the recorder's ``Store`` from the
simulator's trajectory of ``examples/resilient4.toml``, with membership rows as a lockstep
swarm leaves them (the end-of-run rows come with a clock that lags the end).
"""

from __future__ import annotations

import json
import os
import sqlite3

import numpy as np
import pytest

from hobs import config
from hobs.cli import main
from hobs.core.design import build
from hobs.deploy import designs
from hobs.recorder.store import Store, vector
from hobs.report import summary as summaries
from hobs.report.runs import report_run
from hobs.sim.simulator import simulate
from tests.conftest import EXAMPLES
from tests.swarm import swarm_up

CONFIG = EXAMPLES / "resilient4.toml"
WALL0 = 1.7e9
NOT_CONNECTED = (
    "from t = 12 s agents 2 and 3 were gone and did not come back: the others' graph is not "
    "strongly connected (information from agent 1 never reaches agent 4; information from "
    "agent 4 never reaches agent 1); the error after t = 12 s need not converge to 0"
)


@pytest.fixture(scope="module")
def sim():
    design = build(config.load(CONFIG))
    return design, simulate(design)


def make_run(
    path,
    sim,
    gone: dict[int, float] | None = None,
    back: dict[int, float] | None = None,
    cut: float | None = None,
    processes: dict | None = None,
    summary: dict | None = None,
    members: list[tuple[str, int, float]] = (),
    mode: str = "lockstep",
):
    """A RUN directory: agents in ``gone`` leave at their time (and come back at ``back``'s,
    if any), other members leave per ``members`` (role, id, t); with ``cut`` the recording
    stops there (a killed recorder); ``mode``: the mode the recording says."""
    design, traj = sim
    gone, back = gone or {}, back or {}
    path.mkdir()
    designs.write(design, CONFIG.read_text(), path)
    store = Store(path / "recording.db")
    for key, value in {"config": CONFIG.read_text(), "swarm": "w", "mode": mode}.items():
        store.add("meta", (key, value))
    h, T, E = design.h, design.T, design.event_samples
    stop = design.duration if cut is None else cut
    rows = {round(t / h): x for t, x in zip(traj.t, traj.x, strict=True)}
    rows |= {round(t / T) * E: x for t, x in zip(traj.event_t, traj.event_x, strict=True)}
    for k, x in sorted(rows.items()):
        if k * h <= stop + 1e-9:
            store.add("truth", (k, k * h, vector(x)))

    def away(agent: int, t: float) -> bool:
        return agent in gone and t > gone[agent] and not (agent in back and t > back[agent] + T)

    for t, xhat in zip(traj.event_t, traj.event_xhat, strict=True):
        if t > stop + 1e-9:
            break
        for a in design.agents:
            if not away(a.id, t):
                store.add("estimates", (round(t / T), a.id, t, vector(xhat[a.id - 1]), WALL0 + t))
    ids = [("recorder", 0), ("topology", 0)] + [("agent", a.id) for a in design.agents]
    membership = [(WALL0 + 0.01 * n, 0.0, role, i, 1) for n, (role, i) in enumerate(ids)]
    membership.append((WALL0 + 0.1, 0.0, "plant", 0, 1))
    membership += [(WALL0 + t, t, "agent", a, 0) for a, t in gone.items()]
    membership += [(WALL0 + t, t, "agent", a, 1) for a, t in back.items()]
    membership += [(WALL0 + t, t, role, i, 0) for role, i, t in members]
    if cut is None:  # the end: the recorder's clock lags the plant's
        end = design.duration
        membership += [
            (WALL0 + end + 0.01 * a.id, end - 0.7, "agent", a.id, 0)
            for a in design.agents
            if a.id not in gone or a.id in back
        ]
        membership.append((WALL0 + end + 0.1, end - 0.4, "plant", 0, 0))
    for row in membership:
        if row[1] <= stop:
            store.add("membership", row)
    store.close()
    if processes is not None:
        (path / "processes.json").write_text(json.dumps(processes))
    if summary is not None:
        (path / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return path


def member(exit_code: int | None, starts: int = 1) -> dict:
    return {
        "pid": 1234,
        "endpoint": "tcp/127.0.0.1:1",
        "exit": exit_code,
        "starts": starts,
        "log": "x.log",
    }


def lost(agent: int, t: float, how: str = "") -> dict:
    return {
        "kind": "member_lost",
        "t": t,
        "message": f"agent {agent} was lost at t = {t:g} s{how} and did not come back: the "
        "errors after that are the other agents' only",
    }


def warnings_of(run, **kwargs) -> list[dict]:
    summary, _ = report_run(run, **kwargs)
    return summary["warnings"]


def test_a_complete_run_has_no_warnings(tmp_path, sim) -> None:
    """Every member leaving after its work is done (with the end clock lagging) is no loss."""
    processes = {f"agent/{i}": member(0) for i in range(1, 5)} | {
        "plant/0": member(0),
        "recorder/0": member(None),
        "topology/0": member(None),
    }
    run = make_run(tmp_path / "run", sim, processes=processes)
    summary, _ = report_run(run)
    assert summary["warnings"] == []
    assert summaries.warning_lines(summary) == []


def test_losing_connectivity_is_a_warning(tmp_path, sim) -> None:
    run = make_run(tmp_path / "run", sim, gone={2: 12.0, 3: 12.0})
    assert warnings_of(run) == [
        lost(2, 12.0),
        lost(3, 12.0),
        {"kind": "not_strongly_connected", "t": 12.0, "message": NOT_CONNECTED},
    ]


def test_losing_joint_observability_is_a_warning(tmp_path, sim) -> None:
    run = make_run(tmp_path / "run", sim, gone={1: 12.0, 2: 12.5})
    assert warnings_of(run) == [
        lost(1, 12.0),
        lost(2, 12.5),
        {
            "kind": "not_observable",
            "t": 12.5,
            "message": "from t = 12.5 s agents 1 and 2 were gone and did not come back: the "
            "others are not jointly observable (no agent sees [0, 0, 1, 0, 0, 0]; "
            "[0, 0, 0, 1, 0, 0]); the error after t = 12.5 s need not converge to 0",
        },
    ]


def test_a_loss_that_ended_is_warned_with_its_interval(tmp_path, sim) -> None:
    """Agents 2 and 3 away from 6 s, back at 10 s and listening for 10.4 s before they send
    again (``rejoin_listen``), agent 4 away from 20 s: a warning until agent 4 leaves (the
    three together, 0.4 s, are less than an event); one agent away alone, survivably, is
    none."""
    run = make_run(
        tmp_path / "run", sim, gone={2: 6.0, 3: 6.2, 4: 20.0}, back={2: 10.0, 3: 10.0, 4: 24.0}
    )
    assert warnings_of(run) == [
        {
            "kind": "not_strongly_connected",
            "t": 6.2,
            "message": "from t = 6.2 s to t = 20 s agents 2 and 3 were gone (or back and still "
            "listening): the others' graph is not strongly connected (information from agent 1 never reaches agent 4; "
            "information from agent 4 never reaches agent 1); the error need not converge to 0 "
            "in that time",
        }
    ]


def test_a_loss_shorter_than_an_event_is_said_for_the_time_its_agents_then_listen(
    tmp_path, sim
) -> None:
    """``hobs soak`` seed 5 of paper: two kills of a second each, each agent back before an
    event had passed, and no warning, though the two listened for 10.4 s after (sending
    nothing) and the others could not estimate the state meanwhile. Agents 2 and 3 gone
    for half a second here: said, to the end of their listening."""
    run = make_run(tmp_path / "run", sim, gone={2: 6.0, 3: 6.2}, back={2: 6.5, 3: 6.6})
    (found,) = warnings_of(run)
    assert found["kind"] == "not_strongly_connected" and found["t"] == 6.2
    assert found["message"].startswith(
        "from t = 6.2 s to t = 16.8616 s agents 2 and 3 were gone (or back and still listening)"
    ), found


def test_a_survivable_loss_is_only_a_lost_member(tmp_path, sim) -> None:
    processes = {"agent/2": member(-9)}
    run = make_run(tmp_path / "run", sim, gone={2: 8.0}, processes=processes)
    assert warnings_of(run) == [lost(2, 8.0, " (killed by SIGKILL)")]


def test_a_short_recording_says_where_it_stops(tmp_path, sim) -> None:
    run = make_run(tmp_path / "run", sim, cut=6.0)
    summary, _ = report_run(run)
    assert summary["final_relative_error"] == summary["relative_error"][5]  # the numbers stay
    assert summary["warnings"] == [
        {
            "kind": "recording_short",
            "t": 6.0,
            "message": "the recording stops at t = 6 s of 30 s: events after that are not in "
            "this summary",
        }
    ]
    assert summaries.warning_lines(summary) == [
        "warning: the recording stops at t = 6 s of 30 s: events after that are not in this summary"
    ]


def test_a_killed_recorder_is_lost_and_the_recording_short(tmp_path, sim) -> None:
    processes = {"recorder/0": member(-9), "agent/1": member(0), "plant/0": member(0)}
    run = make_run(tmp_path / "run", sim, cut=6.0, processes=processes)
    assert [(w["kind"], w["t"]) for w in warnings_of(run)] == [
        ("member_lost", 6.0),
        ("recording_short", 6.0),
    ]
    assert warnings_of(run)[0]["message"] == (
        "the recorder was lost after t = 6 s (killed by SIGKILL) and did not come back: "
        "nothing after that is recorded"
    )


def test_a_recording_without_estimates(tmp_path, sim) -> None:
    run = make_run(tmp_path / "run", sim, cut=0.5)
    assert warnings_of(run) == [
        {
            "kind": "recording_short",
            "t": None,
            "message": "the recording has no estimates: there are no errors to summarize",
        }
    ]


def test_estimates_that_stop_before_the_truth(tmp_path, sim) -> None:
    """Every agent gone from 20 s: the truth goes on, the estimates do not."""
    gone = {a: 20.0 for a in range(1, 5)}
    run = make_run(tmp_path / "run", sim, gone=gone)
    found = warnings_of(run)
    assert [w["kind"] for w in found] == ["member_lost"] * 4 + ["not_observable", "recording_short"]
    assert found[4]["message"] == (
        "from t = 20 s every agent was gone and did not come back: there are no estimates "
        "after t = 20 s"
    )
    assert found[5]["message"] == (
        "the recording has no estimates after t = 20 s of 30 s: events after that are not in "
        "this summary"
    )


def test_dead_members_from_processes_json(tmp_path, sim) -> None:
    """The launcher's manifest: a controller killed and not restarted is lost; an agent
    restarted and still running at the stop, or one that failed after its last event, is not."""
    processes = {
        "topology/0": member(-9),
        "agent/2": member(None, starts=2),
        "agent/4": member(1),
        "plant/0": member(0),
    }
    run = make_run(tmp_path / "run", sim, processes=processes, members=[("topology", 0, 9.0)])
    assert warnings_of(run) == [
        {
            "kind": "member_lost",
            "t": 9.0,
            "message": "the topology controller was lost at t = 9 s (killed by SIGKILL) and did "
            "not come back: the graph did not change after that, and agents that left stayed "
            "in it",
        }
    ]


def test_an_agent_still_stopped_at_the_end_is_not_said_to_have_exited_75(tmp_path, sim) -> None:
    """--stop 3@2 and no cont: continued and terminated with the swarm, it noticed it had
    been cut off and exited 75, which the warning gave as how it was lost."""
    stopped = {**member(75), "stopped_at_end": True}
    run = make_run(tmp_path / "run", sim, gone={3: 4.0}, processes={"agent/3": stopped})
    assert [w for w in warnings_of(run) if w["kind"] == "member_lost"] == [
        lost(3, 4.0, " (stopped by a fault, and still stopped when the run ended)")
    ]


def test_an_agent_lost_unseen_by_the_recording(tmp_path, sim) -> None:
    """The manifest says agents 2 and 3 died; the recording has no departure (a restarted
    recorder cannot see it), only their estimates stopping: they count as gone from then."""
    processes = {"agent/2": member(-9), "agent/3": member(-9)}
    run = make_run(tmp_path / "run", sim, gone={2: 12.0, 3: 12.0}, processes=processes)
    with sqlite3.connect(run / "recording.db") as conn:
        conn.execute("DELETE FROM membership WHERE alive = 0 AND t < 20")
    found = warnings_of(run)
    assert [(w["kind"], w["t"]) for w in found] == [
        ("member_lost", 12.0),
        ("member_lost", 12.0),
        ("not_strongly_connected", 12.0),
    ]
    assert found[0]["message"].startswith("agent 2 was lost after t = 12 s (killed by SIGKILL)")
    assert found[2]["message"] == NOT_CONNECTED


def test_a_failing_recorder_is_a_warning(tmp_path, sim) -> None:
    run = make_run(tmp_path / "run", sim)
    status = {
        "degraded": True,
        "write_errors": 3,
        "last_write_error": "database or disk is full",
        "unwritten": 120,
    }
    assert warnings_of(run, extra={"recorder": status}) == [
        {
            "kind": "recorder_failed",
            "t": None,
            "message": "the recorder could not write everything: 3 writes failed (the last: "
            "database or disk is full), 120 rows were not written when it last answered (it "
            "left no final account); the recording may be incomplete",
        }
    ]
    final = {**status, "closed": True, "degraded_s": 6.25}
    assert warnings_of(run, extra={"recorder": final}) == [
        {
            "kind": "recorder_failed",
            "t": None,
            "message": "the recorder could not write everything: 3 writes failed (the last: "
            "database or disk is full), 120 rows were not written; the recording is incomplete",
        }
    ]
    freed = {"write_errors": 3, "last_write_error": "database or disk is full", "unwritten": 0}
    assert warnings_of(run, extra={"recorder": {**freed, "closed": True, "degraded_s": 2.5}}) == [
        {
            "kind": "recorder_degraded",
            "t": None,
            "message": "writes to the recording failed for 2.5 s (3 failed attempts, the last: "
            "database or disk is full): the recorder held the rows in memory and wrote every "
            "one of them once the disk took them again: nothing was lost",
        }
    ]
    assert warnings_of(run, extra={"recorder": {"lost": 5}})[0]["message"] == (
        "the recorder could not write everything: 5 rows were lost; the recording is incomplete"
    )
    assert warnings_of(run, extra={"recorder": {"degraded": False, "write_errors": 0}}) == []


def test_the_launchers_warnings_come_first_without_duplicates(tmp_path, sim) -> None:
    run = make_run(tmp_path / "run", sim, gone={2: 8.0})
    stalled = {"kind": "stalled", "t": 14.0, "message": "the run stalled at t = 14 s"}
    given = [stalled, lost(2, 8.0), stalled]
    assert warnings_of(run, extra={"warnings": given}) == [stalled, lost(2, 8.0)]


def test_nonfinite_numbers_in_a_summary(sim) -> None:
    _, traj = sim
    xhat = traj.event_xhat.copy()
    xhat[4:, 0] = np.inf
    summary = summaries.build_summary(traj.event_t, traj.event_x, xhat, [1, 2, 3, 4], None)
    assert summary["warnings"] == [
        {
            "kind": "nonfinite",
            "t": 5.0,
            "message": "the state or the estimates are not finite from t = 5 s: the errors from "
            "then on mean nothing",
        }
    ]
    clean = summaries.build_summary(traj.event_t, traj.event_x, traj.event_xhat, [1, 2, 3, 4], None)
    assert clean["warnings"] == []


def test_simulate_json_has_no_warnings(capsys) -> None:
    assert main(["simulate", str(CONFIG), "--duration", "4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["warnings"] == []


RECORDER = {"write_errors": 2, "last_write_error": "disk I/O error"}
RECORDER_FAILED = {
    "kind": "recorder_failed",
    "t": None,
    "message": "the recorder could not write everything: 2 writes failed (the last: disk I/O "
    "error); the recording is incomplete",
}
"""What an older hobs made of ``RECORDER``, though it counts no row unwritten."""
RECORDER_DEGRADED = {
    "kind": "recorder_degraded",
    "t": None,
    "message": "writes to the recording failed (2 failed attempts, the last: disk I/O error): "
    "the recorder held the rows in memory and wrote those it held once the disk took them "
    "again",
}
"""What is made of it now (a live status: it does not say that nothing was lost after)."""
LAUNCHERS = {
    "name": "resilient4",
    "faults_injected": ["t = 12 s: kill agent/2 (pid 1)", "t = 12 s: kill agent/3 (pid 2)"],
    "wall": {"startup_s": 1.5, "run_wall_s": 3.2},
    "recorder": RECORDER,
    "launcher_note": "kept",
    "final_error": 123.0,
    "warnings": [
        {"kind": "interrupted", "t": 25.0, "message": "the run was interrupted at t = 25 s"},
        {"kind": "recorder_failed", "t": 25.0, "message": "the recorder stopped: cannot write"},
        {"kind": "member_lost", "t": 3.0, "message": "stale: recomputed from the recording"},
        RECORDER_FAILED,
    ],
}
"""A summary.json as the launcher leaves it: the launcher's own warnings, then those found."""
FOUND = [
    lost(2, 12.0),
    lost(3, 12.0),
    {"kind": "not_strongly_connected", "t": 12.0, "message": NOT_CONNECTED},
    RECORDER_DEGRADED,
]


def test_samples_an_agent_never_received_are_a_warning(tmp_path, sim, capsys) -> None:
    """A lockstep run with --drop 0.2 ended at 0.0022 against the simulator's 0.00027 and
    said nothing: 500-750 samples per agent had been lost and predicted over."""
    run = make_run(tmp_path / "run", sim)
    (run / "logs").mkdir()
    for ident, missing in ((1, 0), (2, 750), (3, 500)):
        status = {"role": "agent", "id": ident, "counts": {"samples_missing": missing}}
        (run / "logs" / f"agent-{ident}.status.json").write_text(json.dumps(status))
    (run / "logs" / "agent-4.status.json").write_text("{not json")
    assert main(["report", str(run), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["warnings"] == [
        {
            "kind": "samples_missing",
            "t": None,
            "message": "measurements that never arrived were predicted over (agent 2: 750, "
            "agent 3: 500 samples): those local observers ran without them, so the numbers "
            "are not the simulator's",
        }
    ]


def agent_statuses(run, **by_agent: list[tuple[int, int, int, int, int]]) -> None:
    """Final statuses in ``run/logs``: for ``a2=[(awaited, missing, late, samples,
    predicted), ...]`` one per process of agent 2, the earlier ones kept as a restarted
    member's are (``agent-2.status.1.json``)."""
    (run / "logs").mkdir(exist_ok=True)
    for name, processes in by_agent.items():
        ident = int(name[1:])
        for n, (awaited, missing, late, samples, predicted) in enumerate(processes, 1):
            counts = {"z_awaited": awaited, "samples": samples - predicted}
            counts |= {"samples_missing": predicted} if predicted else {}
            status = {"role": "agent", "id": ident, "counts": counts, "missing_from": {}}
            status |= {"missing": missing, "late": late}
            last = n == len(processes)
            where = f"agent-{ident}.status{'' if last else f'.{n}'}.json"
            (run / "logs" / where).write_text(json.dumps(status))


def test_every_agents_misses_are_in_the_summary_and_more_than_one_percent_is_a_warning(
    tmp_path, sim, capsys
) -> None:
    """Realtime at speed 4 under load converged while agents missed up to 1040 z and 4329
    samples, and only their status files said so. The summary states every agent's misses,
    summed over its processes (agent 2 was cut off and started again), and warns of those
    beyond 1%: agent 2 by its z, agent 3 by its samples; agent 1 missed a little, agent 4
    left no status (killed)."""
    run = make_run(tmp_path / "run", sim, mode="realtime")
    agent_statuses(
        run,
        a1=[(2700, 20, 3, 30000, 100)],
        a2=[(1000, 40, 10, 12000, 0), (1700, 1000, 400, 18000, 50)],
        a3=[(2700, 0, 0, 30000, 4329)],
    )
    summary, _ = report_run(run)
    assert summary["misses"] == {
        "1": {"z_awaited": 2700, "z_missing": 20, "z_late": 3, "samples": 30000,
              "samples_predicted": 100, "processes": 1},
        "2": {"z_awaited": 2700, "z_missing": 1040, "z_late": 410, "samples": 30000,
              "samples_predicted": 50, "processes": 2},
        "3": {"z_awaited": 2700, "z_missing": 0, "z_late": 0, "samples": 30000,
              "samples_predicted": 4329, "processes": 1},
        "4": None,
    }  # fmt: skip
    assert summary["warnings"] == [
        {
            "kind": "misses",
            "t": None,
            "message": "agents 2 and 3 went without more than 1% of the neighbours' z or the "
            "samples they awaited (agent 2: 1040 of 2700 z missing (39%, 410 late), 50 of "
            "30000 samples predicted over (0.17%); agent 3: 0 of 2700 z missing (0%, 0 late), "
            "4329 of 30000 samples predicted over (14%)): the machine did not keep up, a "
            "neighbour was frozen or cut off until the lease dropped it, or messages were "
            "dropped; the numbers are not the simulator's (lockstep, or a lower --speed, "
            "gives those)",
        }
    ]
    assert main(["report", str(run)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[1] == (
        "misses: agent 1: 20 of 2700 z missing (3 late), 100 of 30000 samples predicted over; "
        "agent 2: 1040 of 2700 z missing (410 late), 50 of 30000 samples predicted over; "
        "agent 3: 0 of 2700 z missing (0 late), 4329 of 30000 samples predicted over; "
        "agent 4: left no status"
    )
    assert printed[2] == f"warning: {summary['warnings'][0]['message']}"


def test_one_percent_of_misses_is_no_warning_and_lockstep_has_its_own(tmp_path, sim) -> None:
    """At 1% exactly nothing is said; in lockstep (whose iterations wait for every z) the
    samples that never came are ``samples_missing``, as before."""
    run = make_run(tmp_path / "run", sim, mode="realtime")
    agent_statuses(run, a1=[(2700, 27, 27, 30000, 300)], a2=[(0, 0, 0, 30000, 0)])
    os.unlink(run / "logs" / "agent-2.status.json")  # a process that never awaited a z
    (run / "logs" / "agent-2.status.json").write_text(
        json.dumps({"role": "agent", "id": 2, "counts": {"samples": 30000}, "missing_from": {}}
                   | {"missing": 0, "late": 0})
    )  # fmt: skip
    summary, _ = report_run(run)
    assert summary["warnings"] == []
    assert summary["misses"]["2"]["z_awaited"] == 0
    still = make_run(tmp_path / "lockstep", sim)
    agent_statuses(still, a1=[(0, 0, 0, 30000, 300)])
    summary, _ = report_run(still)
    assert [w["kind"] for w in summary["warnings"]] == ["samples_missing"]
    assert summary["misses"]["1"]["samples_predicted"] == 300


def test_report_reads_without_writing(tmp_path, sim, capsys) -> None:
    run = make_run(tmp_path / "run", sim, gone={2: 12.0, 3: 12.0}, summary=LAUNCHERS)
    before = (run / "summary.json").read_bytes()
    os.utime(run / "summary.json", (1e9, 1e9))
    assert main(["report", str(run)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert main(["report", str(run), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert (run / "summary.json").read_bytes() == before
    assert (run / "summary.json").stat().st_mtime == 1e9
    assert not list(run.glob("summary.json.*")) and not list(run.glob("*.tmp"))
    expected = [f"warning: {w['message']}" for w in LAUNCHERS["warnings"][:2] + FOUND]
    assert out[1:7] == expected
    assert out[0].startswith("resilient4 (lockstep): 30 events;")
    assert summaries.warning_lines(printed) == expected
    assert printed["faults_injected"] == LAUNCHERS["faults_injected"]
    assert printed["final_error"] != 123.0


def test_report_write_keeps_the_launchers_facts(tmp_path, sim, capsys) -> None:
    run = make_run(tmp_path / "run", sim, gone={2: 12.0, 3: 12.0}, summary=LAUNCHERS)
    assert main(["report", str(run), "--write"]) == 0
    assert "wrote " + str(run / "summary.json") in capsys.readouterr().out
    written = json.loads((run / "summary.json").read_text())
    for key in ("faults_injected", "wall", "recorder", "launcher_note"):
        assert written[key] == LAUNCHERS[key]
    assert written["final_error"] != 123.0
    assert written["warnings"] == LAUNCHERS["warnings"][:2] + FOUND
    assert not [p.name for p in run.iterdir() if p.name.startswith(("summary.json.", ".summary"))]
    assert main(["report", str(run), "--write"]) == 0  # the same again
    assert json.loads((run / "summary.json").read_text()) == written


def test_report_help_names_write(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["report", "--help"])
    assert "--write" in capsys.readouterr().out


@pytest.mark.exact
@pytest.mark.timeout(60)
def test_swarm_summary_warns_of_lost_connectivity(tmp_path) -> None:
    """A real lockstep run losing agents 2 and 3: summary.json says what that means."""
    with swarm_up(
        CONFIG, tmp_path, "--mode", "lockstep", "--duration", "20", "--kill", "2@6", "--kill", "3@6"
    ) as run:
        code = run.wait(timeout=50)
    assert code == 0, "".join(run.stderr)[-500:]
    summary = json.loads((run.out / "summary.json").read_text())
    kinds = [w["kind"] for w in summary.get("warnings", [])]
    assert kinds.count("member_lost") == 2
    assert "not_strongly_connected" in kinds
    message = next(w for w in summary["warnings"] if w["kind"] == "not_strongly_connected")
    assert "agents 2 and 3 were gone and did not come back" in message["message"]


def test_an_agent_estimate_missing_while_it_stayed_is_a_gap(tmp_path, sim) -> None:
    """One estimate of one agent not in the recording, the others there (CI: agent 2's
    first, sent before its session knew of the recorder): its errors there are not in the
    summary, and the summary says so."""
    run = make_run(tmp_path / "run", sim)
    with sqlite3.connect(run / "recording.db") as conn:
        conn.execute("DELETE FROM estimates WHERE agent = 3 AND j IN (5, 6)")
    assert warnings_of(run) == [
        {
            "kind": "recording_gap",
            "t": 5.0,
            "message": "the recording has no estimate of agent 3 for t = 5 s to 6 s (2 events), "
            "though it did not leave: its errors there are not in this summary",
        }
    ]


def test_true_states_missing_in_between_are_a_gap(tmp_path, sim) -> None:
    """The truth of t = 12.2 s to 12.5 s not in the recording (a restarting recorder, in
    realtime, misses what the plant sends meanwhile): no event's error is touched, but what
    is drawn or exported of x(t) has a hole, and the summary says where. Before, it said
    nothing."""
    run = make_run(tmp_path / "run", sim)
    with sqlite3.connect(run / "recording.db") as conn:
        conn.execute("DELETE FROM truth WHERE k > 12200 AND k < 12500")
    assert warnings_of(run) == [
        {
            "kind": "recording_gap",
            "t": 12.201,
            "message": "the recording has no true state at t = 12.201 s to 12.498 s (100 of "
            "its instants): x(t) drawn or exported has a hole there",
        }
    ]


def test_events_without_their_true_state_are_not_said_to_lack_estimates(tmp_path, sim) -> None:
    """A plant down from 3.2 s to 12.2 s with every estimate recorded: the warning said 'no
    estimates for t = 4 s to 13 s'. The events' errors are unknown for want of the truth."""
    run = make_run(tmp_path / "run", sim)
    E = sim[0].event_samples
    with sqlite3.connect(run / "recording.db") as conn:
        conn.execute("DELETE FROM truth WHERE k >= ? AND k <= ?", (4 * E, 6 * E))
    gaps = [w["message"] for w in warnings_of(run) if w["kind"] == "recording_gap"]
    assert gaps[0] == (
        "the recording has no true state at the event times for t = 4 s to 6 s (3 events): "
        "those events are not in this summary"
    )
