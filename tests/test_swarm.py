"""The networked swarm, as separate processes over Zenoh on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from collections import Counter

import numpy as np
import pytest

from hobs import config
from hobs.core.design import build
from hobs.errors import RecordingError
from hobs.recorder.store import Recording
from hobs.report.runs import from_recording, load_run_design
from hobs.sim.simulator import simulate
from tests.conftest import EXAMPLES
from tests.swarm import alive, assert_misses_said, missed_nothing, swarm_up, wait_gone

pytestmark = pytest.mark.timeout(90)


def recorded_vs_simulated(run, design=None) -> float:
    """Largest difference between the swarm's and the simulator's estimates, relative to |x(t_j)|."""
    design = design or load_run_design(run)
    traj = from_recording(design, Recording(run))
    sim = simulate(design)
    assert traj.event_xhat.shape == sim.event_xhat.shape
    scale = np.linalg.norm(sim.event_x, axis=1)[:, None, None]
    return float(np.max(np.abs(traj.event_xhat - sim.event_xhat) / scale))


def agent_counts(run, agent: int) -> dict[str, int]:
    """An agent's counters, from the typed status it left as it exited."""
    status = run.final_status(f"agent/{agent}")
    return {"late": status.late, "missing": status.missing, "status": status}


@pytest.mark.exact
@pytest.mark.parametrize("name", ["paper", "switching"])
def test_lockstep_swarm_equals_the_simulator(name: str, tmp_path) -> None:
    with swarm_up(EXAMPLES / f"{name}.toml", tmp_path, "--mode", "lockstep", figures=True) as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    assert recorded_vs_simulated(run.out) < 1e-9
    summary = json.loads((run.out / "summary.json").read_text())
    assert summary["source"] == "swarm" and summary["mode"] == "lockstep"
    assert len(summary["event_times"]) == 30
    for png in ("figure.png", "agents.png"):
        assert (run.out / png).stat().st_size > 10_000


@pytest.mark.exact
def test_report_json_is_the_simulate_summary(tmp_path, capsys) -> None:
    """``hobs report --json`` and ``hobs simulate --json`` build the same object, and ``hobs
    swarm up --json`` prints the run's summary.json; a run with ``--no-figures`` has its
    figures drawn later by ``hobs report --plot``."""
    from hobs.cli import main

    with swarm_up(
        EXAMPLES / "paper.toml", tmp_path, "--mode", "lockstep", "--duration", "8", "--json"
    ) as run:
        assert run.wait(timeout=60) == 0
    assert not (run.out / "figure.png").exists()
    assert json.loads(run.stdout) == json.loads((run.out / "summary.json").read_text())
    assert main(["report", str(run.out), "--plot"]) == 0
    assert (run.out / "figure.png").stat().st_size > 10_000
    capsys.readouterr()
    assert main(["report", str(run.out), "--json"]) == 0
    recorded = json.loads(capsys.readouterr().out)
    assert main(["simulate", str(EXAMPLES / "paper.toml"), "--duration", "8", "--json"]) == 0
    simulated = json.loads(capsys.readouterr().out)
    shared = set(simulated) - {"source"}
    assert shared <= set(recorded)
    assert recorded["event_times"] == simulated["event_times"]
    np.testing.assert_allclose(recorded["error"], simulated["error"], rtol=1e-6, atol=1e-12)


def test_realtime_swarm_converges(tmp_path) -> None:
    """``paper.toml`` in realtime, judged by its own record: a run that missed nothing (no
    z, no sample, no pause) is the simulator's run; one that missed little converges as the
    simulator does (below 1e-6 at t = 12 s, where it is at 5e-10); one that missed more
    says so in its summary, by agent and by how much, and still ends with every event
    recorded and finite. (At speed 4 under load it missed 51% of the z and ended at 0.004
    with no word; at speed 2 a slot is 5.6 ms of wall time.)"""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--speed", "2", "--duration", "12") as run:
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    summary = json.loads((run.out / "summary.json").read_text())
    assert summary["mode"] == "realtime"
    assert len(summary["event_times"]) == 12
    assert_misses_said(run, summary)
    if missed_nothing(run):
        assert recorded_vs_simulated(run.out) < 1e-9
    elif not any(w["kind"] == "misses" for w in summary["warnings"]):
        assert summary["final_relative_error"] < 1e-6
    else:
        assert np.all(np.isfinite(summary["relative_error"]))


@pytest.mark.exact
def test_runtime_topology_change_is_applied_at_its_time(tmp_path, monkeypatch, capsys) -> None:
    """A change lands exactly from its ``at``; one that breaks strong connectivity is refused.

    In lockstep the run is deterministic, so with the change it must equal the simulator
    given the same graph schedule. The disturbed example keeps the error, and so its
    dependence on the graph, visible after the change.
    """
    from hobs.cli import main

    with swarm_up(
        EXAMPLES / "paper_disturbance.toml", tmp_path, "--mode", "lockstep", "--duration", "60"
    ) as run:
        run.wait_ready()
        # the commands run in this process, so that they land while lockstep time is still
        # early (a new process takes longer to start than this run takes to reach t = 40 s)
        monkeypatch.setenv("HOBS_RUNTIME_DIR", run.env["HOBS_RUNTIME_DIR"])
        swarm = ["--swarm", run.name]
        set_1 = ["topology", "set", "1", "--neighbors", "1,2,3", "--at", "40", "--json"]
        assert main([*set_1, *swarm]) == 0
        answer = json.loads(capsys.readouterr().out)
        assert answer == answer | {"ok": True, "op": "set", "agent": 1, "neighbors": [1, 2, 3]}
        assert answer["at"] == 40.0
        assert main(["topology", "set", "3", "--neighbors", "3", "--at", "59.5", *swarm]) == 2
        refused = capsys.readouterr().err
        assert "refused" in refused and "not be strongly connected" in refused
        assert "information from agent 1 would never reach agent 3" in refused
        assert main(["topology", "remove", "3", "--at", "0.5", *swarm]) == 2
        assert "too late" in capsys.readouterr().err
        assert main(["topology", "remove", "2", "--at", "0.5", "--json", *swarm]) == 2
        answer = json.loads(capsys.readouterr().out)
        assert answer["ok"] is False and answer["op"] == "remove" and answer["agent"] == 2
        assert "too late" in answer["message"]
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    graph = Recording(run.out).graph
    assert [(g["at"], g["neighbors"]) for g in graph] == [
        (0.0, [[1, 2], [1, 2, 3], [2, 3]]),
        (40.0, [[1, 2, 3], [1, 2, 3], [2, 3]]),
    ]
    data = json.loads(json.dumps(config.load(EXAMPLES / "paper_disturbance.toml").model_dump()))
    data["graph"] = {
        "schedule": [
            {"at": 0.0, "neighbors": [[1, 2], [1, 2, 3], [2, 3]]},
            {"at": 40.0, "neighbors": [[1, 2, 3], [1, 2, 3], [2, 3]]},
        ]
    }
    data["run"]["duration"] = 60.0
    changed = build(config.parse(data))
    assert recorded_vs_simulated(run.out, changed) < 1e-9
    unchanged = build(config.parse({**data, "graph": {"neighbors": [[1, 2], [1, 2, 3], [2, 3]]}}))
    assert (
        recorded_vs_simulated(run.out, unchanged) > 1e-7
    )  # 100x the tolerance: the change did matter


def test_ctrl_c_stops_every_process_within_two_seconds(tmp_path) -> None:
    """Every member is gone within 2 s of Ctrl-C; the launcher then reports what was
    recorded and exits 130."""
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "60") as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        assert len(pids) == 6 and all(alive(p) for p in pids.values())
        run.process.send_signal(signal.SIGINT)
        left = wait_gone(pids, within=2.0)
        code = run.wait(timeout=30)
    assert left == [], left
    assert code == 130
    assert "interrupted" in "".join(run.stderr)
    assert (run.out / "summary.json").exists()


def test_sigterm_of_the_launcher_is_a_clean_stop_too(tmp_path) -> None:
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--duration", "60") as run:
        run.wait_ready()
        pids = run.entry()["pids"]
        run.process.send_signal(signal.SIGTERM)
        assert run.wait(timeout=30) == 130
    assert not [name for name, pid in pids.items() if alive(pid)]


@pytest.mark.untimed
def test_a_killed_recorder_leaves_a_readable_database(tmp_path, capsys) -> None:
    """SIGKILL from outside once two events are whole in the recording: what it holds is
    read back, and ``hobs report`` summarises it. (Its subprocess, niced beside the timed
    tests, once took more than its 20 s: it runs in this process now.)"""
    from hobs.cli import main

    # 30 s simulated at speed 4 is 7.5 s wall: under CI load two whole events took longer than
    # the 2.5 s a 10 s run lasts, and the swarm had ended before the kill
    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--speed", "4", "--duration", "30") as run:
        run.wait_ready()
        db = run.out / "recording.db"
        design = load_run_design(run.out)
        deadline = time.monotonic() + 30
        # until two events are whole in the database (every estimate and the truth at t_j:
        # the plant's truth can come up to a flush, 0.2 s simulated here, after the estimates)
        while time.monotonic() < deadline and events_recorded(design, db) < 2:
            time.sleep(0.1)
        assert run.process.poll() is None, "the swarm ended before two events were recorded"
        kill_by_pid(run, "recorder/0")
        assert run.wait(timeout=60) == 0
    rec = Recording(db)
    assert len(rec.estimates) >= 6 and len(rec.truth_k) > 100
    assert rec.meta["swarm"] == run.name
    capsys.readouterr()
    assert main(["report", str(run.out), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["event_times"]) >= 2


def kill_by_pid(run, member: str) -> None:
    """SIGKILL ``member`` by its current pid (one cut off under load has been started again
    under a new pid: the one it started with had gone, ProcessLookupError)."""
    for _ in range(50):
        try:
            os.kill(run.pids()[member], signal.SIGKILL)
            return
        except ProcessLookupError:
            time.sleep(0.1)  # between two processes of it: the launcher starts the next
    raise AssertionError(f"{member} had no process to kill for 5 s")


def events_recorded(design, db) -> int:
    """The events a report of the recording ``db`` (being written) has whole."""
    try:
        return len(from_recording(design, Recording(db)).event_t)
    except (FileNotFoundError, RecordingError):
        return 0


def bad_payloads(swarm: str, n: int) -> dict[str, list[tuple[str, bytes]]]:
    """Malformed messages for the keys agent 1 reads, each labelled with the reject it must cause."""
    from hobs.protocol import codec

    good_y = codec.encode("y", swarm, "plant/0", 0.0, k0=0, y=np.zeros((4, 1)))

    def y(**change):
        body = {
            "v": codec.VERSION,
            "kind": "y",
            "swarm": swarm,
            "from": "plant/0",
            "t": 0.0,
            "k0": 0,
            "y": codec.array(np.zeros((4, 1))),
        }
        body.update(change)
        import msgpack

        return msgpack.packb(body, use_bin_type=True)

    def z(sender="agent/2", j=1, k=3, value=None, **change):
        body = {
            "v": codec.VERSION,
            "kind": "z",
            "swarm": swarm,
            "from": sender,
            "t": 0.5,
            "j": j,
            "k": k,
            "z": codec.array(np.zeros(n) if value is None else value),
        }
        body.update(change)
        import msgpack

        return msgpack.packb(body, use_bin_type=True)

    f4 = {"dtype": "<f4", "shape": [4, 1], "data": np.zeros(4, "<f4").tobytes()}
    return {
        "malformed": [
            ("y/1", os.urandom(64)),
            ("y/1", good_y[: len(good_y) // 2]),
            ("z/2/1/3", b"\xc1\xc1"),
        ],
        "shape": [
            ("y/1", y(y=codec.array(np.zeros((4, 2))))),
            ("z/2/1/3", z(value=np.zeros(n - 1))),
        ],
        "nonfinite": [
            ("y/1", y(y=codec.array(np.full((4, 1), np.nan)))),
            ("z/2/1/3", z(value=np.full(n, np.inf))),
        ],
        "dtype": [("y/1", y(y=f4))],
        "version": [("y/1", y(v=99)), ("z/2/1/3", z(v=2))],
        "swarm": [("y/1", y(swarm="another")), ("z/2/1/3", z(swarm="another"))],
        "sender": [
            ("y/1", y(**{"from": "agent/1"})),
            ("z/2/1/3", z(sender="agent/3")),
            ("z/2/1/3", z(j=2, k=3)),
        ],
        "future": [("z/2/999/3", z(j=999)), ("z/2/1/45", z(k=45))],
    }


@pytest.mark.exact
def test_malformed_messages_are_rejected_and_change_nothing(tmp_path, monkeypatch) -> None:
    """Every malformed case, sent on the real keys of a live agent, is counted and ignored
    (on an open swarm, ``--insecure``: the decoding is tested, which a secure swarm lets no
    outsider reach)."""
    import asyncio

    from hobs.cli.client import joined, resolve, wait_for

    with swarm_up(EXAMPLES / "paper.toml", tmp_path, "--mode", "lockstep", "--insecure") as run:
        run.wait_ready()
        monkeypatch.setenv("HOBS_RUNTIME_DIR", run.env["HOBS_RUNTIME_DIR"])
        cases = bad_payloads(run.name, 4)

        async def attack() -> Counter:
            swarm, endpoints, _ = resolve(run.name, [])
            sent: Counter = Counter()
            async with joined(swarm, endpoints) as port:
                keys = port.keys
                await wait_for(port, {"agent/1", "agent/2"}, 5.0)
                for _ in range(20):
                    for reason, items in cases.items():
                        for where, payload in items:
                            chunks = where.split("/")
                            key = (
                                keys.y(int(chunks[1]))
                                if chunks[0] == "y"
                                else keys.z(*map(int, chunks[1:]))
                            )
                            port.publish_payload(key, payload)
                            sent[reason] += 1
                    await asyncio.sleep(0.02)
            return sent

        sent = asyncio.run(attack())
        assert run.wait(timeout=60) == 0, "".join(run.stderr)
    assert recorded_vs_simulated(run.out) < 1e-9  # the estimates are those of an undisturbed run
    # agent 1 hears every one of them (its y, and the z of its neighbour 2): each is counted
    # under its own reason, none more, none less
    rejected = agent_counts(run, 1)["status"].rejected
    assert {r: rejected.get(r, 0) for r in cases} == dict(sent), (rejected, sent)
    log = run.log("agent/1")
    for reason in cases:
        assert re.search(rf"rejected a message on \S+: {reason}\b", log), reason
    # each kind of reject is logged once, then only counted
    assert log.count("rejected a message") == len(cases)
