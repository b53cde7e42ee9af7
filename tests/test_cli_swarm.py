"""The commands that manage swarms: list, down, pause and resume, logs."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import EXAMPLES
from tests.swarm import faults_done, swarm_up, wait_gone


@pytest.mark.untimed
def test_list_logs_pause_resume_and_down_act_on_the_swarm_they_name(tmp_path) -> None:
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "600") as run:
        run.wait_ready()
        listed = [
            json.loads(line) for line in run.hobs("swarm", "list", "--json").stdout.splitlines()
        ]
        assert [(e["swarm"], e["mode"], e["agents"]) for e in listed] == [(run.name, "realtime", 3)]
        last = run.hobs("logs", "2", "--lines", "1")
        assert last.returncode == 0 and last.stdout.count("\n") == 1 and "agent/2" in last.stdout
        follow = subprocess.Popen(
            [sys.executable, "-m", "hobs", "logs", "agent/2", "--follow", "--swarm", run.name],
            stdout=subprocess.PIPE,
            text=True,
            env=run.env,
        )
        try:
            paused = run.hobs("swarm", "pause", "2")
            assert paused.returncode == 0 and paused.stdout.startswith("stop agent/2"), paused
            resumed = run.hobs("swarm", "resume", "2")
            assert resumed.returncode == 0 and resumed.stdout.startswith("cont agent/2")
            pids = run.entry()["pids"]
            down = run.hobs("swarm", "down", run.name)
            assert down.returncode == 0, down.stderr
            assert down.stdout == f"swarm {run.name!r} is down (its run directory: {run.out})\n"
            assert (
                wait_gone(pids, within=5.0) == []
            )  # down waited for the launcher, which stops them
            assert run.wait(timeout=20) == 130
            followed = follow.communicate(timeout=10)[0]
        finally:
            if follow.poll() is None:
                follow.kill()
                follow.wait()
        assert follow.returncode == 0 and "agent/2 INFO stopping" in followed
    gone = run.hobs("swarm", "down", run.name)
    assert gone.returncode == 2
    assert (
        gone.stderr
        == f"hobs: error: NAME: no swarm named {run.name!r} is running here (none is running)\n"
    )
    finished = run.hobs("logs", "plant", "--run", str(run.out), "--lines", "1")
    assert finished.returncode == 0 and "plant/0 INFO stopping" in finished.stdout
    nowhere = run.hobs("logs", "plant", "--run", str(run.out / "no"))
    assert (nowhere.returncode, nowhere.stderr) == (
        2,
        f"hobs: error: --run: {run.out / 'no'} is not a run directory (no such directory)\n",
    )


@pytest.mark.untimed
def test_a_fault_after_the_runs_end_is_said_not_to_happen(tmp_path) -> None:
    """A scripted fault the run ends before is a warning of the summary (and of the start),
    not a silent no-op; faults within the run still happen."""
    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--duration", "3", "--kill", "2@1", "--kill", "3@8"
    ) as run:
        assert run.wait(timeout=90) == 0
    summary = json.loads((run.out / "summary.json").read_text())
    assert faults_done(summary) == ["kill agent/2"]
    late = [w for w in summary["warnings"] if w["kind"] == "fault_after_end"]
    assert [w["message"] for w in late] == [
        "kill agent/3 at t = 8 s comes after the run's end (t = 3 s): not injected"
    ]
    assert any("kill agent/3 at t = 8 s comes after the run's end" in line for line in run.stderr)


@pytest.mark.untimed
def test_a_fault_at_the_very_end_of_a_realtime_run_is_carried_out_without_a_false_warning(
    tmp_path,
) -> None:
    """The launcher's realtime clock waits for a fault at t = duration by the wall clock and
    then reads a little past the end, which the recorder's clock never reaches: that must
    not count as a recorder behind."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "3", "--kill", "2@3") as run:
        assert run.wait(timeout=90) == 0
    summary = json.loads((run.out / "summary.json").read_text())
    assert faults_done(summary) == ["kill agent/2"]
    assert "recorder_behind" not in [w["kind"] for w in summary["warnings"]]
    assert summary["recorder"]["estimates"]["1"] == summary["recorder"]["estimates"]["3"] == 3
