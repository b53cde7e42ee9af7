"""Two operators acting at the same time: a run directory, a swarm name or a member id that
one of them holds is never taken by the other."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from hobs.recorder.store import Recording
from tests.conftest import EXAMPLES
from tests.swarm import assert_misses_said, others, swarm_up

PAPER = str(EXAMPLES / "paper.toml")


def hobs(run, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hobs", *args],
        capture_output=True,
        text=True,
        env=run.env,
        timeout=timeout,
    )


@pytest.mark.untimed
def test_force_never_replaces_the_directory_of_a_running_swarm(tmp_path) -> None:
    """``--force`` over a live run's ``--out`` (another ``swarm up``, or ``simulate``) is
    refused in one line naming the swarm that holds it, and the live run goes on to write
    its own recording and summary there."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "600") as run:
        run.wait_ready()
        pid = run.process.pid
        refusal = (
            f"hobs: error: --out: {run.out} is in use by the running swarm {run.name!r} "
            f"(pid {pid}): a directory in use is never replaced, --force or not; give another "
            f"directory, or end it first: hobs swarm down {run.name}\n"
        )
        again = hobs(run, "swarm", "up", PAPER, "--swarm", "intruder", "--out", str(run.out))
        assert (again.returncode, again.stderr) == (2, refusal)
        forced = hobs(
            run, "swarm", "up", PAPER, "--swarm", "intruder", "--out", str(run.out), "--force"
        )
        assert (forced.returncode, forced.stderr) == (2, refusal)
        simulated = hobs(run, "simulate", PAPER, "--out", str(run.out), "--force")
        assert (simulated.returncode, simulated.stderr) == (2, refusal)
        # nor its credentials, which a restarted member or a command would then lack
        creds = hobs(run, "creds", "init", str(run.out), "--force")
        assert (creds.returncode, creds.stderr) == (2, refusal.replace("--out:", "RUN_OR_DIR:"))
        assert run.hobs("swarm", "down", run.name).returncode == 0
        assert run.wait(timeout=30) == 130
    summary = json.loads((run.out / "summary.json").read_text())
    assert summary["swarm"] == run.name
    assert Recording(run.out).meta["swarm"] == run.name
    # once the swarm is gone its directory is a previous run like any other
    forced = hobs(run, "simulate", PAPER, "--duration", "2", "--out", str(run.out), "--force")
    assert forced.returncode == 0, forced.stderr


@pytest.mark.untimed
@pytest.mark.parametrize("secure", [True, False], ids=["secure", "insecure"])
def test_two_swarm_ups_of_one_name_at_the_same_moment_one_runs(tmp_path, secure) -> None:
    """Claiming a name is atomic: of two launchers started together exactly one runs, the
    other is refused naming it, and ``hobs swarm list`` shows the one that runs."""
    flags = () if secure else ("--insecure",)
    name = f"same{int(secure)}"
    with (
        swarm_up(
            EXAMPLES / "paper.toml",
            tmp_path,
            "--duration",
            "600",
            *flags,
            name=name,
            out=tmp_path / "a",
        ) as first,
        swarm_up(
            EXAMPLES / "paper.toml",
            tmp_path,
            "--duration",
            "600",
            *flags,
            name=name,
            out=tmp_path / "b",
        ) as second,
    ):
        deadline = time.monotonic() + 60
        while first.process.poll() is None and second.process.poll() is None:
            assert time.monotonic() < deadline, "neither launcher was refused"
            time.sleep(0.05)
        loser, winner = (first, second) if first.process.poll() is not None else (second, first)
        assert loser.wait(timeout=10) == 2
        # the winner's run directory is named once its registry entry is written, which
        # the loser may come before
        said = "".join(loser.stderr)
        where = f", run directory {winner.out}"
        assert said in (
            f"hobs: error: a swarm named {name!r} is already running here (launcher pid "
            f"{winner.process.pid}{w}); give --swarm NAME\n"
            for w in ("", where)
        ), said
        winner.wait_ready()
        listed = [
            json.loads(line) for line in winner.hobs("swarm", "list", "--json").stdout.splitlines()
        ]
        assert [(e["swarm"], e["pid"]) for e in listed] == [(name, winner.process.pid)]
        assert winner.hobs("swarm", "down", name).returncode == 0
        assert winner.wait(timeout=30) == 130


def with_schedule(name: str, duration: float, schedule: list[tuple[float, list[list[int]]]]):
    """The example ``name``'s design with its graph given as ``schedule``."""
    from hobs import config
    from hobs.core.design import build

    data = json.loads(json.dumps(config.load(EXAMPLES / f"{name}.toml").model_dump()))
    data["graph"] = {"schedule": [{"at": at, "neighbors": nb} for at, nb in schedule]}
    data["run"]["duration"] = duration
    return build(config.parse(data))


RESILIENT4 = [[1, 2, 3], [1, 2, 3, 4], [1, 2, 3, 4], [2, 3, 4]]


@pytest.mark.exact
def test_a_topology_controller_restarted_from_the_cli_in_lockstep_keeps_the_graph(
    tmp_path, monkeypatch, capsys
) -> None:
    """``hobs swarm restart topology`` in lockstep, between a change accepted for later and
    one made afterwards: the new controller takes up the graph the swarm runs on (the old
    one's versions, its accepted change, its horizon), so the run neither stalls nor loses
    a change, the recording keeps every version as published, and the estimates equal the
    simulator's under that graph schedule."""
    from hobs.cli import main
    from tests.test_swarm import recorded_vs_simulated

    with swarm_up(
        EXAMPLES / "resilient4.toml", tmp_path, "--mode", "lockstep", "--duration", "80"
    ) as run:
        run.wait_ready()
        # in this process: a new one takes longer to start than lockstep time takes to run
        monkeypatch.setenv("HOBS_RUNTIME_DIR", run.env["HOBS_RUNTIME_DIR"])
        swarm = ["--swarm", run.name]
        assert main(["topology", "set", "1", "--neighbors", "1,2", "--at", "40", *swarm]) == 0
        assert main(["swarm", "restart", "topology", *swarm]) == 0
        assert main(["topology", "set", "4", "--neighbors", "3,4", "--at", "60", *swarm]) == 0
        capsys.readouterr()
        assert run.wait(timeout=90) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert not [w for w in summary["warnings"] if w["kind"] in ("stalled", "graph_conflict")]
    changed = [[1, 2], RESILIENT4[1], RESILIENT4[2], RESILIENT4[3]]
    schedule = [(0.0, RESILIENT4), (40.0, changed), (60.0, [*changed[:3], [3, 4]])]
    rec = Recording(run.out)
    assert [(g["version"], g["at"], g["neighbors"]) for g in rec.graph] == [
        (1, 0.0, RESILIENT4),
        (2, 40.0, changed),
        (3, 60.0, schedule[2][1]),
    ]
    assert [(t, d) for _, t, kind, d in rec.faults if kind == "graph"] == [
        (40.0, "set N_1 = [1, 2]"),
        (60.0, "set N_4 = [3, 4]"),
    ]
    assert recorded_vs_simulated(run.out, with_schedule("resilient4", 80.0, schedule)) < 1e-9


def test_a_topology_controller_restarted_from_the_cli_in_realtime_keeps_the_graph(
    tmp_path, monkeypatch, capsys
) -> None:
    """The same in realtime: a change accepted before the restart and one after both reach
    every agent (their last statuses hold version 3), and the recording has both."""
    from hobs.cli import main

    with swarm_up(
        EXAMPLES / "resilient4.toml", tmp_path, "--speed", "2", "--duration", "24"
    ) as run:
        run.wait_ready()
        monkeypatch.setenv("HOBS_RUNTIME_DIR", run.env["HOBS_RUNTIME_DIR"])
        swarm = ["--swarm", run.name]
        assert main(["topology", "set", "1", "--neighbors", "1,2", "--at", "12", *swarm]) == 0
        assert main(["swarm", "restart", "topology", *swarm]) == 0
        assert main(["topology", "set", "4", "--neighbors", "3,4", "--at", "18", *swarm]) == 0
        capsys.readouterr()
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    changed = [[1, 2], RESILIENT4[1], RESILIENT4[2], RESILIENT4[3]]
    assert [(g["version"], g["at"], g["neighbors"]) for g in Recording(run.out).graph] == [
        (1, 0.0, RESILIENT4),
        (2, 12.0, changed),
        (3, 18.0, [*changed[:3], [3, 4]]),
    ]
    assert run.final_status("topology/0").taken_up == str(run.out / "topology.journal")
    for agent in (1, 2, 3, 4):
        assert run.final_status(f"agent/{agent}").graph_latest == 3


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_scripted_restart_of_the_topology_controller_keeps_the_graph(tmp_path, mode) -> None:
    """``--kill 2@2 --restart topology@5``: the controller restarted after agent 2 died keeps
    it out of the graph (a controller started from the config put it back among everyone's
    neighbours), and each version is recorded once under its own number."""
    args = ["--mode", mode, "--kill", "2@2", "--restart", "topology@5"]
    if mode == "realtime":
        args += ["--speed", "2"]
    with swarm_up(EXAMPLES / "resilient4.toml", tmp_path, *args, "--duration", "10") as run:
        assert run.wait(timeout=90) == 0, "".join(run.stderr)
    rec = Recording(run.out)
    versions = [(g["version"], g["absent"], g["reason"]) for g in rec.graph]
    assert versions == [(1, [], "config"), (2, [2], "remove agent 2")], versions
    assert [kind for _, _, kind, _ in rec.faults].count("graph_conflict") == 0
    topology = run.final_status("topology/0")
    assert topology.taken_up == str(run.out / "topology.journal")
    assert [c.split(" from ")[0] for c in topology.changes] == ["remove agent 2"]
    assert topology.absent == [2] and topology.graph_version == 2


@pytest.mark.untimed
def test_a_second_member_of_a_running_ones_name_is_refused(tmp_path) -> None:
    """``hobs agent CONFIG --id 2`` into a swarm whose agent 2 runs (and ``hobs plant``
    beside its plant) is refused in one line naming the running one, and joins nothing:
    the neighbours never see a second agent 2's z (they rejected 361 as duplicates, and
    the error went from 2.8e-5 to 0.50)."""
    import socket

    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "600") as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        host = socket.gethostname()
        for command, name, kill, other in (
            (["agent", PAPER, "--id", "2"], "agent/2", "2", ", or give another --id"),
            (["plant", PAPER], "plant/0", "plant", ""),
        ):
            second = run.hobs(*command, "--swarm", run.name, timeout=60)
            what = "agent 2" if name == "agent/2" else "plant"
            assert (second.returncode, second.stderr.splitlines()[-1]) == (
                2,
                f"hobs: error: {name} is already running in swarm {run.name!r} (pid "
                f"{pids[name]} on host {host}): a second {what} would disturb it; end that "
                f"one first (hobs swarm kill {kill}){other}",
            )
        for neighbour in ("1", "3"):
            status = json.loads(run.hobs("get", neighbour, "--json").stdout)
            assert "duplicate" not in status["rejected"], status["rejected"]
        assert run.hobs("swarm", "down", run.name).returncode == 0
        assert run.wait(timeout=30) == 130


@pytest.mark.untimed
def test_a_run_directory_deleted_under_a_running_swarm_stops_it_and_says_so(tmp_path) -> None:
    """``rm -rf RUN`` mid-run: the launcher stops the swarm and says what happened in one
    line (it gave an asyncio traceback and then "recording.db was never written (the run
    ended before the recorder wrote anything)"), exit status 1, every member gone."""
    import re
    import shutil

    from tests.swarm import wait_gone

    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "600") as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        shutil.rmtree(run.out)
        assert run.wait(timeout=30) == 1
    assert wait_gone(pids, within=5.0) == []
    lines = [line for line in run.stderr if not line.startswith("swarm ") and line.strip()]
    assert len(lines) == 1 and "Traceback" not in "".join(run.stderr), run.stderr
    assert re.fullmatch(
        rf"hobs: error: the run directory {re.escape(str(run.out))} was deleted while the "
        r"swarm ran \(at t = [0-9.]+ s\): its recording, logs and credentials went with it; "
        r"the swarm was stopped\n",
        lines[0],
    ), lines


@pytest.mark.untimed
def test_a_launcher_stopped_past_the_runs_end_judges_by_what_the_members_did(tmp_path) -> None:
    """SIGSTOP of ``swarm up`` until its members are done and the run's wall-clock deadline
    has passed, then SIGCONT: the members that exited 0 are not reported "still running"
    (the summary said every one of them was, and stopped them), and the run is a normal
    one. Spawned as new processes, whose exits reach the launcher only once it runs."""
    import os
    import signal

    from hobs.deploy.swarm import END_GRACE
    from tests.swarm import alive

    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "3", "--spawn", "exec") as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        os.kill(run.process.pid, signal.SIGSTOP)
        try:
            done = [pids[n] for n in ("agent/1", "agent/2", "agent/3", "plant/0")]
            deadline = time.monotonic() + 60
            while any(alive(p) for p in done) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not any(alive(p) for p in done), "the members did not finish"
            wall0 = run.final_status("agent/1").clock.wall0
            while time.time() < wall0 + 3 + END_GRACE + 1:  # past the run's deadline
                time.sleep(0.1)
        finally:
            os.kill(run.process.pid, signal.SIGCONT)
        assert run.wait(timeout=60) == 0
    summary = json.loads((run.out / "summary.json").read_text())
    assert_misses_said(run, summary)  # realtime: what load took is said, and not judged here
    assert others(summary) == [], summary["warnings"]
    exits = {n: e["exit"] for n, e in json.loads((run.out / "processes.json").read_text()).items()}
    assert all(exits[n] == 0 for n in ("agent/1", "agent/2", "agent/3", "plant/0")), exits


@pytest.mark.untimed
def test_a_lockstep_launcher_stopped_longer_than_the_stall_limit_is_no_stall(tmp_path) -> None:
    """The neighbouring case: a lockstep launcher stopped mid-run for longer than ``STALL``
    woke up to "the run stalled at t = 27 s: no progress for 5 s" (its last clock was the
    one before the stop); it now takes in what came meanwhile first."""
    import os
    import signal

    from hobs.deploy.swarm import STALL

    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--mode", "lockstep", "--duration", "120"
    ) as run:
        run.wait_ready()
        for _ in range(100):  # until the stream runs: the launcher has heard its clock
            status = run.hobs("get", "plant", "--json", "--swarm", run.name)
            if status.returncode == 0 and json.loads(status.stdout)["sample"] > 1000:
                break
        os.kill(run.process.pid, signal.SIGSTOP)
        try:
            time.sleep(STALL + 2)  # the fault itself: a launcher that does not run
        finally:
            os.kill(run.process.pid, signal.SIGCONT)
        assert run.wait(timeout=120) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert summary["warnings"] == [] and len(summary["event_times"]) == 120, summary["warnings"]


def test_a_lockstep_plant_killed_waits_for_the_operator_to_start_it_again(tmp_path) -> None:
    """``hobs soak`` seed 45 (resilient4, lockstep): the plant killed, and an operator's
    ``hobs swarm restart plant`` 6 s later found the swarm gone: time stands still while the
    plant is down, and after ``STALL`` (5 s) the run had ended as stalled. A plant that has
    exited is waited for (``DOWN_WAIT``): the restart taken later than ``STALL`` goes on
    with the run, which ends whole and says no stall."""
    from hobs.deploy.swarm import STALL
    from tests.swarm import wait_recorded

    faults = "\n[[faults]]\nat = 5.0\nkill_plant = true\n"
    config = tmp_path / "kill.toml"
    config.write_text((EXAMPLES / "paper.toml").read_text() + faults)
    with swarm_up(config, tmp_path, "--mode", "lockstep", "--duration", "20") as run:
        run.wait_ready()
        sql = "SELECT t FROM faults WHERE kind = 'kill'"
        wait_recorded(run, sql, within=60, what="the plant's kill")
        time.sleep(STALL + 2)  # the operator's delay
        restart = run.hobs("swarm", "restart", "plant", "--swarm", run.name, timeout=60)
        assert restart.returncode == 0, restart.stdout + restart.stderr
        assert run.wait(timeout=120) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert not [w for w in summary["warnings"] if w["kind"] == "stalled"], summary["warnings"]
    assert len(summary["event_times"]) == 20


@pytest.mark.untimed
def test_an_insecure_swarm_says_it_is_open_where_its_numbers_are(tmp_path) -> None:
    """``--insecure`` is said at the start line, in the live view (``hobs swarm watch``
    too) and in the summary: nothing told that anyone who reached a port could read and
    write everything."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "600", "--insecure") as run:
        run.wait_ready()
        start = next(line for line in run.stderr if "processes up in" in line)
        assert "OPEN (--insecure: plain TCP, no authentication, no access control)" in start
        watch = run.hobs("swarm", "watch", "--once", "--swarm", run.name, timeout=60)
        assert watch.returncode == 0, watch.stderr
        assert f"swarm {run.name} OPEN (--insecure" in watch.stdout
        assert run.hobs("swarm", "down", run.name).returncode == 0
        assert run.wait(timeout=30) == 130
    summary = json.loads((run.out / "summary.json").read_text())
    (open_,) = [w for w in summary["warnings"] if w["kind"] == "insecure"]
    assert open_["message"].startswith("the swarm ran with --insecure: plain TCP")
