"""Reliability: nothing hangs, nothing is orphaned, whatever is frozen, killed or stopped.

Each test reproduces a case that once hung or left processes behind (issue: reliability),
bounded in time, with every process it started ended by pid even when it fails.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import time

import numpy as np
import pytest

from tests.conftest import EXAMPLES
from tests.swarm import assert_misses_said, others, swarm_up, wait_gone
from tests.test_resilience import relative

pytestmark = pytest.mark.timeout(120)


def wait_stopped(pid: int, within: float = 20.0) -> None:
    """Until process ``pid`` is stopped (state T), as a scripted ``--stop`` leaves it."""
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        with open(f"/proc/{pid}/stat") as f:
            if f.read().rsplit(")", 1)[1].split()[0] == "T":
                return
        time.sleep(0.05)
    raise AssertionError(f"process {pid} was not stopped within {within} s")


def test_lockstep_agent_frozen_past_the_lease_rejoins_instead_of_deadlocking(tmp_path) -> None:
    """Frozen for longer than the lease, agent 2 is counted dead and the others go on; the
    samples it still needed are gone. Once continued it sees that it was cut off and joins
    again like a restarted agent: the run ends, and everyone converges."""
    with swarm_up(
        EXAMPLES / "resilient4.toml",
        tmp_path,
        "--mode",
        "lockstep",
        "--duration",
        "36",
        "--stop",
        "2@8",
        "--cont",
        "2@14",
    ) as run:
        assert run.wait(timeout=90) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert any("start agent/2 again: it was cut off" in f for f in summary["faults_injected"])
    first, *_, again = agent_2_processes(run)  # it was cut off, and started again
    assert first.event < again.event and again.finished
    assert "joined_at_sample" in again.counts  # it joined the running swarm
    t, rel = relative(run.out)
    assert np.all(rel[-1] < 1e-6), rel[-1]
    assert np.all(rel[(t > 9) & (t < 14)][:, [0, 2, 3]] < 1e-6)  # the others went on


@pytest.mark.parametrize("who", ["2", "plant"])
def test_no_member_outlives_a_launcher_killed_while_one_is_stopped(tmp_path, who) -> None:
    """kill -9 of the launcher while a member is stopped: the parent-death signal cannot
    reach a stopped process, the launcher's guardian continues and ends it."""
    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--duration", "60", "--stop", f"{who}@1"
    ) as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        name = "plant/0" if who == "plant" else f"agent/{who}"
        wait_stopped(pids[name])
        run.process.send_signal(signal.SIGKILL)
        run.wait(timeout=10)
        left = wait_gone(pids, within=3.0)
    assert left == [], left


def test_ctrl_c_stops_everything_within_two_seconds_with_a_member_frozen_from_outside(
    tmp_path,
) -> None:
    """A member frozen with kill -STOP (the launcher does not know it): Ctrl-C still stops
    every process within 2 s, and no timer fires on a closed session meanwhile."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "60") as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        os.kill(pids["agent/2"], signal.SIGSTOP)
        time.sleep(1.5)  # past the lease: the others have counted it dead
        run.process.send_signal(signal.SIGINT)
        left = wait_gone(pids, within=2.0)
        code = run.wait(timeout=20)
    assert left == [], left
    assert code == 130
    logs = "".join(p.read_text() for p in (run.out / "logs").iterdir())
    assert "Traceback" not in logs and "AttributeError" not in logs


def test_a_frozen_plant_ends_a_realtime_run_at_its_end(tmp_path) -> None:
    """``--stop plant@2`` and never continued: the agents finish by the wall clock; the
    plant, which cannot end while it is stopped, is stopped at once then (not a grace
    period later) and the summary says a fault had left it stopped."""
    from hobs.deploy.swarm import END_GRACE

    started = time.monotonic()
    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--duration", "6", "--speed", "2", "--stop", "plant@2"
    ) as run:
        code = run.wait(timeout=40)
    took = time.monotonic() - started
    assert code == 0, "".join(run.stderr)
    assert took < 6 / 2 + END_GRACE + 25  # the run, the grace, start-up, the report: it ends
    warnings = json.loads((run.out / "summary.json").read_text())["warnings"]
    said = (
        "plant/0 was still stopped by a fault when the last agent ended (no cont came after "
        "the stop): stopped"
    )
    assert [w["message"] for w in warnings if w["kind"] == "member_stopped"] == [said]
    assert said in " ".join(run.stdout.split())


@pytest.mark.exact
def test_a_frozen_plant_ends_a_lockstep_run_as_stalled(tmp_path) -> None:
    """In lockstep nothing moves while the plant is frozen: after ``STALL`` seconds without
    progress the run is over, with exit status 1 and the reason in the summary."""
    with swarm_up(
        EXAMPLES / "paper.toml",
        tmp_path,
        "--mode",
        "lockstep",
        "--duration",
        "60",
        "--stop",
        "plant@5",
    ) as run:
        code = run.wait(timeout=60)
    assert code == 1, "".join(run.stderr)
    warnings = json.loads((run.out / "summary.json").read_text())["warnings"]
    stalled = [w for w in warnings if w["kind"] == "stalled"]
    assert stalled and stalled[0]["message"].startswith("the run stalled at t = 5 s")
    assert "plant/0 stopped" in stalled[0]["message"]


PARTITION = "[[faults]]\nat = 8.0\npartition = [[1, 2], [3, 4]]\nuntil = 11.0\n"


@pytest.mark.parametrize(
    ("faults", "expected"),
    [
        pytest.param(("--kill", "2@5", "--restart", "2@12"), [5.0, 12.0], marks=pytest.mark.exact),
        (("--stop", "2@8", "--cont", "2@14"), [8.0, 14.0]),  # the lease counts: timed
        pytest.param((), [8.0, 11.0], marks=pytest.mark.exact),  # the config's partition
    ],
    ids=["kill-restart", "stop-cont", "partition"],
)
def test_lockstep_faults_act_at_their_time_and_identical_runs_give_identical_numbers(
    tmp_path, faults, expected
) -> None:
    """Lockstep is the deterministic mode: the stream stops at each fault's sample, the swarm
    comes to rest, the fault is carried out and seen, and only then does time go on. Agents
    a partition separates are not waited for (their arcs are absent while it lasts)."""
    from hobs.recorder.store import Recording

    config = EXAMPLES / "resilient4.toml"
    if not faults:
        config = tmp_path / "partition.toml"
        config.write_text((EXAMPLES / "resilient4.toml").read_text() + "\n" + PARTITION)
    errors, times = [], []
    for attempt in (1, 2):
        where = tmp_path / f"run{attempt}"
        where.mkdir()
        with swarm_up(config, where, "--mode", "lockstep", "--duration", "24", *faults) as run:
            assert run.wait(timeout=90) == 0, "".join(run.stderr)
        summary = json.loads((run.out / "summary.json").read_text())
        errors.append(summary["per_agent_error"])
        faults_done = Recording(run.out).faults
        times.append([t for _, t, kind, _ in faults_done if kind not in ("graph", "rejoin")])
        assert summary["final_relative_error"] < 1e-6
    assert times[0] == times[1] == expected
    for agent in errors[0]:
        first = np.array(errors[0][agent], dtype=float)
        second = np.array(errors[1][agent], dtype=float)
        assert np.array_equal(first, second, equal_nan=True), agent


def test_sighup_of_the_launcher_stops_the_run_and_leaves_its_summary(tmp_path) -> None:
    """A closed terminal (SIGHUP) is a stop like Ctrl-C: every process ends, and what was
    recorded is summarised; a normal ending does not call the agents "left" in their logs."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "60", "--speed", "4") as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        time.sleep(1.0)
        run.process.send_signal(signal.SIGHUP)
        code = run.wait(timeout=30)
    assert code == 130
    assert wait_gone(pids, within=2.0) == []
    summary = json.loads((run.out / "summary.json").read_text())
    assert summary["name"] == "paper" and summary["event_times"]


def agent_2_processes(run) -> list:
    """The final statuses agent 2's processes left, the first first (``keep_earlier``)."""
    from hobs.files import versions
    from hobs.node.runtime import read_final_status

    paths = versions(run.out / "logs" / "agent-2.status.json")
    assert len(paths) >= 2, paths
    return [read_final_status(p) for p in paths]


def estimates_in(db) -> int:
    """Estimates in the recording being written (0 before there is one)."""
    try:
        with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
            return conn.execute("SELECT count(*) FROM estimates").fetchone()[0]
    except sqlite3.Error:
        return 0


def test_a_normal_ending_is_no_departure(tmp_path) -> None:
    """Every member leaving at the end of a realtime run has done its work: no agent calls
    one of them 'left' (it once did the plant, when under load its last iterations ran late
    as the plant's stream ended), and the summary warns of nothing but what the run missed,
    if it missed more than a little. At speed 4: slots of 2.8 ms, which load makes late."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "4", "--speed", "4") as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    for agent in (1, 2, 3):
        assert " left (" not in run.log(f"agent/{agent}")
    summary = json.loads((run.out / "summary.json").read_text())
    assert_misses_said(run, summary)
    assert others(summary) == []


def test_a_disk_already_full_is_one_line_and_starts_nothing(
    disk, tmp_path, capsys, monkeypatch
) -> None:
    from hobs.cli import main

    disk.fill()
    monkeypatch.setenv("HOBS_RUNTIME_DIR", str(tmp_path / "registry"))
    code = main(["swarm", "up", str(EXAMPLES / "paper.toml"), "--out", str(disk.path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1] == (
        f"hobs: error: --out: cannot write the run directory {disk.path / 'run'}: "
        "No space left on device"
    )
    assert not list((tmp_path / "registry").glob("*.json"))  # no swarm was started


def test_a_disk_that_fills_during_the_run_ends_it_cleanly_with_the_reason(big_disk) -> None:
    """The recorder keeps what it cannot write and retries; when the disk stays full it
    gives up (status 74) and the launcher stops the run with its reason: exit status 74
    (the recording is incomplete), no traceback, every process gone; what was recorded
    before stays readable."""
    from hobs.recorder.store import Recording

    with swarm_up(
        EXAMPLES / "paper.toml", big_disk.path, "--duration", "60", "--speed", "4"
    ) as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        recorded = run.out / "recording.db"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and estimates_in(recorded) < 3:
            time.sleep(0.1)  # until something is recorded (1.5 s, under load, was not enough)
        big_disk.fill()
        code = run.wait(timeout=60)
        left = wait_gone(pids, within=3.0)
    assert code == 74, "".join(run.stderr)
    stderr = "".join(run.stderr)
    assert "Traceback" not in stderr
    assert f"hobs: error: cannot write {run.out / 'recording.db'}" in stderr
    assert "the run was stopped at t = " in stderr
    assert left == []
    big_disk.free()
    assert len(Recording(run.out).estimates) >= 3


def test_a_recorder_frozen_past_the_lease_records_its_gap_not_everyone_leaving(tmp_path) -> None:
    """When the recorder comes back, the tokens it sees go and come back are its own links:
    the recording says that it paused, and the summary that events are missing, not that
    every agent was gone; the recorder, cut off, is started again and records to the end."""
    from hobs.recorder.store import Recording

    with swarm_up(
        EXAMPLES / "resilient4.toml",
        tmp_path,
        "--duration",
        "30",  # 5 s of wall time after the thaw (with 2, under load the restarted recorder
        "--speed",  # came up after the end)
        "4",
        "--stop",
        "recorder@4",
        "--cont",
        "recorder@10",  # 1.5 s of wall time: past the lease
    ) as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    rec = Recording(run.out)
    assert next(d for _, _, kind, d in rec.faults if kind == "paused").startswith(
        "the recorder did not run for "
    )
    summary = json.loads((run.out / "summary.json").read_text())
    kinds = {w["kind"] for w in summary["warnings"]}
    assert "recording_gap" in kinds
    assert not kinds & {"not_observable", "not_strongly_connected", "member_lost"}, kinds
    # it did not wait for Zenoh to give its links back (once in CI it heard nothing for 6 s
    # and recorded nothing after its thaw): it exited and was started again, and the
    # recording goes on to the end
    assert any("start recorder/0 again: it was cut off" in f for f in summary["faults_injected"])
    assert not kinds & {"recording_short", "recorder_behind"}, kinds
